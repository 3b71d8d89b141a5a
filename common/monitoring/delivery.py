"""Which alerts a webhook notifier delivers, in what order, and what it remembers.

Pure: no bus, no HTTP, no clock. Alerts are ordered by ``(t_ns, id)`` — the monitor's time
of raising, which keeps order across monitor and sensor-node restarts where revolutions start
again from 0. A notifier remembers, per rig, the :class:`Mark` of the last alert it has dealt
with (delivered, or passed over by its severity filter); it deals with an alert exactly when
the alert comes after its rig's mark. So the stored history replayed on start, the live
stream, and both again after a restart, each reach the webhook once, in order.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from meshguard.common.wire.messages import SEVERITY_RANK, Alert

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 30.0


@dataclass(frozen=True, order=True)
class Mark:
    """The last alert dealt with: its raising time (ns) and id."""

    t_ns: int
    id: str


def mark(alert: Alert) -> Mark:
    return Mark(alert.t_ns, alert.id)


def is_new(alert: Alert, last: Mark | None) -> bool:
    """Whether ``alert`` comes after ``last`` (every alert is new to a rig without a mark)."""
    return last is None or mark(alert) > last


def wanted(alert: Alert, severity: str) -> bool:
    """Whether a notifier filtering at ``severity`` sends ``alert``: at or above it, and the
    clearing of any condition (so the receiver learns that an alarm has ended)."""
    return alert.cleared or SEVERITY_RANK[alert.severity] >= SEVERITY_RANK[severity]


def in_order(alerts: list[Alert]) -> list[Alert]:
    """``alerts`` by ``(t_ns, id)``, one per id."""
    unique = {a.id: a for a in alerts}
    return sorted(unique.values(), key=mark)


def payload(alert: Alert) -> dict[str, Any]:
    """The JSON object POSTed for ``alert``: its type and every field."""
    out: dict[str, Any] = {"type": alert.TYPE}
    for f in dataclasses.fields(alert):
        value = getattr(alert, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def backoff_s(attempt: int) -> float:
    """Seconds to wait before retry ``attempt`` (1, 2, …): doubling from
    :data:`BACKOFF_START_S` up to :data:`BACKOFF_MAX_S`."""
    return float(min(BACKOFF_START_S * 2 ** max(attempt - 1, 0), BACKOFF_MAX_S))


def dump_marks(marks: dict[str, Mark]) -> str:
    return json.dumps({"version": 1, "rigs": {rig: {"t_ns": m.t_ns, "id": m.id}
                                              for rig, m in sorted(marks.items())}})


def load_marks(text: str) -> dict[str, Mark]:
    """Marks from :func:`dump_marks`' text; ValueError naming what is wrong."""
    try:
        data = json.loads(text)
        rigs = data["rigs"]
        marks = {str(rig): Mark(int(m["t_ns"]), str(m["id"])) for rig, m in rigs.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"not a notifier state file ({type(exc).__name__}: {exc})") from None
    if data.get("version") != 1:
        raise ValueError(f"state file version {data.get('version')!r}, expected 1")
    return marks
