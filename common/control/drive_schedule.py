"""The sensor node's side of the timing model (ARCHITECTURE.md): which drive applies when.

A drive addressed to revolution r applies from r's first sample. One that arrives after r has
started is late: it applies from the next revolution boundary and is counted. Between drives
the last one is held (repeated every revolution); the allocator's watchdog, not the sensor
node, decides when that becomes a ramp to zero.
"""

from __future__ import annotations

import numpy as np

from meshguard.common.arrays import FloatArray


class DriveSchedule:
    """Pending drives by revolution, and the one being held."""

    def __init__(self, samples_per_rev: int) -> None:
        self.current: FloatArray = np.zeros((3, samples_per_rev))
        self.current_rev = -1  # revolution the held drive was addressed to
        self._pending: dict[int, FloatArray] = {}
        self.late = 0
        self.received = 0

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

    def has_drive_for(self, rev: int) -> bool:
        """Whether a drive for ``rev`` or a later revolution has arrived."""
        return any(r >= rev for r in self._pending) or self.current_rev >= rev

    def start_revolution(self, rev: int) -> FloatArray:
        """The drive to apply over revolution ``rev``: the newest one addressed to ≤ rev."""
        due = [r for r in self._pending if r <= rev]
        if due:
            newest = max(due)
            self.current = self._pending[newest]
            self.current_rev = newest
            for r in due:
                del self._pending[r]
        return self.current
