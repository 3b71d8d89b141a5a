"""Assemble complete shaft revolutions from sample blocks, by sample index, never by arrival.

A revolution r is samples ``r·spr … (r+1)·spr − 1``. Blocks may arrive out of order or be
lost; a revolution is emitted once all its samples are present, and a revolution that can no
longer complete (a later revolution has completed, or samples went missing) is dropped and
counted as a gap. The state goes in and out explicitly (like scipy's ``zi``), so feeding the
blocks in any chunking gives the same revolutions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from meshguard.common.arrays import FloatArray

MAX_PARTIAL = 4  # revolutions held open at once


@dataclass(frozen=True)
class Revolution:
    rev: int
    samples: FloatArray  # (channels, spr)
    angle_rad: float  # shaft angle of the revolution's first sample


@dataclass
class AssemblerState:
    """Partial revolutions by number: filled samples and a mask of which are present."""

    samples_per_rev: int
    channels: int = 3
    partial: dict[int, tuple[FloatArray, NDArray[np.bool_], float]] = field(default_factory=dict)
    last_emitted: int | None = None
    dropped: int = 0  # revolutions that can no longer be completed (samples lost)


def restart(state: AssemblerState, *, channels: int | None = None) -> AssemblerState:
    """The state for a new stream (the sensor node restarted: its indices count from 0
    again), of ``channels`` rows (default: as before): the partial revolutions are dropped
    (counted), numbering starts afresh."""
    return AssemblerState(state.samples_per_rev, channels or state.channels,
                          dropped=state.dropped + len(state.partial))


def feed(state: AssemblerState, first_index: int, angle_rad: float, samples: FloatArray
         ) -> list[Revolution]:
    """Add one block (channels, B) starting at sample ``first_index`` with shaft angle
    ``angle_rad``; return the revolutions it completed, oldest first."""
    spr = state.samples_per_rev
    done: list[Revolution] = []
    n = samples.shape[1]
    pos = 0
    while pos < n:
        index = first_index + pos
        rev, offset = divmod(index, spr)
        take = min(n - pos, spr - offset)
        if state.last_emitted is None or rev > state.last_emitted:
            buf, mask, angle0 = state.partial.get(rev) or (
                np.zeros((state.channels, spr)), np.zeros(spr, dtype=bool),
                angle_rad + 2 * np.pi * (pos - offset) / spr)
            buf[:, offset:offset + take] = samples[:, pos:pos + take]
            mask[offset:offset + take] = True
            state.partial[rev] = (buf, mask, angle0)
            if mask.all():
                for older in [r for r in state.partial if r <= rev]:
                    del state.partial[older]
                if state.last_emitted is not None:
                    state.dropped += rev - state.last_emitted - 1
                state.last_emitted = rev
                done.append(Revolution(rev, buf, angle0))
            while len(state.partial) > MAX_PARTIAL:
                del state.partial[min(state.partial)]
        pos += take
    return done
