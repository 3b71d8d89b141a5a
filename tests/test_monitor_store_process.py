"""A failing alert store costs no live alert (issue 15): the monitor as a real process in the
closed loop, on a real router, with its store corrupt, on a full disk or on a read-only one.
The crack's alarm is published on time (revolution 20–22, as with a healthy store), a
``store_failed`` warning says what failed (and its clearing when the store works again), the
health counters and ``meshguard status`` say it too, the monitor never restarts, and once the
store works the history holds every alert. The full and read-only disks are a tmpfs of their
own (root: tests/small_fs.py; skipped with the reason otherwise)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import zenoh

from meshguard.common.wire import keys
from meshguard.common.wire.messages import Alert, Health, decode
from tests.conftest import Spawn
from tests.small_fs import mounted
from tests.test_monitor_process import ONSET, MonitorRecord, start

REVS = 40
CRACKED = {"scenario": "cracked", "fault_onset_rev": ONSET}


@pytest.fixture
def record(client: zenoh.Session) -> MonitorRecord:
    return MonitorRecord(client)


def run_cracked(spawn: Spawn, router: str, client: zenoh.Session, tmp_path: Path,
                record: MonitorRecord, data_dir: Path) -> subprocess.Popen[str]:
    """The closed loop with a crack from revolution 20 and the store in ``data_dir``, run to
    its end; the monitor."""
    monitor = start(spawn, router, client, tmp_path, {"plant": CRACKED,
                                                      "monitor": {"data_dir": str(data_dir)}},
                    revs=REVS)
    record.wait(lambda r: REVS - 1 in r.metrics, 120)
    return monitor


def live_alarm_and_store_failed(rec: MonitorRecord, fault: str) -> Alert:
    """The crack's alarm was live and on time, and one ``store_failed`` naming ``fault``
    was raised before it; that one."""
    [tooth] = [a for a in rec.alerts if a.kind == "tooth_fault"]
    assert tooth.severity == "alarm" and ONSET <= tooth.rev <= ONSET + 2, tooth
    assert tooth.tooth == 8
    [failed] = [a for a in rec.alerts if a.kind == "store_failed" and not a.cleared]
    assert failed.severity == "warning" and f"({fault}: " in failed.message, failed.message
    assert rec.alerts.index(failed) < rec.alerts.index(tooth)
    assert not [a for a in rec.alerts if a.kind not in ("tooth_fault", "indicator_excursion",
                                                        "store_failed")]
    return failed


def never_restarted(monitor: subprocess.Popen[str], tmp_path: Path) -> None:
    assert monitor.poll() is None  # still the first process: no crash, no restart
    log = (tmp_path / "proc0.log").read_text()  # the monitor is the first one started
    assert log.count("monitor up") == 1 and "Traceback" not in log, log


def cleared(rec: MonitorRecord, timeout: float) -> Alert:
    """The clearing of ``store_failed`` (the store is retried with back-off up to 30 s)."""
    rec.wait(lambda r: any(a.kind == "store_failed" and a.cleared for a in r.alerts), timeout)
    return next(a for a in rec.alerts if a.kind == "store_failed" and a.cleared)


def history_has_everything(client: zenoh.Session, rec: MonitorRecord) -> None:
    replies = client.get(keys.topic("rig1", f"{keys.MONITOR_ALERT_HISTORY}/**"), timeout=5.0)
    stored = {decode(r.ok.payload.to_bytes(), Alert).id for r in replies if r.ok is not None}
    assert {a.id for a in rec.collect().alerts} <= stored


def test_a_corrupt_store_is_moved_aside_and_costs_no_alert(
        router: str, spawn: Spawn, tmp_path: Path, client: zenoh.Session,
        record: MonitorRecord) -> None:
    data = tmp_path / "data"
    data.mkdir()
    (data / "alerts.sqlite").write_bytes(b"\x00garbage, not SQLite" * 100)
    monitor = run_cracked(spawn, router, client, tmp_path, record, data)
    failed = live_alarm_and_store_failed(record, "corrupt")
    assert "moved aside to" in failed.message and failed.rev == 0
    [moved] = data.glob("alerts.sqlite.corrupt-*")
    assert moved.read_bytes() == b"\x00garbage, not SQLite" * 100
    assert cleared(record, 10).rev == 0  # the new store works at once
    never_restarted(monitor, tmp_path)
    history_has_everything(client, record)


def test_a_full_disk_costs_no_alert_is_reported_and_the_alerts_are_stored_later(
        router: str, spawn: Spawn, tmp_path: Path, client: zenoh.Session,
        record: MonitorRecord) -> None:
    with mounted(tmp_path / "fs", 1024 * 1024) as fs:
        fs.fill()  # before the monitor starts: not even a new store fits
        monitor = run_cracked(spawn, router, client, tmp_path, record, fs.root)
        failed = live_alarm_and_store_failed(record, "full")
        assert failed.rev == 0  # found at the start
        [reply] = [r for r in client.get(keys.health("rig1", "monitor"), timeout=5.0) if r.ok]
        counters = decode(reply.ok.payload.to_bytes(), Health).counters
        assert counters["store_failed"] == 1 and counters["store_pending"] >= 2
        status = spawn("status", "--router", router)
        out, _ = status.communicate(timeout=60)
        assert status.returncode == 0 and "STORE FAILED" in next(
            line for line in out.splitlines() if " monitor " in line), out
        fs.free()
        cleared(record, 60)
        never_restarted(monitor, tmp_path)
        history_has_everything(client, record)


def test_a_read_only_store_costs_no_alert_and_is_used_once_writable(
        router: str, spawn: Spawn, tmp_path: Path, client: zenoh.Session,
        record: MonitorRecord) -> None:
    with mounted(tmp_path / "fs", 1024 * 1024) as fs:
        view = fs.read_only_view(tmp_path / "ro")
        monitor = run_cracked(spawn, router, client, tmp_path, record, view)
        live_alarm_and_store_failed(record, "read_only")
        fs.writable(view)
        cleared(record, 60)
        never_restarted(monitor, tmp_path)
        history_has_everything(client, record)
        assert (fs.root / "alerts.sqlite").exists()
