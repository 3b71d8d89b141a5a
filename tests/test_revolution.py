"""Revolution assembly by sample index: chunking and arrival order do not matter."""

from __future__ import annotations

import itertools
import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from meshguard.common.dsp.revolution import AssemblerState, feed

SPR = 32


def signal(n: int) -> np.ndarray:
    return np.vstack([np.arange(n) * (c + 1.0) for c in range(3)])


def expected_revolutions(blocks: list[tuple[int, np.ndarray]], total: int) -> list[int]:
    """The revolutions an assembler must emit for blocks arriving in this order (none lost, at
    most a few revolutions open at once): r once its last sample has arrived, unless a later
    revolution was completed by an earlier arrival (then r is given up)."""
    arrival = np.full(total, -1)
    for step, (first, blk) in enumerate(blocks):
        arrival[first:first + blk.shape[1]] = step
    done_at = {r: int(arrival[r * SPR:(r + 1) * SPR].max()) for r in range(total // SPR)}
    return [r for r, t in done_at.items()
            if all(t <= later for q, later in done_at.items() if q > r)]


def feed_all(state: AssemblerState, blocks: list[tuple[int, np.ndarray]]) -> list[int]:
    return [r.rev for first, blk in blocks
            for r in feed(state, first, 2 * np.pi * first / SPR, blk)]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 50), min_size=1, max_size=40), st.randoms())
def test_any_chunking_and_local_reordering_gives_the_same_revolutions(sizes: list[int],
                                                                      rnd: random.Random) -> None:
    total = sum(sizes)
    x = signal(total)
    bounds = np.cumsum([0, *sizes])
    blocks = [(int(a), x[:, a:b]) for a, b in itertools.pairwise(bounds)]
    # swap neighbours at random: arrival order is not sample order
    swapped = False
    for i in range(len(blocks) - 1):
        if rnd.random() < 0.3:
            blocks[i], blocks[i + 1] = blocks[i + 1], blocks[i]
            swapped = True
    state = AssemblerState(SPR)
    revs = [r for first, blk in blocks
            for r in feed(state, first, 2 * np.pi * first / SPR, blk)]
    complete = total // SPR
    got = {r.rev: r for r in revs}
    assert set(got) <= set(range(complete))
    for rev, r in got.items():
        np.testing.assert_array_equal(r.samples, x[:, rev * SPR:(rev + 1) * SPR])
        assert abs(r.angle_rad - 2 * np.pi * rev) < 1e-9
    # every revolution whose samples all came before a later one completed, in order
    assert [r.rev for r in revs] == expected_revolutions(blocks, total)
    if not swapped:  # in order: every complete revolution, nothing dropped
        assert sorted(got) == list(range(complete)) and state.dropped == 0


def test_out_of_order_blocks_within_a_revolution_complete_it() -> None:
    x = signal(2 * SPR)
    blocks = [(first, x[:, first:first + 8]) for first in (8, 0, 24, 16, 40, 32, 56, 48)]
    state = AssemblerState(SPR)
    assert feed_all(state, blocks) == [0, 1]
    assert state.dropped == 0


def test_a_late_block_spanning_two_revolutions_completes_both() -> None:
    # the second block opens revolutions 0 and 1 before the first block of revolution 0 arrives
    x = signal(2 * SPR)
    blocks = [(24, x[:, 24:48]), (0, x[:, 0:24]), (48, x[:, 48:64])]
    state = AssemblerState(SPR)
    assert feed_all(state, blocks) == [0, 1]
    assert state.dropped == 0


def halves(revs: range) -> list[tuple[int, np.ndarray]]:
    """The second half of each of ``revs``, then the first halves: all of them open at once."""
    x = signal((revs.stop + 1) * SPR)
    h = SPR // 2
    return ([(r * SPR + h, x[:, r * SPR + h:(r + 1) * SPR]) for r in revs]
            + [(r * SPR, x[:, r * SPR:r * SPR + h]) for r in revs])


def test_four_revolutions_can_be_open_at_once() -> None:
    state = AssemblerState(SPR)
    assert feed_all(state, halves(range(4))) == [0, 1, 2, 3]
    assert state.dropped == 0 and state.partial == {}


def test_a_fifth_open_revolution_evicts_the_oldest() -> None:
    state = AssemblerState(SPR)
    assert feed_all(state, halves(range(5))) == [1, 2, 3, 4]
    assert state.partial == {}


def test_a_lost_block_drops_only_its_revolution() -> None:
    state = AssemblerState(SPR)
    x = signal(4 * SPR)
    out = []
    for first in range(0, 4 * SPR, 8):
        if first == SPR + 8:  # lose one block of revolution 1
            continue
        out += feed(state, first, 0.0, x[:, first:first + 8])
    assert [r.rev for r in out] == [0, 2, 3]
    assert state.dropped == 1


def test_a_repeated_block_does_not_emit_its_revolution_twice() -> None:
    x = signal(2 * SPR)
    state = AssemblerState(SPR)
    blocks = [(0, x[:, :SPR]), (0, x[:, :SPR]), (16, x[:, 16:SPR]), (SPR, x[:, SPR:])]
    assert feed_all(state, blocks) == [0, 1]
    assert state.partial == {} and state.dropped == 0


def test_a_block_longer_than_two_revolutions_emits_each_of_them() -> None:
    x = signal(4 * SPR)
    state = AssemblerState(SPR)
    first = SPR // 2  # starts mid-revolution 0, ends mid-revolution 3
    revs = feed(state, first, 2 * np.pi * first / SPR, x[:, first:first + 3 * SPR])
    assert [r.rev for r in revs] == [1, 2]
    for r in revs:
        np.testing.assert_array_equal(r.samples, x[:, r.rev * SPR:(r.rev + 1) * SPR])
    assert sorted(state.partial) == [3]  # revolution 0 is given up once 1 completes
