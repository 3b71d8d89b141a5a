"""A service's health: the counters and last error its ``health/<service>`` query answers.

The bus (common/transport/bus.py) knows a service's publishers and inboxes, so most counters come
from
it: :func:`counters` turns them into the named counts of a
:class:`~meshguard.common.wire.messages.Health`
message. Names:

- ``published/<topic>``: messages this process published on ``<topic>`` (its publisher's
  ``seq``);
- ``rejected/<reason>``: messages its inboxes rejected, by reason (docs/wire-format.md §6);
- ``gaps``: messages missing by ``seq``; ``overflow``: samples dropped by a full inbox;
- ``stream_restarts``: new sensor streams (a restarted sensor node) its sensor stream's clock
  took after the first (common/wire/stream_clock.py), its revolution assembly starting afresh
  on each; ``incomplete_revs``: revolutions it could not complete;
- whatever a service adds with ``Bus.add_counters`` (``late_drives``, …); the monitor's alert
  store: ``store_failed`` (1 while it fails: the ``store_failed`` alert is raised),
  ``store_pending`` (records waiting to be stored), ``store_failures`` (failed attempts),
  ``store_dropped`` (records dropped by the full queue), ``store_recovered`` (corrupt stores
  moved aside), ``store_written`` (records stored).

The last error is the later of the last WARNING/ERROR record logged under ``meshguard``
(:class:`LastError`, one per process) and the last rejected message.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

MAX_ERROR_CHARS = 512
Stamped = tuple[int, str]  # (wall clock ns, text)


@dataclass(frozen=True)
class InboxCounts:
    """What one inbox counted (a snapshot)."""

    rejects: Mapping[str, int]
    gaps: int
    overflow: int
    stream_restarts: int = 0
    incomplete_revs: int = 0


def counters(published: Mapping[str, int], inboxes: Iterable[InboxCounts],
             extra: Iterable[Mapping[str, int]] = ()) -> dict[str, int]:
    """The named counters (module docstring) of a service with these publishers (topic →
    messages sent), inboxes and service-specific counts."""
    out: dict[str, int] = {f"published/{topic}": n for topic, n in sorted(published.items())}
    rejected: Counter[str] = Counter()
    totals: Counter[str] = Counter()
    for box in inboxes:
        rejected.update(box.rejects)
        totals.update(gaps=box.gaps, overflow=box.overflow,
                      stream_restarts=box.stream_restarts, incomplete_revs=box.incomplete_revs)
    out.update({f"rejected/{reason}": n for reason, n in sorted(rejected.items())})
    out.update({name: totals[name] for name in ("gaps", "overflow", "stream_restarts",
                                                  "incomplete_revs")})
    for more in extra:
        out.update(more)
    return out


def latest(*stamped: Stamped | None) -> Stamped | None:
    """The most recent of some (time, text) pairs, or None."""
    found = [s for s in stamped if s is not None]
    return max(found, key=lambda s: s[0]) if found else None


def clip(text: str) -> str:
    """``text`` cut to the :data:`MAX_ERROR_CHARS` a health message carries."""
    return text if len(text) <= MAX_ERROR_CHARS else text[:MAX_ERROR_CHARS - 1] + "…"


class LastError(logging.Handler):
    """Remembers the last WARNING-or-worse record it handles as (t_ns, "LEVEL message")."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.last: Stamped | None = None

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
        except (TypeError, ValueError):  # a bad format string in someone's log call
            text = str(record.msg)
        self.last = (int(record.created * 1e9), clip(f"{record.levelname} {text}"))


_HANDLER_LOCK = threading.Lock()


def last_error_handler() -> LastError:
    """This process's :class:`LastError`, installed on the ``meshguard`` logger on first use."""
    logger = logging.getLogger("meshguard")
    with _HANDLER_LOCK:
        for handler in logger.handlers:
            if isinstance(handler, LastError):
                return handler
        handler = LastError()
        logger.addHandler(handler)
        return handler


@dataclass
class Uptime:
    """Seconds since this object was made (monotonic clock)."""

    started: float = field(default_factory=time.monotonic)

    def seconds(self) -> float:
        return max(0.0, time.monotonic() - self.started)


# -- what `meshguard status` shows -----------------------------------------------------------


def summary(health: Mapping[str, Any], now_ns: int) -> dict[str, Any]:
    """The key figures of one health reply (a :class:`Health` as a dict, as ``status --json``
    prints it): uptime (s), ``rejected`` (over every reason), ``gaps``, ``overflow``,
    ``stream_restarts``, ``store_failed`` (the monitor's alert store fails), the last error
    and its age (s, None without one)."""
    c = health["counters"]
    t_ns = health.get("last_error_t_ns")
    return {"uptime_s": float(health["uptime_s"]),
            "rejected": int(sum(v for k, v in c.items() if k.startswith("rejected/"))),
            **{k: int(c.get(k, 0)) for k in ("gaps", "overflow", "stream_restarts")},
            "store_failed": bool(c.get("store_failed", 0)),
            "last_error": health.get("last_error"),
            "last_error_age_s": None if t_ns is None else max(0.0, (now_ns - t_ns) / 1e9)}


def duration(seconds: float) -> str:
    """``seconds`` as a short text: ``42s``, ``7m03s``, ``5h12m``, ``3d04h``."""
    s = int(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


def table(rows: Iterable[Mapping[str, Any]], now_ns: int, *, width: int = 64) -> list[str]:
    """The lines of ``meshguard status``, one per live service: rig, service, pid, uptime,
    rejected, gaps and the last error with its age (cut to ``width`` characters; after
    ``STORE FAILED:`` while the monitor's alert store fails), from rows
    with ``rig``, ``service``, ``pid`` and ``health`` (a :class:`Health` as a dict, or None:
    a live token without a health reply, which the line says)."""
    lines = [f"{'rig':12s} {'service':11s} {'pid':>7s} {'uptime':>7s} {'rejected':>8s} "
             f"{'gaps':>6s}  last error"]
    for row in rows:
        start = f"{row['rig']!s:12s} {row['service']!s:11s} {row['pid']!s:>7s}"
        if row["health"] is None:
            lines.append(f"{start} {'-':>7s} {'-':>8s} {'-':>6s}  (alive, but no health reply)")
            continue
        s = summary(row["health"], now_ns)
        error = ("-" if s["last_error"] is None
                 else f"{duration(s['last_error_age_s'])} ago: {s['last_error']}")
        if s["store_failed"]:
            error = f"STORE FAILED: {error}"
        if len(error) > width:
            error = error[:width - 1] + "…"
        lines.append(f"{start} {duration(s['uptime_s']):>7s} {s['rejected']:>8d} "
                     f"{s['gaps']:>6d}  {error}")
    return lines
