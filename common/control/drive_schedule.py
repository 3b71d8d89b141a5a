"""The sensor node's side of the timing model (ARCHITECTURE.md): which drive applies when, and
the node's own watchdog.

Whose drives (:func:`drives_this_stream`). A drive names the sensor stream its revolution
counts in (``stream_epoch``, the ``epoch`` of that stream's blocks). Only a drive for the
stream the node publishes now may move its actuators: one computed for a previous incarnation
of the node (a plant restarted while the allocator's clock was still on the old stream)
addresses revolutions of another clock, and the node ignores it (counted by the caller). A
drive that names no stream (0) was addressed before the allocator knew any: the start-up
handshake of the timing model, which applies.

Addressed drives (:class:`DriveSchedule`). A drive addressed to revolution r applies from r's
first sample. One that arrives after r has begun is late: it applies from the next revolution
boundary and is counted. Of the drives due at a boundary the newest applies.

The node's own watchdog (:class:`NodeWatchdog`). Between drives the last one is held, but not
for ever. With ``a`` the revolution the newest valid drive is for, ``r`` the revolution
beginning and ``W = watchdog_revs``::

    r - a = 0             the drive                                                   (1)
    1 <= r - a <= W       held: the same drive again                                  (2)
    r - a = W + 1         ramped: the drive times a ramp from 1 at the revolution's
                          first sample to exactly 0 at its last
                          (:func:`meshguard.common.control.allocation.ramp_to_zero`)  (3)
    r - a >= W + 2        zero                                                        (4)

and zero before the first drive. A fresh valid drive starts again at (1). The revolutions
counted are the sensor node's own, so its drive goes to zero whatever the allocator's clock
says (an allocator that died, or whose clock a forged block latched far ahead: a drive
addressed to a revolution that has not come is not a drive for the current one). The
allocator's watchdog (:mod:`meshguard.common.control.watchdog`) ramps over revolution
``a + allocator.watchdog_revs + 1`` with a drive addressed one revolution ahead; the node's
one revolution later (``W = allocator.watchdog_revs + 1``,
:func:`meshguard.common.sources.sensor_node.node_watchdog`), so the allocator's ramp comes
first while the allocator runs, even one revolution late.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.control.allocation import ramp_to_zero

__all__ = ["DriveSchedule", "NodeWatchdog", "Phase", "drives_this_stream"]

Phase = Literal["drive", "hold", "ramp", "zero"]


def drives_this_stream(stream_epoch: int, epoch: int) -> bool:
    """Whether a drive naming sensor stream ``stream_epoch`` may apply to the stream of epoch
    ``epoch`` the node publishes (module docstring): its own, or none named (0).

    >>> [drives_this_stream(s, 7) for s in (7, 0, 6)]
    [True, True, False]
    """
    return stream_epoch in (0, epoch)


@dataclass(frozen=True)
class NodeWatchdog:
    """Eqs (1)–(4) of the module docstring; ``watchdog_revs`` (W >= 1) revolutions held."""

    watchdog_revs: int

    def __post_init__(self) -> None:
        w = self.watchdog_revs
        if isinstance(w, bool) or not isinstance(w, int) or w < 1:
            raise ValueError(f"Parameter watchdog_revs={w!r} is not an int >= 1!")

    def phase(self, revs_since: int | None) -> Phase:
        """Which of (1)–(4) applies ``revs_since`` (``r - a`` >= 0) revolutions after the
        revolution of the newest valid drive (None: no drive yet, zero).

        >>> [NodeWatchdog(2).phase(n) for n in (None, 0, 1, 2, 3, 4)]
        ['zero', 'drive', 'hold', 'hold', 'ramp', 'zero']
        """
        if revs_since is None:
            return "zero"
        if revs_since < 0:
            raise ValueError(f"Parameter {revs_since=} is not >= 0!")
        if revs_since == 0:
            return "drive"
        if revs_since <= self.watchdog_revs:
            return "hold"
        return "ramp" if revs_since == self.watchdog_revs + 1 else "zero"

    def revolution(self, drive: FloatArray | None, revs_since: int
                   ) -> tuple[Phase, FloatArray | None]:
        """The phase and what applies over the revolution: ``drive`` itself (the same
        object) in (1) and (2), its ramp (3, n) to zero in (3), None (zero) in (4).
        ``drive``: the newest valid drive (3, n), n >= 2 (None: none yet, zero)."""
        if drive is None:
            return "zero", None
        phase = self.phase(revs_since)
        if phase in ("drive", "hold"):
            return phase, drive
        return phase, ramp_to_zero(drive) if phase == "ramp" else None


class DriveSchedule:
    """Pending drives by revolution, the one applied, and the node's watchdog on them.

    ``current`` is what applies over the revolution begun last (zeros before any drive and
    in (4): the same zero array every time), ``phase`` which of (1)–(4) that is; ``late``,
    ``received`` and ``ramps`` (revolutions (3)) are counted."""

    def __init__(self, samples_per_rev: int, watchdog: NodeWatchdog) -> None:
        self._zero: FloatArray = np.zeros((3, samples_per_rev))
        self._watchdog = watchdog
        self.current: FloatArray = self._zero
        self.phase: Phase = "zero"
        self._drive: FloatArray | None = None  # the newest drive due
        self._drive_rev = -1  # the revolution it applied from
        self._pending: dict[int, FloatArray] = {}
        self.late = 0
        self.received = 0
        self.ramps = 0

    def offer(self, rev: int, forces: FloatArray, next_boundary_rev: int) -> bool:
        """Queue a drive. ``next_boundary_rev`` is the first revolution not yet started.

        Returns True if the drive is late (it then applies at ``next_boundary_rev``).
        """
        self.received += 1
        late = rev < next_boundary_rev
        if late:
            self.late += 1
            rev = next_boundary_rev
        self._pending[rev] = forces
        return late

    def start_revolution(self, rev: int) -> FloatArray:
        """The drive to apply over revolution ``rev``: the newest one addressed to ≤ rev, as
        the watchdog has it (eqs 1–4)."""
        due = [r for r in self._pending if r <= rev]
        if due:
            self._drive_rev = max(due)
            self._drive = self._pending[self._drive_rev]
            for r in due:
                del self._pending[r]
        self.phase, forces = self._watchdog.revolution(self._drive, rev - self._drive_rev)
        self.ramps += self.phase == "ramp"
        self.current = self._zero if forces is None else forces
        return self.current
