"""The sensor-node interface: one contract over the simulated plant, replays of CSV, WAV
and TDMS recordings and the live node on a fake driver object (contiguous indices, the angle
of every block, rows as described, drives applied or counted as ignored, a clean end), and
what is particular to a replay."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from meshguard.common.config import Config
from meshguard.common.dsp.order_tracking import order_track
from meshguard.common.sources import sensor_node as sn
from meshguard.common.sources.recordings import read_recording
from tests.test_live_daq import FakeDriver, live_node
from tests.test_order_tracking import FS, TEETH, gear_signal, run_up, tacho_signal, wander, write

SPR = 512
BLOCK = 64
MESH = sn.Tracking(mode="mesh", nominal_speed_rpm=600, mesh_order=TEETH)


def wander_file(tmp_path: Path, fmt: str) -> str:
    _, theta = wander(0.02, duration_s=8.0)
    rows = np.stack([gear_signal(theta, teeth=TEETH, seed=s) for s in range(2)])
    return write(fmt, tmp_path / "wander", rows, ["a1", "a2"])


def plant() -> sn.SensorNode:
    return sn.PlantNode(Config())


NODES: dict[str, Callable[[Path], sn.SensorNode]] = {
    "plant": lambda _: plant(),
    **{f"replay-{fmt}": (lambda p, fmt=fmt: sn.open_replay(
        wander_file(p, fmt), tracking=MESH, samples_per_rev=SPR, block_samples=BLOCK,
        fs_hz=FS if fmt == "csv" else None)) for fmt in ("csv", "wav", "tdms")},
    "live-fake-driver": lambda _: live_node(FakeDriver()),
}


@pytest.mark.parametrize("make", NODES.values(), ids=NODES.keys())
def test_contract(tmp_path: Path, make: Callable[[Path], sn.SensorNode]) -> None:
    node = make(tmp_path)
    info = node.info()
    spr, block = info.samples_per_rev, info.block_samples
    assert spr % block == 0 and info.next_index == 0 and info.speed_rpm > 0
    assert 1 <= len(info.channels) <= 16
    assert all(c.mounting in ("gear_tangential", "housing") for c in info.channels)
    drive = np.zeros((3, spr))
    expected = 0
    for i in range(3 * spr // block):
        got = node.step(drive if i % (spr // block) == 0 else None)
        assert got is not None
        assert got.first_index == expected
        assert math.isclose(got.angle_rad, 2 * math.pi * expected / spr)
        assert got.samples.shape == (len(info.channels), block)
        assert np.all(np.isfinite(got.samples))
        expected += block
    after = node.info()
    assert after.next_index == expected
    counted = after.drives_applied if node.drive_outcome() == "applied" else after.drives_ignored
    assert counted == 3 and after.drives_applied + after.drives_ignored == 3
    node.close()  # a clean end


def test_replay_streams_the_tracked_recording_and_ends(tmp_path: Path) -> None:
    source = wander_file(tmp_path, "wav")
    node = sn.open_replay(source, tracking=MESH, samples_per_rev=SPR, block_samples=BLOCK)
    rec = read_recording(source)
    domain = order_track(rec.samples, fs_hz=rec.fs_hz, samples_per_rev=SPR, mode="mesh",
                         mesh_order=TEETH, nominal_speed_rpm=600)
    blocks = []
    while (block := node.step()) is not None:
        blocks.append(block)
    assert len(blocks) == domain.revolutions * SPR // BLOCK
    np.testing.assert_array_equal(np.concatenate([b.samples for b in blocks], axis=1),
                                  domain.samples)
    per_rev = blocks[:: SPR // BLOCK]
    np.testing.assert_array_equal([b.speed_rpm for b in per_rev], domain.speed_rpm)
    np.testing.assert_allclose([b.time_s for b in per_rev], domain.start_s)
    assert all(b.loop == 0 for b in blocks) and node.step() is None
    np.testing.assert_array_equal(node.domain.samples, domain.samples)
    assert [c.name for c in node.info().channels] == ["ch0", "ch1"]


def test_replay_loop_runs_on(tmp_path: Path) -> None:
    node = sn.open_replay(wander_file(tmp_path, "csv"), tracking=MESH, samples_per_rev=SPR,
                          block_samples=SPR, fs_hz=FS, loop=True)
    first = node.step()
    assert first is not None
    n = 1
    while (block := node.step()) is not None and block.loop == 0:
        n += 1
    assert block is not None and block.first_index == n * SPR
    np.testing.assert_array_equal(block.samples, first.samples)
    assert math.isclose(block.angle_rad % (2 * math.pi), 0.0, abs_tol=1e-9)


def test_tacho_replay_leaves_the_tacho_out(tmp_path: Path) -> None:
    _, theta = run_up(10.0)
    rows = np.stack([gear_signal(theta, teeth=TEETH), gear_signal(theta, teeth=TEETH, seed=1),
                     tacho_signal(theta)])
    source = write("tdms", tmp_path / "runup", rows, ["a1", "a2", "tacho"])
    tracking = sn.Tracking(mode="tacho", tacho_channel="tacho", min_speed_rpm=250,
                           max_speed_rpm=950)
    node = sn.open_replay(source, tracking=tracking, samples_per_rev=SPR, block_samples=BLOCK,
                          channels=["a2"], scale=[2.0])
    info = node.info()
    assert [(c.name, c.sensitivity) for c in info.channels] == [("bench/a2", 2.0)]
    plain = sn.open_replay(source, tracking=tracking, samples_per_rev=SPR,
                           block_samples=BLOCK)
    assert [c.name for c in plain.info().channels] == ["bench/a1", "bench/a2"]
    scaled, unscaled = node.step(), plain.step()
    assert scaled is not None and unscaled is not None
    np.testing.assert_allclose(scaled.samples[0], 2 * unscaled.samples[1], rtol=1e-12)
    assert 280 < scaled.speed_rpm < 320


def test_replay_options_checked(tmp_path: Path) -> None:
    source = wander_file(tmp_path, "wav")
    with pytest.raises(ValueError, match="must divide"):
        sn.open_replay(source, tracking=MESH, samples_per_rev=SPR, block_samples=100)
    with pytest.raises(ValueError, match="tacho channel"):
        sn.open_replay(source, tracking=sn.Tracking(mode="tacho"), samples_per_rev=SPR,
                       block_samples=BLOCK)
    with pytest.raises(ValueError, match="'a9' is not among"):
        sn.open_replay(source, tracking=sn.Tracking(mode="mesh", nominal_speed_rpm=600,
                                                    mesh_order=TEETH, reference_channel="a9"),
                       samples_per_rev=SPR, block_samples=BLOCK)


def test_plant_node_applies_drives() -> None:
    node = sn.PlantNode(Config())
    info = node.info()
    assert info.source == "plant" and node.drive_outcome() == "applied"
    assert [c.mounting for c in info.channels] == ["gear_tangential"] * 3
    assert [c.angle_deg for c in info.channels] == [0.0, 240.0, 120.0]
    spr = info.samples_per_rev
    quiet = [sn.PlantNode(Config()) for _ in range(2)]
    pushed = quiet[1].step(np.full((3, spr), 50.0))
    still = quiet[0].step(None)
    assert pushed is not None and still is not None
    assert not np.allclose(pushed.samples, still.samples)
