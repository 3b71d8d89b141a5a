"""Durable alert history and learned baselines: one SQLite file under the data directory.

Per rig it keeps the last tooth-fault residual baseline (``baselines``) and the last
indicator baseline (``indicator_baselines``, the baseline file's JSON) learned by a monitor
of that rig; which of them a monitor uses is decided by
``meshguard.common.monitoring.monitor_baseline``.

An alert's ``id`` is its primary key, so storing the same alert twice (a restart replaying
a revolution) keeps one copy. Every write commits before the alert is published.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.fault_detection import Baseline
from meshguard.common.monitoring.monitor_signals import SEPARATOR
from meshguard.common.wire.messages import MAX_REV, SEVERITY_RANK, Alert, decode

SCHEMA = """
CREATE TABLE IF NOT EXISTS alerts (
    id TEXT PRIMARY KEY, rig TEXT NOT NULL, rev INTEGER NOT NULL, t_ns INTEGER NOT NULL,
    kind TEXT NOT NULL, severity INTEGER NOT NULL, cleared INTEGER NOT NULL,
    message BLOB NOT NULL);
CREATE INDEX IF NOT EXISTS alerts_by_rev ON alerts (rig, rev);
CREATE TABLE IF NOT EXISTS baselines (
    rig TEXT PRIMARY KEY, mean REAL NOT NULL, std REAL NOT NULL, revs INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS indicator_baselines (rig TEXT PRIMARY KEY, json TEXT NOT NULL);
"""


class AlertStore:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.db = sqlite3.connect(path, check_same_thread=False)
        self.db.executescript(SCHEMA)

    def close(self) -> None:
        self.db.close()

    def add(self, alert: Alert) -> bool:
        """Store ``alert``; False if one with its id is already there."""
        with self.db:
            cur = self.db.execute(
                "INSERT OR IGNORE INTO alerts VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (alert.id, alert.rig, alert.rev, alert.t_ns, alert.kind,
                 SEVERITY_RANK[alert.severity], int(alert.cleared), alert.encode()))
        return cur.rowcount == 1

    def query(self, rig: str | None = None, *, from_rev: int | None = None,
              to_rev: int | None = None, min_severity: str = "info") -> list[Alert]:
        """Alerts in revolution order, filtered by rig, revolution range and severity;
        ValueError for a revolution outside [0, MAX_REV] (SQLite holds only int64)."""
        for name, rev in (("from_rev", from_rev), ("to_rev", to_rev)):
            if rev is not None and not 0 <= rev <= MAX_REV:
                raise ValueError(f"{name}={rev}: a revolution in [0, {MAX_REV}]")
        sql = "SELECT message FROM alerts WHERE severity >= ?"
        args: list[object] = [SEVERITY_RANK[min_severity]]
        for clause, value in (("rig = ?", rig), ("rev >= ?", from_rev), ("rev <= ?", to_rev)):
            if value is not None:
                sql += f" AND {clause}"
                args.append(value)
        rows = self.db.execute(sql + " ORDER BY rev, t_ns, id", args).fetchall()
        return [decode(row[0], Alert) for row in rows]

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
        with self.db:
            self.db.execute("INSERT OR REPLACE INTO baselines VALUES (?, ?, ?, ?)",
                            (rig, baseline.median_m_per_s2, baseline.scaled_mad_m_per_s2,
                             baseline.revs))

    def load_baseline(self, rig: str) -> Baseline | None:
        row = self.db.execute("SELECT mean, std, revs FROM baselines WHERE rig = ?",
                              (rig,)).fetchone()
        return None if row is None else Baseline(float(row[0]), float(row[1]), int(row[2]))

    def save_indicator_baseline(self, rig: str, baseline: ib.Baseline) -> None:
        with self.db:
            self.db.execute("INSERT OR REPLACE INTO indicator_baselines VALUES (?, ?)",
                            (rig, baseline.to_json()))

    def load_indicator_baseline(self, rig: str) -> ib.Baseline | None:
        """The stored indicator baseline; BaselineError if what is stored is malformed."""
        row = self.db.execute("SELECT json FROM indicator_baselines WHERE rig = ?",
                              (rig,)).fetchone()
        return None if row is None else ib.Baseline.from_json(str(row[0]))
