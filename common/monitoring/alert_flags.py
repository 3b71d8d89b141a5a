"""Flags → alerts: one :class:`~meshguard.common.monitoring.fault_detection.Hysteresis` per alert
kind, as an immutable state.

The monitor turns per-revolution flags of the other services (``control_diverged`` from the
controller's state, ``actuator_saturation`` and ``watchdog`` from the allocator's) and of its
own input (``sensor_gap``: the count of lost samples grew) into alerts: raised on the first
flagged report, cleared after ``clear_revs`` unflagged ones. Kinds raised before a restart
(the alert store) start raised, so they are neither raised twice nor left uncleared.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace

from meshguard.common.monitoring.fault_detection import Change, Hysteresis


@dataclass(frozen=True)
class AlertFlags:
    """The hysteresis of every alert kind seen, and the last value of counted flags."""

    clear_revs: int = 5
    states: Mapping[str, Hysteresis] = field(default_factory=dict)
    counts: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (isinstance(self.clear_revs, int) and self.clear_revs >= 1):
            raise ValueError(f"Parameter clear_revs={self.clear_revs!r} is not an int >= 1!")

    @staticmethod
    def restored(active: Iterable[str], *, clear_revs: int = 5) -> AlertFlags:
        """Flags with the kinds ``active`` already raised."""
        return AlertFlags(clear_revs, {kind: Hysteresis(clear_revs, active=True)
                                       for kind in active})

    def active(self, kind: str) -> bool:
        state = self.states.get(kind)
        return state is not None and state.active

    def update(self, kind: str, flagged: bool) -> tuple[AlertFlags, Change | None]:
        """One report of ``kind``: the new flags and the alert's transition."""
        state, change = self.states.get(kind, Hysteresis(self.clear_revs)).update(flagged)
        return replace(self, states={**self.states, kind: state}), change

    def update_count(self, kind: str, total: int) -> tuple[AlertFlags, Change | None, int]:
        """A report of a running count (e.g. revolutions or blocks lost): flagged when it
        grew since the last report; also returns by how much."""
        grown = total - self.counts.get(kind, 0)
        flags, change = self.update(kind, grown > 0)
        return replace(flags, counts={**self.counts, kind: total}), change, grown
