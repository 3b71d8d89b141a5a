"""``meshguard export``: a recorded plant run as HDF5, the samples bit for bit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import zenoh

from meshguard.common.wire.messages import SampleBlock, decode
from meshguard.common.wire.run_file import read_run
from tests.conftest import ROOT, Spawn
from tests.test_record import record_plant


def meshguard(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "meshguard.services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_export_holds_the_recorded_samples_bit_for_bit(
        router: str, client: zenoh.Session, spawn: Spawn, tmp_path: Path) -> None:
    run, out = tmp_path / "run.mcap", tmp_path / "run.h5"
    record_plant(spawn, client, router, run, revs=12)
    done = meshguard("export", str(run), "--out", str(out))
    assert done.returncode == 0, done.stderr
    blocks = [decode(m.data, SampleBlock) for m in read_run(run)
              if m.key == "meshguard/rig1/sensor/accel"]
    with h5py.File(out) as h5:
        group = h5["rig1/sensor/accel/sample_block"]
        samples = group["samples"][()]
        expected = np.concatenate([b.samples for b in blocks], axis=1)
        assert samples.dtype == np.float64 and samples.tobytes() == expected.tobytes()
        assert list(group["first_index"][()]) == [b.first_index for b in blocks]
        index = group["sample_index"][()]
        assert index[0] == blocks[0].first_index and np.all(np.diff(index) == 1)
        assert group["angle_rad"][()].tolist() == [b.angle_rad for b in blocks]


def test_export_rejects_a_truncated_run_in_one_line(
        router: str, client: zenoh.Session, spawn: Spawn, tmp_path: Path) -> None:
    run = tmp_path / "run.mcap"
    record_plant(spawn, client, router, run, revs=4)
    cut = tmp_path / "cut.mcap"
    data = run.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    for bad in (cut, tmp_path / "missing.mcap"):
        done = meshguard("export", str(bad), "--out", str(tmp_path / "x.h5"))
        assert done.returncode == 2
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in done.stderr
