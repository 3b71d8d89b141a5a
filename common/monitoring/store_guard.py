"""When the monitor's alert store has failed, what waits for it, and when to try it again: an
immutable state in and out (:class:`StoreGuard`, :class:`StoreState`).

The monitor publishes an alert first and then persists it (ARCHITECTURE.md, Deployment): the
alert, and each learned baseline, joins a queue of *pending* records, bounded by
``queue_bound`` (beyond it the oldest is dropped and counted: it was published, but is lost to
the history). The monitor writes the whole queue in one transaction when
:meth:`StoreGuard.due`. A write that fails (``full``, ``read_only``, ``corrupt``, ``locked``,
``io``: :data:`StoreFault`) leaves the queue as it was and is tried again after
``retry_first_s``, doubling up to ``retry_max_s`` (:meth:`StoreGuard.backoff_s`); the first
failure raises ``store_failed`` and the first write that succeeds after it clears it
(:class:`StoreReport`). A ``corrupt`` store is moved aside and a new one started
(:meth:`StoreGuard.recovers`), and then tried at once -- unless one was moved aside already
since the last success: then it is retried with back-off like any other fault, never moved
aside in a loop. A ``store_failed`` that an earlier run left raised (the store's history,
:meth:`StoreGuard.left_raised`) clears on the first write that succeeds.

Times are the caller's monotonic clock (s). Pure: no I/O, no clock; the records are whatever
the caller stores (``R``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Generic, Literal, TypeVar

from meshguard.common.monitoring.fault_detection import Change

StoreFault = Literal["full", "read_only", "corrupt", "locked", "io"]
R = TypeVar("R")


@dataclass(frozen=True)
class StoreReport:
    """A change of the store's health to say (``store_failed`` raised or cleared): the last
    fault and its text, the records waiting, those dropped by the bound since the start, and
    where a corrupt file was moved (None: it was not)."""

    change: Change
    fault: StoreFault | None
    detail: str
    pending: int
    dropped: int
    moved_to: str | None = None


@dataclass(frozen=True)
class StoreState(Generic[R]):
    """What :class:`StoreGuard` carries from one attempt to the next, and the counts the
    monitor's health reports (:meth:`StoreGuard.counters`)."""

    pending: tuple[R, ...] = ()
    failing: bool = False
    """``store_failed`` is raised."""
    fault: StoreFault | None = None
    """The fault of the last attempt (None: it succeeded)."""
    detail: str = ""
    attempts: int = 0
    """Failed attempts since the last success."""
    retry_at_s: float = -math.inf
    failures: int = 0
    """Failed attempts since the start."""
    dropped: int = 0
    recovered: int = 0
    """Corrupt stores moved aside."""
    moved: bool = False
    """A corrupt store was moved aside since the last success."""
    written: int = 0
    """Records written since the start."""


@dataclass(frozen=True)
class StoreGuard:
    """The queue bound (records) and the retry schedule (s) of the module docstring."""

    queue_bound: int = 4096
    retry_first_s: float = 0.5
    retry_max_s: float = 30.0

    def __post_init__(self) -> None:
        if not (isinstance(self.queue_bound, int) and self.queue_bound >= 1):
            raise ValueError(f"Parameter queue_bound={self.queue_bound!r} is not an int >= 1!")
        if not (math.isfinite(self.retry_max_s) and 0 < self.retry_first_s <= self.retry_max_s):
            raise ValueError(f"Parameters retry_first_s={self.retry_first_s!r}, "
                             f"retry_max_s={self.retry_max_s!r} are not "
                             "0 < retry_first_s <= retry_max_s < inf!")

    def initial_state(self, records: Iterable[R] = ()) -> StoreState[R]:
        """A queue of ``records`` (a spill of the run before, say)."""
        return self.enqueue(StoreState(), *records)

    def left_raised(self, state: StoreState[R]) -> StoreState[R]:
        """An earlier run left ``store_failed`` raised: it clears on the first write that
        succeeds (and is not raised again before)."""
        return replace(state, failing=True)

    def enqueue(self, state: StoreState[R], *records: R) -> StoreState[R]:
        """``records`` join the queue; beyond ``queue_bound`` the oldest are dropped."""
        pending = state.pending + records
        over = max(0, len(pending) - self.queue_bound)
        return replace(state, pending=pending[over:], dropped=state.dropped + over)

    def due(self, state: StoreState[R], now_s: float) -> bool:
        """Whether to write the queue now."""
        return bool(state.pending) and now_s >= state.retry_at_s

    def backoff_s(self, attempts: int) -> float:
        """The wait (s) after ``attempts`` consecutive failures (1, 2, …):
        ``min(retry_first_s · 2^(attempts − 1), retry_max_s)``."""
        return min(self.retry_first_s * 2.0 ** min(max(attempts - 1, 0), 64), self.retry_max_s)

    def written(self, state: StoreState[R], count: int) -> tuple[StoreState[R], StoreReport | None]:
        """The first ``count`` pending records were written: the store works (a
        ``store_failed`` clears)."""
        after = replace(state, pending=state.pending[count:], failing=False, fault=None,
                        detail="", attempts=0, retry_at_s=-math.inf, moved=False,
                        written=state.written + count)
        report = None if not state.failing else StoreReport(
            "clear", state.fault, state.detail, len(after.pending), after.dropped)
        return after, report

    def recovers(self, state: StoreState[R], fault: StoreFault) -> bool:
        """Whether to move the store aside and start a new one: it is corrupt, and no store
        was moved aside since the last success (a new one that is corrupt too is retried,
        never moved aside in a loop)."""
        return fault == "corrupt" and not state.moved

    def failed(self, state: StoreState[R], fault: StoreFault, detail: str, *, now_s: float,
               moved_to: str | None = None) -> tuple[StoreState[R], StoreReport | None]:
        """An attempt (a write, or the read of an earlier run's history) failed with ``fault``
        (``detail``: the error's text) at ``now_s``; ``moved_to``: the corrupt store was
        moved there and a new one started (:meth:`recovers`), to be tried at once."""
        attempts = state.attempts + 1
        after = replace(
            state, failing=True, fault=fault, detail=detail, attempts=attempts,
            retry_at_s=now_s if moved_to is not None else now_s + self.backoff_s(attempts),
            failures=state.failures + 1, recovered=state.recovered + (moved_to is not None),
            moved=state.moved or moved_to is not None)
        report = None if state.failing else StoreReport(
            "raise", fault, detail, len(after.pending), after.dropped, moved_to)
        return after, report

    def read_failed(self, state: StoreState[R], fault: StoreFault, detail: str, *,
                    now_s: float, moved_to: str | None = None
                    ) -> tuple[StoreState[R], StoreReport | None]:
        """A read (a history query) failed: as :meth:`failed` while the store works; while
        it fails, only counted -- the writes' schedule stands (a corrupt store moved aside
        is tried at once)."""
        if state.failing and moved_to is None:
            return replace(state, failures=state.failures + 1), None
        return self.failed(state, fault, detail, now_s=now_s, moved_to=moved_to)

    def counters(self, state: StoreState[R]) -> dict[str, int]:
        """The ``store_*`` counters of the monitor's health (common/wire/health.py)."""
        return {"store_failed": int(state.failing), "store_pending": len(state.pending),
                "store_failures": state.failures, "store_dropped": state.dropped,
                "store_recovered": state.recovered, "store_written": state.written}
