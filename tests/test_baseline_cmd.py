"""``meshguard baseline learn`` as a process: the real recordings, bad files, no overwrite."""

from __future__ import annotations

import gzip
from pathlib import Path

from meshguard.common.monitoring.indicator_baseline import Baseline, learn_baseline
from meshguard.common.sources.sensor_node import Tracking, open_replay
from tests.conftest import GFD, needs_gfd
from tests.test_export import meshguard

GFD_OPTIONS = ("--fs-hz", "12800", "--mesh-order", "32", "--shaft-rpm", "1785")


@needs_gfd
def test_learns_the_real_healthy_gearbox(tmp_path: Path) -> None:
    out = tmp_path / "healthy.json"
    source = f"csv:{GFD / 'h30hz0.csv.gz'}"
    done = meshguard("baseline", "learn", "--source", source, *GFD_OPTIONS, "--end-s", "3.5",
                     "--channels", "a1,a3", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "100%" in done.stderr  # the progress bar ran to the end
    got = Baseline.from_json(out.read_text())
    node = open_replay(source, tracking=Tracking(mode="mesh", nominal_speed_rpm=1785,
                                                 mesh_order=32),
                       samples_per_rev=512, block_samples=64, fs_hz=12800,
                       channels=["a1", "a3"], end_s=3.5)
    assert got == learn_baseline(node.domain.by_revolution(), channels=["a1", "a3"], teeth=32)
    assert got.channels == ("a1", "a3") and got.teeth == 32 and got.learned_revs >= 90
    again = meshguard("baseline", "learn", "--source", source, *GFD_OPTIONS, "--out", str(out))
    assert again.returncode == 2 and "--force" in again.stderr  # never silently replaced


def _one_line_error(done: object, *needles: str) -> None:
    assert done.returncode == 2  # type: ignore[attr-defined]
    lines = done.stderr.strip().splitlines()  # type: ignore[attr-defined]
    assert len(lines) == 1 and all(n in lines[0] for n in needles), lines


def test_bad_sources_fail_in_one_line(tmp_path: Path) -> None:
    out = str(tmp_path / "b.json")
    cut = tmp_path / "cut.csv.gz"
    rows = "".join(f"{i * 0.37 % 1:.6f},{i * 0.71 % 1:.6f}\n" for i in range(20000))
    whole = gzip.compress(("a1,a2\n" + rows).encode())
    cut.write_bytes(whole[: len(whole) // 2])
    _one_line_error(meshguard("baseline", "learn", "--source", f"csv:{cut}", "--fs-hz",
                              "12800", "--out", out), str(cut))
    short = tmp_path / "short.csv"
    short.write_text("a1\n" + "0.5\n" * 2000)
    _one_line_error(meshguard("baseline", "learn", "--source", f"csv:{short}", "--fs-hz",
                              "5120", "--channels", "a9", "--out", out), "a9")
    _one_line_error(meshguard("baseline", "learn", "--source", f"csv:{short}", "--fs-hz",
                              "5120", "--order-tracking", "none", "--out", out),
                    "revolutions")
    _one_line_error(meshguard("baseline", "learn", "--source", f"nope:{short}", "--out", out),
                    "nope")
    assert not Path(out).exists()
