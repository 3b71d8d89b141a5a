"""The monitor on a real gearbox, end to end through real processes and a real router:
``meshguard baseline learn`` on the first half of the healthy SpectraQuest recording h30hz0,
then ``meshguard run daq`` replaying a recording at 10 × real time into ``meshguard run
monitor``
with that baseline file. The second half of h30hz0 raises no alarm; the second half of the
broken-tooth b30hz0 raises ``indicator_excursion`` (a1's NB4 and sideband level factor, see
common/monitoring/indicator_baseline.py). The four housing channels have no fusion: every channel is
analysed, a1 the primary one.

Not ``--speed 0``: unpaced, the bridge publishes 750 blocks in about 50 ms, and the stream's
DROP congestion control loses some on the way to the monitor (a ``sensor_gap`` warning, as
designed), so the stream's last revolution -- what the test waits for -- may never arrive."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from meshguard.common.wire.messages import Alert, Metrics
from tests.closed_loop import toml
from tests.conftest import GFD, ROOT, Spawn, needs_gfd, wait_alive
from tests.test_monitor_process import MonitorRecord

HALF_S = 88832 / 12800 / 2  # each file holds 88 832 samples at 12.8 kHz
OPTIONS = ("--fs-hz", "12800", "--mesh-order", "32", "--shaft-rpm", "1785")
CONFIG = {"gear": {"teeth": 32, "speed_rpm": 1785.0}}

pytestmark = needs_gfd


@pytest.fixture(scope="module")
def healthy_baseline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("baseline") / "h30hz0-first-half.json"
    done = subprocess.run(
        [sys.executable, "-m", "meshguard.services.cli", "baseline", "learn", "--source",
         f"csv:{GFD / 'h30hz0.csv.gz'}", *OPTIONS, "--end-s", f"{HALF_S:.4f}", "--quiet",
         "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return out


def replay(spawn: Spawn, router: str, client: zenoh.Session, tmp_path: Path, name: str,
           baseline: Path) -> tuple[MonitorRecord, str]:
    """Replay the second half of ``name`` into a monitor with ``baseline``; what the monitor
    published up to the stream's last revolution, and its log."""
    record = MonitorRecord(client)
    config = tmp_path / "gfd.toml"
    config.write_text(toml({**CONFIG, "monitor": {"data_dir": str(tmp_path / "data"),
                                                  "baseline_file": str(baseline)}}))
    common = ("--router", router, "--config", str(config))
    spawn("run", "monitor", *common)
    wait_alive(client, "rig1", "monitor")
    daq = spawn("run", "daq", *common, "--source", f"csv:{GFD / f'{name}.csv.gz'}", *OPTIONS,
                "--start-s", f"{HALF_S:.4f}", "--speed", "10")
    assert daq.wait(timeout=60) == 0
    daq_log = (tmp_path / f"proc{len(spawn.procs) - 1}.log").read_text()
    found = re.search(r"daq stopped at sample (\d+)", daq_log)
    assert found, daq_log
    last_rev = int(found.group(1)) // 512 - 1
    record.wait(lambda r: last_rev in r.metrics, 60)
    monitor_log = (tmp_path / f"proc{len(spawn.procs) - 2}.log").read_text()
    return record.collect(), monitor_log


def test_healthy_second_half_raises_no_alarm(router: str, spawn: Spawn, tmp_path: Path,
                                              client: zenoh.Session,
                                              healthy_baseline: Path) -> None:
    rec, log = replay(spawn, router, client, tmp_path, "h30hz0", healthy_baseline)
    assert f"indicator baseline: {healthy_baseline}" in log  # said which, and from where
    assert "analysing a1, a2, a3, a4, primary a1" in log
    assert [a for a in rec.alerts if a.severity == "alarm"] == []
    last: Metrics = rec.metrics[max(rec.metrics)]
    assert {f"nb4@{c}" for c in ("a1", "a2", "a3", "a4")} <= last.values.keys()
    assert last.values["nb4"] == last.values["nb4@a1"]  # the primary under the plain name


def test_broken_tooth_raises_indicator_excursion(router: str, spawn: Spawn, tmp_path: Path,
                                                 client: zenoh.Session,
                                                 healthy_baseline: Path) -> None:
    rec, _ = replay(spawn, router, client, tmp_path, "b30hz0", healthy_baseline)
    excursions: list[Alert] = [a for a in rec.alerts if a.kind == "indicator_excursion"
                               and not a.cleared]
    assert excursions, [a.message for a in rec.alerts]
    first = excursions[0]
    assert first.severity == "alarm"
    named = {k for k in first.evidence if "@" in k}
    assert named & {"nb4@a1", "sideband_level_factor@a1"}, first.evidence
    base = json.loads(healthy_baseline.read_text())["channels"]["a1"]["indicators"]
    indicator = named.pop().split("@")[0]
    assert first.evidence["baseline_median"] == pytest.approx(base[indicator]["median"])
    assert f"Indicator {indicator} of a1" in first.message
    print("b30hz0:", "; ".join(f"rev {a.rev}: {a.message}" for a in excursions))
