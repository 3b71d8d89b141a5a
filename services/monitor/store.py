"""Durable alert history and learned baselines: one SQLite file (WAL mode) under the state
directory, and the keeper that lets it fail without costing a live alert.

:class:`AlertStore` is the SQLite I/O. Per rig it keeps the alerts (an alert's ``id`` is its
primary key, so storing one twice keeps one copy), the last tooth-fault residual baseline
(``baselines``) and the last indicator baseline (``indicator_baselines``, the baseline file's
JSON) learned by a monitor of that rig -- which of them a monitor uses is decided by
``meshguard.common.monitoring.monitor_baseline`` -- and each monitor's start
(``monitor_starts``: the write that tells at once whether the store works). Every failure
(``sqlite3``'s or the file system's) is raised as :class:`StoreError` with its
:data:`~meshguard.common.monitoring.store_guard.StoreFault`.

:class:`StoreKeeper` is how the monitor uses it: a record is published first and then handed
to :meth:`StoreKeeper.add`, which queues it and writes the queue when
``meshguard.common.monitoring.store_guard.StoreGuard`` says so (at once while the store works;
with back-off while it fails). A failure is reported (:meth:`StoreKeeper.take_reports`, the
monitor's ``store_failed`` alert and its clearing) and never raised; a corrupt file is moved
aside as ``alerts.sqlite.corrupt-<UTC time>`` (with its ``-wal`` and ``-shm``) and a new store
started. History queries see the stored alerts and the pending ones. At shutdown the queue is
written, or else spilled to ``alerts.sqlite.pending.jsonl`` beside the store (one JSON object
a line: ``{"record": "alert", "alert": <the alert's wire map>}``, or a baseline or a start) and
re-imported at the next start.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from meshguard.common.errors import MeshGuardError
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.delivery import payload
from meshguard.common.monitoring.fault_detection import Baseline
from meshguard.common.monitoring.monitor_signals import SEPARATOR
from meshguard.common.monitoring.store_guard import StoreFault, StoreGuard, StoreReport
from meshguard.common.wire.messages import (
    MAX_REV,
    SCHEMA_VERSION,
    SEVERITY_RANK,
    Alert,
    MessageError,
    decode,
    from_map,
)

log = logging.getLogger("meshguard.monitor.store")
BUSY_TIMEOUT_S = 0.2  # longest wait for a lock held by another connection (the loop waits)
SPILL_SUFFIX = ".pending.jsonl"
# A connection that met a full disk or a lock is kept (closing it would checkpoint its log
# into the full disk); any other is closed and opened afresh (one that fell back to read-only,
# say, never writes again).
REUSABLE: frozenset[StoreFault] = frozenset({"full", "locked"})
T = TypeVar("T")

SCHEMA = """
CREATE TABLE IF NOT EXISTS alerts (
    id TEXT PRIMARY KEY, rig TEXT NOT NULL, rev INTEGER NOT NULL, t_ns INTEGER NOT NULL,
    kind TEXT NOT NULL, severity INTEGER NOT NULL, cleared INTEGER NOT NULL,
    message BLOB NOT NULL);
CREATE INDEX IF NOT EXISTS alerts_by_rev ON alerts (rig, rev);
CREATE TABLE IF NOT EXISTS baselines (
    rig TEXT PRIMARY KEY, mean REAL NOT NULL, std REAL NOT NULL, revs INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS indicator_baselines (rig TEXT PRIMARY KEY, json TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS monitor_starts (
    rig TEXT NOT NULL, t_ns INTEGER NOT NULL, epoch INTEGER NOT NULL);
"""

# primary result codes (https://sqlite.org/rescode.html) → what failed
_SQLITE_FAULTS: dict[int, StoreFault] = {
    5: "locked", 6: "locked", 8: "read_only", 11: "corrupt", 13: "full", 26: "corrupt"}
_ERRNO_FAULTS: dict[int, StoreFault] = {
    errno.ENOSPC: "full", errno.EDQUOT: "full", errno.EFBIG: "full",
    errno.EROFS: "read_only", errno.EACCES: "read_only", errno.EPERM: "read_only"}


class StoreError(MeshGuardError):
    """The alert store failed: ``fault`` says how (full, read_only, corrupt, locked, io),
    ``detail`` is the error's text. The monitor reports it (``store_failed``) and goes on."""

    exit_status = 1

    def __init__(self, fault: StoreFault, detail: str) -> None:
        super().__init__(f"the alert store failed ({fault}): {detail}")
        self.fault, self.detail = fault, detail


def classify(exc: sqlite3.Error | OSError) -> StoreFault:
    """The fault of an error of SQLite (its result code) or of the file system (errno)."""
    if isinstance(exc, sqlite3.Error):
        code = getattr(exc, "sqlite_errorcode", None)
        return "io" if code is None else _SQLITE_FAULTS.get(code & 0xFF, "io")
    return _ERRNO_FAULTS.get(exc.errno or 0, "io")


@contextlib.contextmanager
def _translated() -> Iterator[None]:
    try:
        yield
    except (sqlite3.Error, OSError) as exc:
        raise StoreError(classify(exc), str(exc) or type(exc).__name__) from exc


def check_revs(from_rev: int | None, to_rev: int | None) -> None:
    """ValueError for a revolution outside [0, MAX_REV] (SQLite holds only int64)."""
    for name, rev in (("from_rev", from_rev), ("to_rev", to_rev)):
        if rev is not None and not 0 <= rev <= MAX_REV:
            raise ValueError(f"{name}={rev}: a revolution in [0, {MAX_REV}]")


def selected(alert: Alert, rig: str | None, from_rev: int | None, to_rev: int | None,
             min_severity: str) -> bool:
    """Whether a history query (:meth:`AlertStore.query`'s filters) selects ``alert``."""
    return ((rig is None or alert.rig == rig) and SEVERITY_RANK[alert.severity]
            >= SEVERITY_RANK[min_severity] and (from_rev is None or alert.rev >= from_rev)
            and (to_rev is None or alert.rev <= to_rev))


def history_order(alerts: Sequence[Alert]) -> list[Alert]:
    """``alerts`` one per id, in revolution order (then raising time, then id)."""
    return sorted({a.id: a for a in alerts}.values(), key=lambda a: (a.rev, a.t_ns, a.id))


# -- records ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ToothBaselineRecord:
    rig: str
    baseline: Baseline


@dataclass(frozen=True)
class IndicatorBaselineRecord:
    rig: str
    baseline: ib.Baseline


@dataclass(frozen=True)
class StartRecord:
    """A monitor of ``rig`` with bus epoch ``epoch`` started at ``t_ns`` (ns, Unix epoch)."""

    rig: str
    t_ns: int
    epoch: int


Record = Alert | ToothBaselineRecord | IndicatorBaselineRecord | StartRecord


def record_json(record: Record) -> str:
    """One line of the spill file."""
    body: dict[str, Any]
    if isinstance(record, Alert):
        body = {"record": "alert", "alert": {**payload(record), "v": SCHEMA_VERSION}}
    elif isinstance(record, StartRecord):
        body = {"record": "start", "rig": record.rig, "t_ns": record.t_ns,
                "epoch": record.epoch}
    else:
        body = {"record": ("tooth_baseline" if isinstance(record, ToothBaselineRecord)
                           else "indicator_baseline"),
                "rig": record.rig, "json": record.baseline.to_json()}
    return json.dumps(body, separators=(",", ":"))


def parse_record(line: str) -> Record:
    """A record from :func:`record_json`'s line; ValueError naming what is wrong."""
    try:
        body = json.loads(line)
        kind = body["record"]
        if kind == "alert":
            return from_map(body["alert"], Alert)
        if kind == "start":
            return StartRecord(str(body["rig"]), int(body["t_ns"]), int(body["epoch"]))
        if kind == "tooth_baseline":
            return ToothBaselineRecord(str(body["rig"]), Baseline.from_json(body["json"]))
        if kind == "indicator_baseline":
            return IndicatorBaselineRecord(str(body["rig"]),
                                           ib.Baseline.from_json(body["json"]))
    except (ValueError, KeyError, TypeError, AttributeError) as exc:  # MessageError too
        raise ValueError(f"{type(exc).__name__}: {exc}") from None
    raise ValueError(f"unknown record {kind!r}")


# -- SQLite -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class EarlierRun:
    """What the store holds of the earlier runs of a rig: the alert kinds whose latest alert
    is raised, the raised excursions ((signal, indicator)), the last learned baselines (the
    indicator one as its JSON text, checked by whoever uses it)."""

    active_kinds: frozenset[str] = frozenset()
    active_excursions: frozenset[tuple[str, str]] = frozenset()
    tooth: Baseline | None = None
    indicators_json: str | None = None


class AlertStore:
    """The SQLite file at ``path`` (created with its directory, WAL mode); every method
    raises :class:`StoreError` when the store fails."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with _translated():
                path.parent.mkdir(parents=True, exist_ok=True)
                self.db = sqlite3.connect(path, timeout=BUSY_TIMEOUT_S,
                                          check_same_thread=False)
                try:
                    self.db.execute("PRAGMA journal_mode=WAL").fetchone()
                    self.db.executescript(SCHEMA)
                except sqlite3.Error:
                    self.db.close()
                    raise
        except StoreError as exc:  # SQLite says only "unable to open database file"
            if exc.fault == "io" and path.parent.is_dir() and not os.access(path.parent,
                                                                             os.W_OK):
                raise StoreError("read_only", f"{exc.detail} ({path.parent} is not "
                                              "writable)") from exc
            raise

    def close(self) -> None:
        with _translated():
            self.db.close()

    def write(self, records: Sequence[Record]) -> int:
        """Store ``records`` in one transaction; the number of alerts that were not there."""
        new = 0
        with _translated(), self.db:
            for r in records:
                if isinstance(r, Alert):
                    new += self.db.execute(
                        "INSERT OR IGNORE INTO alerts VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        (r.id, r.rig, r.rev, r.t_ns, r.kind, SEVERITY_RANK[r.severity],
                         int(r.cleared), r.encode())).rowcount
                elif isinstance(r, ToothBaselineRecord):
                    self.db.execute("INSERT OR REPLACE INTO baselines VALUES (?, ?, ?, ?)",
                                    (r.rig, r.baseline.median_m_per_s2,
                                     r.baseline.scaled_mad_m_per_s2, r.baseline.revs))
                elif isinstance(r, IndicatorBaselineRecord):
                    self.db.execute("INSERT OR REPLACE INTO indicator_baselines VALUES (?, ?)",
                                    (r.rig, r.baseline.to_json()))
                else:
                    self.db.execute("INSERT INTO monitor_starts VALUES (?, ?, ?)",
                                    (r.rig, r.t_ns, r.epoch))
        return new

    def add(self, alert: Alert) -> bool:
        """Store ``alert``; False if one with its id is already there."""
        return self.write([alert]) == 1

    def query(self, rig: str | None = None, *, from_rev: int | None = None,
              to_rev: int | None = None, min_severity: str = "info") -> list[Alert]:
        """Alerts in revolution order, filtered by rig, revolution range and severity;
        ValueError for a revolution outside [0, MAX_REV]."""
        check_revs(from_rev, to_rev)
        sql = "SELECT message FROM alerts WHERE severity >= ?"
        args: list[object] = [SEVERITY_RANK[min_severity]]
        for clause, value in (("rig = ?", rig), ("rev >= ?", from_rev), ("rev <= ?", to_rev)):
            if value is not None:
                sql += f" AND {clause}"
                args.append(value)
        with _translated():
            rows = self.db.execute(sql + " ORDER BY rev, t_ns, id", args).fetchall()
        try:
            return [decode(row[0], Alert) for row in rows]
        except MessageError as exc:
            raise StoreError("corrupt", f"a stored alert cannot be read: {exc}") from exc

    def active_kinds(self, rig: str) -> dict[str, Alert]:
        """For each kind, its latest alert if that one is not a clearing."""
        latest: dict[str, Alert] = {}
        for alert in self.query(rig):
            latest[alert.kind] = alert
        return {kind: a for kind, a in latest.items() if not a.cleared}

    def active_excursions(self, rig: str) -> set[tuple[str, str]]:
        """(signal, indicator) of every ``indicator_excursion`` whose latest alert is a
        raise (the evidence key ``<indicator>@<signal>`` names them)."""
        active: dict[tuple[str, str], bool] = {}
        for alert in self.query(rig):
            if alert.kind != "indicator_excursion":
                continue
            for key in alert.evidence:
                indicator, at, signal = key.partition(SEPARATOR)
                if at:
                    active[signal, indicator] = not alert.cleared
        return {pair for pair, raised in active.items() if raised}

    def save_baseline(self, rig: str, baseline: Baseline) -> None:
        self.write([ToothBaselineRecord(rig, baseline)])

    def load_baseline(self, rig: str) -> Baseline | None:
        with _translated():
            row = self.db.execute("SELECT mean, std, revs FROM baselines WHERE rig = ?",
                                  (rig,)).fetchone()
        return None if row is None else Baseline(float(row[0]), float(row[1]), int(row[2]))

    def indicator_baseline_json(self, rig: str) -> str | None:
        """The stored indicator baseline's JSON text (not checked)."""
        with _translated():
            row = self.db.execute("SELECT json FROM indicator_baselines WHERE rig = ?",
                                  (rig,)).fetchone()
        return None if row is None else str(row[0])

    def earlier_run(self, rig: str) -> EarlierRun:
        return EarlierRun(frozenset(self.active_kinds(rig)),
                          frozenset(self.active_excursions(rig)), self.load_baseline(rig),
                          self.indicator_baseline_json(rig))


def move_aside(path: Path) -> Path:
    """Rename the store at ``path`` (and its ``-wal``, ``-shm``) to
    ``<name>.corrupt-<UTC time>[-n]``; the new name."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
    with _translated():
        for suffix in ("-wal", "-shm"):
            side = path.with_name(path.name + suffix)
            if side.exists():
                os.replace(side, target.with_name(target.name + suffix))
        os.replace(path, target)
    return target


# -- the keeper -------------------------------------------------------------------------------


class StoreKeeper:
    """The alert store of one rig's monitor, as the module docstring says; thread-safe (the
    health thread reads :meth:`counters`)."""

    def __init__(self, path: Path, rig: str, epoch: int, guard: StoreGuard, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path, self.rig, self.guard, self.clock = path, rig, guard, clock
        self.spill_path = path.with_name(path.name + SPILL_SUFFIX)
        self.db: AlertStore | None = None
        self.reports: list[StoreReport] = []
        self.lock = threading.Lock()
        spilled = self._read_spill()
        self.spilled = bool(spilled)
        self.state = guard.initial_state(spilled)
        with self.lock:
            earlier = self._attempt(lambda db: db.earlier_run(rig), read=True)
        self.earlier = EarlierRun() if earlier is None else earlier
        if "store_failed" in self.earlier.active_kinds:
            self.state = guard.left_raised(self.state)
        self.add(StartRecord(rig, time.time_ns(), epoch))  # does the store take a write?

    def add(self, record: Record) -> None:
        """Queue ``record`` (already published) and write the queue if it is time."""
        with self.lock:
            self.state = self.guard.enqueue(self.state, record)
            self._flush(final=False)

    def flush(self) -> None:
        """Write the queue if it is time (the monitor's loop calls this)."""
        with self.lock:
            self._flush(final=False)

    def take_reports(self) -> list[StoreReport]:
        """The changes of the store's health since the last call (``store_failed``)."""
        with self.lock:
            reports, self.reports = self.reports, []
        return reports

    def counters(self) -> dict[str, int]:
        return self.guard.counters(self.state)

    def query(self, *, from_rev: int | None = None, to_rev: int | None = None,
              min_severity: str = "info") -> list[Alert]:
        """This rig's alerts, stored and pending, in revolution order (the stored ones
        only if the store can be read); ValueError for a revolution outside [0, MAX_REV]."""
        check_revs(from_rev, to_rev)
        with self.lock:
            stored = self._attempt(lambda db: db.query(
                self.rig, from_rev=from_rev, to_rev=to_rev, min_severity=min_severity),
                read=True)
            pending = [r for r in self.state.pending if isinstance(r, Alert)
                       and selected(r, self.rig, from_rev, to_rev, min_severity)]
        return history_order((stored or []) + pending)

    def close(self) -> None:
        """Write what is pending, else spill it beside the store; close the store."""
        with self.lock:
            self._flush(final=True)
            pending = self.state.pending
            if pending:
                try:
                    self._spill(pending)
                    log.warning("%d record(s) could not be stored: spilled to %s, stored at "
                                "the next start", len(pending), self.spill_path)
                except StoreError as exc:
                    log.error("%d record(s) could not be stored nor spilled (%s): they are "
                              "lost to the history", len(pending), exc)
            self._drop()

    # -- inside the lock ---------------------------------------------------------------------
    def _store(self) -> AlertStore:
        if self.db is None:
            self.db = AlertStore(self.path)
        return self.db

    def _drop(self) -> None:
        """Close the store; the next attempt opens it afresh."""
        if self.db is not None:
            with contextlib.suppress(StoreError):
                self.db.close()
            self.db = None

    def _attempt(self, action: Callable[[AlertStore], T], *, read: bool) -> T | None:
        """``action`` on the store, or None when it failed: the failure is judged
        (:class:`StoreGuard`; ``read``: it only reads), a corrupt store moved aside and
        ``action`` tried at once on a new one."""
        judge = self.guard.read_failed if read else self.guard.failed
        while True:
            try:
                return action(self._store())
            except StoreError as exc:
                if exc.fault not in REUSABLE:
                    self._drop()
                moved = self._move_aside() if self.guard.recovers(self.state, exc.fault) else None
                self.state, report = judge(self.state, exc.fault, exc.detail, now_s=self.clock(),
                                           moved_to=None if moved is None else str(moved))
                log.warning("%s%s", exc, "" if moved is None else f"; moved aside to {moved}")
                if report is not None:
                    self.reports.append(report)
                if moved is None:
                    return None

    def _move_aside(self) -> Path | None:
        try:
            return move_aside(self.path)
        except StoreError as exc:
            log.error("the corrupt alert store %s could not be moved aside: %s", self.path, exc)
            return None

    def _flush(self, *, final: bool) -> None:
        """Write the queue when :meth:`StoreGuard.due` (``final``: whatever the back-off)."""
        pending = self.state.pending
        if not pending or not (final or self.guard.due(self.state, self.clock())):
            return
        if self._attempt(lambda db: db.write(pending), read=False) is None:
            return
        self.state, report = self.guard.written(self.state, len(pending))
        if report is not None:
            self.reports.append(report)
            log.info("the alert store works again: %d record(s) stored", len(pending))
        if self.spilled:
            self.spilled = False
            try:
                self.spill_path.unlink(missing_ok=True)
            except OSError as exc:  # its records come again at the next start: stored once
                log.error("the spill %s is stored but cannot be removed: %s", self.spill_path,
                          exc)

    def _spill(self, records: Sequence[Record]) -> None:
        partial = self.spill_path.with_name(self.spill_path.name + ".partial")
        with _translated():
            partial.write_text("".join(record_json(r) + "\n" for r in records))
            os.replace(partial, self.spill_path)

    def _read_spill(self) -> list[Record]:
        """The records an earlier run spilled (a line that cannot be read is logged)."""
        try:
            lines = self.spill_path.read_text().splitlines()
        except FileNotFoundError:
            return []
        except OSError as exc:
            log.error("the spilled records in %s cannot be read: %s", self.spill_path, exc)
            return []
        records: list[Record] = []
        for number, line in enumerate(lines, 1):
            try:
                records.append(parse_record(line))
            except ValueError as exc:
                log.error("%s line %d is not a record, skipped: %s", self.spill_path, number,
                          exc)
        log.info("%d record(s) spilled by an earlier run re-imported from %s", len(records),
                 self.spill_path)
        return records
