"""The alert store on real failing file systems (services/monitor/store.py): SQLite in WAL
mode; a full, read-only, corrupt or locked store keeps every record pending, says so once
(``store_failed``), retries with back-off and stores them when it works again; a corrupt file
is moved aside; what is pending at shutdown is spilled beside the store and re-imported at the
next start. A full disk is a tmpfs of its own (root) or RLIMIT_FSIZE (anyone); the read-only
one a read-only bind mount (root)."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from contextlib import AbstractContextManager
from pathlib import Path

import pytest

from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring.store_guard import StoreGuard
from meshguard.common.wire.messages import Alert
from meshguard.services.monitor.store import (
    SPILL_SUFFIX,
    AlertStore,
    StartRecord,
    StoreKeeper,
    ToothBaselineRecord,
    parse_record,
    record_json,
)
from tests.small_fs import file_size_limit, mounted

GUARD = StoreGuard(queue_bound=100, retry_first_s=1.0, retry_max_s=8.0)


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def alert(rev: int, kind: str = "tooth_fault", severity: str = "alarm") -> Alert:
    return Alert(rig="rig1", seq=rev, id=f"rig1:{kind}:{rev}:raise:test", kind=kind,
                 severity=severity, rev=rev, message="m", evidence={"x": 1.0},
                 angle_span_deg=(10.0, 20.0))


def keeper(path: Path, clock: Clock) -> StoreKeeper:
    return StoreKeeper(path, "rig1", 7, GUARD, clock=clock)


def changes(k: StoreKeeper) -> list[tuple[str, str | None]]:
    return [(r.change, r.fault) for r in k.take_reports()]


@pytest.fixture
def clock() -> Clock:
    return Clock()


def test_the_store_runs_in_wal_mode_and_records_each_start(tmp_path: Path,
                                                           clock: Clock) -> None:
    path = tmp_path / "alerts.sqlite"
    k = keeper(path, clock)
    k.add(alert(3))
    assert changes(k) == [] and k.counters()["store_written"] == 2  # the start and the alert
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    assert db.execute("SELECT rig, epoch FROM monitor_starts").fetchall() == [("rig1", 7)]
    k.close()


@pytest.fixture(params=["tmpfs", "rlimit_fsize"])
def full_disk(request: pytest.FixtureRequest, tmp_path: Path, clock: Clock
              ) -> Iterator[tuple[StoreKeeper, AbstractContextManager[None]]]:
    """A working keeper, and a context in which its disk is full: a tmpfs filled up, or this
    process's RLIMIT_FSIZE at 0 (no write to any file: a write-ahead log that a new connection
    starts afresh at offset 0 would fit under any other limit)."""
    if request.param == "tmpfs":
        with mounted(tmp_path / "fs", 512 * 1024) as fs:
            yield keeper(fs.root / "alerts.sqlite", clock), fs.full()
    else:
        yield keeper(tmp_path / "alerts.sqlite", clock), file_size_limit(0)


def test_a_full_disk_keeps_the_alerts_pending_says_so_once_and_stores_them_later(
        full_disk: tuple[StoreKeeper, AbstractContextManager[None]], clock: Clock) -> None:
    k, full = full_disk
    k.add(alert(1))
    with full:
        k.add(alert(2, "sensor_gap", "warning"))
        [raised] = k.take_reports()
        assert raised.change == "raise" and raised.fault in ("full", "io")  # io: EFBIG
        k.add(alert(3))  # waits: the back-off
        clock.now += 0.9
        k.flush()
        assert k.take_reports() == [] and k.counters()["store_failures"] == 1
        # the pending ones, after the stored one where the store can still be opened to read
        # (RLIMIT_FSIZE 0 lets a new connection write nothing, not even its log's header)
        assert [a.rev for a in k.query()] in ([1, 2, 3], [2, 3])
        assert [a.rev for a in k.query(min_severity="alarm", from_rev=2)] == [3]
        failures = k.counters()["store_failures"]  # reads that failed count too
        clock.now += 0.2
        k.flush()  # still full
        assert k.take_reports() == [] and k.counters()["store_failures"] == failures + 1
        assert k.counters()["store_failed"] == 1 and k.counters()["store_pending"] == 2
    clock.now += 1.9
    k.flush()
    assert k.take_reports() == []  # 2 s after the second failure, not before
    clock.now += 0.2
    k.flush()
    assert changes(k) == [("clear", raised.fault)]
    assert k.counters()["store_failed"] == 0 and k.counters()["store_pending"] == 0
    k.close()
    again = AlertStore(k.path)
    assert [a.rev for a in again.query("rig1")] == [1, 2, 3]
    again.close()


def test_a_corrupt_store_is_moved_aside_and_a_new_one_started(tmp_path: Path,
                                                              clock: Clock) -> None:
    path = tmp_path / "alerts.sqlite"
    path.write_bytes(b"not a database " * 200)
    k = keeper(path, clock)
    raised, cleared = k.take_reports()
    assert (raised.change, raised.fault, cleared.change) == ("raise", "corrupt", "clear")
    assert raised.moved_to is not None
    moved = Path(raised.moved_to)
    assert moved.name.startswith("alerts.sqlite.corrupt-") and moved.parent == tmp_path
    assert moved.read_bytes() == b"not a database " * 200
    k.add(alert(5))
    assert [a.rev for a in k.query()] == [5] and k.counters()["store_recovered"] == 1
    k.close()


def test_a_store_that_cannot_be_read_is_moved_aside_as_corrupt(tmp_path: Path,
                                                               clock: Clock) -> None:
    """A valid SQLite file whose alert rows do not decode."""
    path = tmp_path / "alerts.sqlite"
    AlertStore(path).close()
    db = sqlite3.connect(path)
    with db:
        db.execute("INSERT INTO alerts VALUES ('x', 'rig1', 1, 1, 'tooth_fault', 2, 0, ?)",
                   (b"\xc1",))
    db.close()
    k = keeper(path, clock)
    assert changes(k) == [("raise", "corrupt"), ("clear", "corrupt")]
    assert k.earlier.active_kinds == frozenset()
    k.close()


def test_a_read_only_store_is_read_never_written_and_works_again_when_writable(
        tmp_path: Path, clock: Clock) -> None:
    with mounted(tmp_path / "fs", 1024 * 1024) as fs:
        earlier = AlertStore(fs.root / "alerts.sqlite")
        earlier.write([alert(1), ToothBaselineRecord("rig1", fd.Baseline(0.1, 0.01, 10))])
        earlier.close()
        view = fs.read_only_view(tmp_path / "ro")
        k = keeper(view / "alerts.sqlite", clock)
        [raised] = k.take_reports()
        assert raised.fault == "read_only" and "not writable" in raised.detail
        k.add(alert(2))
        assert [a.rev for a in k.query()] == [2]  # the stored ones cannot be read either
        fs.writable(view)
        clock.now += 1.0
        k.flush()
        assert changes(k) == [("clear", "read_only")]
        assert [a.rev for a in k.query()] == [1, 2]
        k.close()


def test_a_locked_store_waits_and_pending_records_are_spilled_at_shutdown(
        tmp_path: Path, clock: Clock) -> None:
    path = tmp_path / "alerts.sqlite"
    k = keeper(path, clock)
    other = sqlite3.connect(path, isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")  # another process holds the write lock
    four = alert(4)
    k.add(four)
    k.add(ToothBaselineRecord("rig1", fd.Baseline(0.2, 0.02, 10)))
    assert changes(k) == [("raise", "locked")]
    k.close()  # still locked: spilled
    spill = tmp_path / f"alerts.sqlite{SPILL_SUFFIX}"
    lines = spill.read_text().splitlines()
    assert [json.loads(line)["record"] for line in lines] == ["alert", "tooth_baseline"]
    assert parse_record(lines[0]) == four  # the alert's wire map, checked when read
    other.execute("ROLLBACK")
    other.close()
    again = keeper(path, clock)  # re-imported and stored; the spill is gone
    assert not spill.exists() and [a.rev for a in again.query()] == [4]
    assert changes(again) == [] and again.earlier.tooth is None  # stored after the read
    again.close()
    third = keeper(path, clock)
    assert third.earlier.tooth == fd.Baseline(0.2, 0.02, 10)
    assert third.earlier.active_kinds == frozenset({"tooth_fault"})
    third.close()


def test_a_spill_that_cannot_be_written_is_logged_not_raised(
        tmp_path: Path, clock: Clock, caplog: pytest.LogCaptureFixture) -> None:
    with mounted(tmp_path / "fs", 512 * 1024) as fs:
        k = keeper(fs.root / "alerts.sqlite", clock)
        fs.fill()
        k.add(alert(9))
        k.close()
        assert "could not be stored nor spilled" in caplog.text


def test_an_earlier_runs_store_failed_clears_at_the_next_start(tmp_path: Path,
                                                              clock: Clock) -> None:
    path = tmp_path / "alerts.sqlite"
    store = AlertStore(path)
    store.add(alert(1, "store_failed", "warning"))
    store.close()
    k = keeper(path, clock)
    assert changes(k) == [("clear", None)]
    k.close()


def test_a_bad_spill_line_is_skipped(tmp_path: Path, clock: Clock,
                                     caplog: pytest.LogCaptureFixture) -> None:
    spill = tmp_path / f"alerts.sqlite{SPILL_SUFFIX}"
    good = record_json(StartRecord("rig1", 5, 6))
    spill.write_text(f"{{not json\n{good}\n" + '{"record": "alert", "alert": []}\n')
    k = keeper(tmp_path / "alerts.sqlite", clock)
    assert "line 1 is not a record" in caplog.text and "line 3 is not a record" in caplog.text
    assert not spill.exists() and k.counters()["store_written"] == 2
    k.close()

