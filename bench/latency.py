"""The closed loop's per-revolution latencies from time stamps: a pure function of what an
observer saw (no bus, no clock), used by ``bench/control_loop.py`` and tested in
``tests/test_latency.py``.

All times are integers in ns on one clock: the wall clock of this machine, on which the plant
stamps its blocks (``t_ns``), the controller its commands, the allocator its state, and the
observer the arrival of each drive. The drive computed from revolution ``i`` is addressed to
revolution ``i + drive_offset`` (``drive_offset = 1 + delay_revs``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

NAN = float("nan")
SERIES = ("block→drive", "block→command", "command→alloc", "alloc→observer", "command→drive",
          "block transit", "slack")


@dataclass(frozen=True)
class Stamps:
    """What the observer saw, by revolution."""

    last_block: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    """rev → (plant ``t_ns`` of the revolution's last block, its arrival here)"""
    first_block: Mapping[int, int] = field(default_factory=dict)
    """rev → plant ``t_ns`` of the revolution's first block (the plant began it)"""
    commands: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    """``apply_from_rev`` → (command ``t_ns``, command ``seq``)"""
    alloc_done: Mapping[int, int] = field(default_factory=dict)
    """rev → ``t_ns`` of the allocator state sent after that revolution's drive"""
    drives: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    """rev → (arrival of its drive here, the drive's ``command_seq``)"""


@dataclass(frozen=True)
class Series:
    """Latencies (ms) of the revolutions of a window, one array per name of :data:`SERIES`."""

    ms: dict[str, np.ndarray]
    missing: int  # revolutions whose drive never arrived
    seq_mismatch: int  # drives realising another command than the one computed from the rev
    late: int  # drives that arrived after the plant had begun their revolution (slack < 0)

    @property
    def block_to_drive(self) -> np.ndarray:
        return self.ms["block→drive"]


def latency_series(stamps: Stamps, window: Iterable[int], *, drive_offset: int) -> Series:
    """Per revolution ``i`` of ``window``: from the plant's last block of ``i`` to the arrival
    of the drive for ``i + drive_offset``, split at the command's and the allocator state's
    stamps; the sensor block's transit; the drive's slack before the plant began its
    revolution (negative: late)."""
    ms: dict[str, list[float]] = {name: [] for name in SERIES}
    missing = mismatch = 0
    for i in window:
        r = i + drive_offset
        drive, last = stamps.drives.get(r), stamps.last_block.get(i)
        if last is not None:
            ms["block transit"].append((last[1] - last[0]) / 1e6)
        if drive is None:
            missing += 1
            continue
        if r in stamps.first_block:
            ms["slack"].append((stamps.first_block[r] - drive[0]) / 1e6)
        if last is None:
            continue
        ms["block→drive"].append((drive[0] - last[0]) / 1e6)
        cmd = stamps.commands.get(r)
        if cmd is None:
            continue
        ms["block→command"].append((cmd[0] - last[0]) / 1e6)
        ms["command→drive"].append((drive[0] - cmd[0]) / 1e6)
        mismatch += cmd[1] != drive[1]
        if r in stamps.alloc_done:
            ms["command→alloc"].append((stamps.alloc_done[r] - cmd[0]) / 1e6)
            ms["alloc→observer"].append((drive[0] - stamps.alloc_done[r]) / 1e6)
    arrays = {name: np.array(v, dtype=np.float64) for name, v in ms.items()}
    return Series(arrays, missing, mismatch, int(np.sum(arrays["slack"] < 0)))


def pacing(last_block: Mapping[int, tuple[int, int]], window: Iterable[int], *,
           period_ms: float) -> tuple[int, int, float]:
    """How evenly the plant published: revolutions whose last block came less than half a
    period after the previous one's (catching up after a stall), more than two periods after
    it (a stall), and the longest interval (ms)."""
    dt = np.array([(last_block[i][0] - last_block[i - 1][0]) / 1e6 for i in window
                   if i in last_block and i - 1 in last_block], dtype=np.float64)
    if dt.size == 0:
        return 0, 0, NAN
    return int(np.sum(dt < period_ms / 2)), int(np.sum(dt > 2 * period_ms)), float(dt.max())


def summarize(values: Iterable[float]) -> tuple[float, float, float]:
    """(median, p99, max) of ``values``; NaNs when empty."""
    a = np.asarray(values if isinstance(values, np.ndarray) else list(values),
                   dtype=np.float64)
    if a.size == 0:
        return NAN, NAN, NAN
    return float(np.median(a)), float(np.percentile(a, 99)), float(a.max())
