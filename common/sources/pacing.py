"""Pacing a sensor stream to the wall clock: ``speed`` × real time, 0 for unpaced.

A node publishes samples whose source time (seconds of signal) advances; :class:`Pacer`
says how long to wait before the next publication so that source time runs at ``speed``
× the wall clock. If the process stalls by more than ``resync_source_s`` of source time
(one revolution), the pacing resumes from now (counted in ``stalls``) instead of bursting
the backlog out back to back, which would eat the consumers' next deadlines too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class Pacer:
    """Wall-clock pacing state of one stream (times in s; ``now`` from ``time.monotonic``)."""

    speed: float  # × real time; 0 = unpaced
    resync_source_s: float  # a lag beyond this much source time resyncs (one revolution)
    t0: float | None = None  # wall time at source time 0
    stalls: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"Parameter speed={self.speed!r} must be a finite number >= 0!")

    def delay(self, source_s: float, now: float) -> float:
        """Seconds to wait (≥ 0) until source time ``source_s`` is due; 0 when unpaced or
        late. A lag over ``resync_source_s / speed`` moves the origin to now (a stall)."""
        if self.speed == 0:
            return 0.0
        if self.t0 is None:
            self.t0 = now - source_s / self.speed
        wait = self.t0 + source_s / self.speed - now
        if -wait > self.resync_source_s / self.speed:
            self.stalls += 1
            self.t0 += -wait
            return 0.0
        return max(wait, 0.0)
