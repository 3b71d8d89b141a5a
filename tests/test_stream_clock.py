"""The per-stream clock (common/wire/stream_clock.py), without a bus: restarts, jumps, outages,
two streams at once, forged blocks and huge indices."""

from __future__ import annotations

from collections.abc import Iterable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meshguard.common.wire.messages import MAX_SAMPLE_INDEX
from meshguard.common.wire.stream_clock import ClockReading, StreamClock, StreamClockState

SPR, B = 512, 64  # samples per revolution, per block
CLOCK = StreamClock(SPR)  # jumps of ≤ 2 revolutions stay on track; handover after 1; window 4
A, C = 0xA, 0xC  # two epochs


def blocks(epoch: int, first: int, count: int) -> list[tuple[int, int]]:
    """``count`` consecutive blocks of ``epoch`` from sample index ``first``."""
    return [(epoch, first + k * B) for k in range(count)]


def run(items: Iterable[tuple[int, int]], state: StreamClockState | None = None,
        clock: StreamClock = CLOCK) -> tuple[StreamClockState, list[ClockReading]]:
    state = state or StreamClockState()
    readings = []
    for epoch, first in items:
        state, reading = clock.on_block(state, epoch=epoch, first_index=first, n=B)
        readings.append(reading)
    return state, readings


def interleave(*streams: list[tuple[int, int]]) -> list[tuple[int, int]]:
    return [item for group in zip(*streams, strict=True) for item in group]


def test_the_first_block_starts_the_clock_and_its_track_moves_it() -> None:
    state, readings = run(blocks(A, 0, 24))
    assert readings[0].kind == "new_track" and {r.kind for r in readings[1:]} == {"on_track"}
    assert [r.rev for r in readings[::8]] == [0, 1, 2]
    assert (state.epoch, state.rev, state.tracks, state.conflict) == (A, 2, 1, False)


def test_a_restart_is_a_new_clock_after_one_revolution_of_the_new_stream() -> None:
    """The old stream stops at rev 209; the new epoch counts from 0: its clock is taken once
    a revolution of it came after its first block, and it never was a conflict."""
    before, _ = run(blocks(A, 0, 8 * 210))
    state, readings = run(blocks(C, 0, 8 * 3), before)
    kinds = [r.kind for r in readings]
    assert kinds[:8] == ["other_stream"] * 8 and kinds[8] == "new_track"
    assert set(kinds[9:]) == {"on_track"}
    assert all(r.rev == 209 and r.epoch == A for r in readings[:8])  # the old clock, held
    assert (state.epoch, state.rev, state.tracks, state.other_blocks) == (C, 2, 2, 8)
    assert not state.conflict and state.conflicts == 0


def test_one_block_jumped_by_ten_million_is_a_clock_jump_never_the_clock() -> None:
    state, _ = run(blocks(A, 0, 40))
    state, readings = run([(A, 40 * B + 10**7)], state)
    assert readings[0] == ClockReading("clock_jump", A, 4)
    state, readings = run(blocks(A, 40 * B, 8 * 100), state)
    assert {r.kind for r in readings} == {"on_track"}
    assert (state.rev, state.tracks, state.clock_jumps, state.conflict) == (104, 1, 1, False)


def test_a_forged_block_of_another_epoch_never_moves_the_clock() -> None:
    state, _ = run(blocks(A, 0, 40))
    state, readings = run([(C, 10**7)], state)
    assert readings[0] == ClockReading("other_stream", A, 4)
    state, _ = run(blocks(A, 40 * B, 80), state)
    assert (state.epoch, state.rev, state.tracks, state.other_blocks) == (A, 14, 1, 1)


@pytest.mark.parametrize("epoch", [A, C])
def test_one_block_of_a_whole_revolution_or_more_is_not_a_stream(epoch: int) -> None:
    """However many samples one block carries, it alone never becomes the clock."""
    state, _ = run(blocks(A, 0, 40))
    state, reading = CLOCK.on_block(state, epoch=epoch, first_index=10**7, n=4 * SPR)
    assert reading.kind != "new_track" and state.epoch == A and state.rev == 4
    state, reading = CLOCK.on_block(state, epoch=A, first_index=40 * B, n=B)
    assert reading.kind == "on_track" and not state.conflict


def test_small_losses_and_reordering_stay_on_the_track() -> None:
    order = [0, 1, 3, 2, 4, 9, 8, 25, 26]  # block 3 before 2; 5–7 and 10–24 lost (≤ 2 revs)
    state, readings = run([(A, k * B) for k in order])
    assert {r.kind for r in readings[1:]} == {"on_track"}
    assert state.rev == 26 * B // SPR and state.current is not None
    assert state.current.next_index == 27 * B  # a late block never moves it back
    state, readings = run([(A, 27 * B + 2 * SPR + 1)], state)
    assert readings[0].kind == "clock_jump"  # just beyond max_jump_revs


def test_a_stream_that_resumes_further_on_after_an_outage_is_a_new_track() -> None:
    """The bus was down for 30 revolutions (the sensor node ran on): the jumped blocks are
    clock jumps until a revolution of them came with the old position silent."""
    state, _ = run(blocks(A, 0, 80))
    state, readings = run(blocks(A, (10 + 30) * SPR, 16), state)
    assert [r.kind for r in readings[:9]] == ["clock_jump"] * 8 + ["new_track"]
    assert (state.epoch, state.rev, state.tracks, state.clock_jumps) == (A, 41, 2, 8)
    assert not state.conflict


def test_two_live_streams_are_a_conflict_until_one_is_left() -> None:
    state, _ = run(blocks(A, 0, 80))
    both = interleave(blocks(A, 80 * B, 40), blocks(C, 80 * B, 40))
    state, readings = run(both, state)
    flagged = []
    for epoch, first in blocks(A, 120 * B, 80):  # the second stream stopped
        state, _ = CLOCK.on_block(state, epoch=epoch, first_index=first, n=B)
        flagged.append(state.conflict)
    assert {r.epoch for r in readings} == {A} and state.tracks == 1  # the clock never flapped
    assert state.conflicts == 1 and not state.conflict
    # the conflict clears once the second stream was silent for window_revs revolutions
    assert flagged.index(False) == CLOCK.window_revs * SPR // B


def test_a_conflict_starts_once_the_second_stream_has_run_a_revolution() -> None:
    state, _ = run(blocks(A, 0, 80))
    flags = []
    for epoch, first in interleave(blocks(A, 80 * B, 12), blocks(C, 0, 12)):
        state, _ = CLOCK.on_block(state, epoch=epoch, first_index=first, n=B)
        flags.append(state.conflict)
    assert flags.index(True) == 2 * (SPR // B) + 1  # C's 9th block: a revolution after its 1st


def test_when_the_current_stream_dies_in_a_conflict_the_other_becomes_the_clock() -> None:
    """Once the conflict has cleared (A silent for more than the window, 4 revolutions of C's
    samples: A's last block came before C's last one, so at C's 32nd block), at the next."""
    state, _ = run(interleave(blocks(A, 0, 40), blocks(C, 0, 40)))
    assert state.conflict and state.epoch == A
    state, readings = run(blocks(C, 40 * B, 60), state)
    assert [r.kind for r in readings].index("new_track") == 4 * SPR // B
    assert state.epoch == C and not state.conflict and state.tracks == 2


def test_in_a_conflict_a_stall_of_the_current_stream_is_no_handover() -> None:
    """The second stream's backlog of a revolution comes while the current one stalls: the
    clock stays (it would flap between the two otherwise)."""
    state, _ = run(blocks(A, 0, 80))
    state, _ = run(interleave(blocks(A, 80 * B, 20), blocks(C, 80 * B, 20)), state)
    assert state.conflict
    state, readings = run(blocks(C, 100 * B, 12), state)  # A stalls for 1.5 revolutions
    state, more = run(interleave(blocks(A, 100 * B, 8), blocks(C, 112 * B, 8)), state)
    assert {r.kind for r in readings + more} == {"other_stream", "on_track"}
    assert state.epoch == A and state.tracks == 1 and state.conflict


def test_huge_indices_and_epochs() -> None:
    top = MAX_SAMPLE_INDEX - B
    state, readings = run([(2**63 - 1, top - 8 * B + k * B) for k in range(9)])
    assert readings[-1].kind == "on_track" and state.rev == top // SPR
    state, readings = run([(2**63 - 1, 0)], state)
    assert readings[0].kind == "clock_jump" and state.rev == top // SPR


def test_following_takes_every_new_epoch_at_once_and_every_index_of_its_epoch() -> None:
    clock = StreamClock.following(SPR)
    state, readings = run([(A, 0), (A, 10**7), (C, 0), (A, 10**7 + B)], clock=clock)
    assert [r.kind for r in readings] == ["new_track", "on_track", "new_track", "new_track"]
    assert state.epoch == A and state.tracks == 3


ISOLATED = st.tuples(st.integers(1, 2**63 - 1), st.integers(0, MAX_SAMPLE_INDEX - B))


@settings(max_examples=200, deadline=None)
@given(start=st.integers(0, 2**40), forged=st.lists(st.tuples(st.integers(0, 200), ISOLATED),
                                                     max_size=20))
def test_isolated_forged_blocks_never_move_the_clock(
        start: int, forged: list[tuple[int, tuple[int, int]]]) -> None:
    """Any single blocks (any epoch, any index; the real epoch included) dropped between the
    blocks of a real stream: the clock is the real stream's, revolution for revolution, and
    no conflict is claimed."""
    real = blocks(A, start * B, 200)
    after = {}
    for at, block in forged:
        after.setdefault(at, block)  # at most one forged block between two real ones
    state = StreamClockState()
    for k, (epoch, first) in enumerate(real):
        state, reading = CLOCK.on_block(state, epoch=epoch, first_index=first, n=B)
        assert reading.epoch == A and state.rev == first // SPR and not state.conflict
        if k in after:
            epoch, first = after[k]
            state, reading = CLOCK.on_block(state, epoch=epoch, first_index=first, n=B)
            assert reading.kind != "new_track" and state.epoch == A
    assert state.tracks == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([A, C]), st.integers(0, 4000)), max_size=300))
def test_the_clock_of_a_track_never_runs_backwards(items: list[tuple[int, int]]) -> None:
    """Any sequence of blocks: within a track the clock only moves forward, and every new
    track is counted."""
    state = StreamClockState()
    news = 0
    for epoch, k in items:
        before = state
        state, reading = CLOCK.on_block(state, epoch=epoch, first_index=k * B, n=B)
        news += reading.kind == "new_track"
        if reading.kind != "new_track" and before.rev is not None:
            assert state.epoch == before.epoch and state.rev is not None
            assert state.rev >= before.rev
        assert len(state.candidates) <= 4
    assert state.tracks == news


@pytest.mark.parametrize(("kw", "match"), [
    ({"samples_per_rev": 0}, "samples_per_rev"), ({"max_jump_revs": 0}, "max_jump_revs"),
    ({"handover_revs": -1}, "handover_revs"), ({"window_revs": 0}, "window_revs"),
    ({"handover_revs": 5, "window_revs": 4}, "window_revs"), ({"max_jump_revs": 1.5},
                                                              "max_jump_revs")])
def test_bad_parameters_are_refused(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        StreamClock(**{"samples_per_rev": SPR, **kw})  # type: ignore[arg-type]
