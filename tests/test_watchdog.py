"""The allocator's command watchdog (common/control/watchdog.py), without a bus: when it trips, what
it drives, when it rests, which commands are stale, and its clock per stream."""

from __future__ import annotations

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from meshguard.common.control.watchdog import CommandWatchdog, WatchdogAction, WatchdogState
from meshguard.common.wire.stream_clock import ClockReading, StreamClock, StreamClockState

DOG = CommandWatchdog(timeout_revs=3)


def run_clock(state: WatchdogState, revs: range | list[int]
              ) -> tuple[WatchdogState, dict[int, WatchdogAction]]:
    actions = {}
    for rev in revs:
        state, action = DOG.on_clock(state, rev)
        if action is not None:
            actions[rev] = action
    return state, actions


def test_trips_timeout_revs_after_the_last_command_then_drives_zero_every_revolution() -> None:
    state = DOG.on_command(WatchdogState(), 10)  # a command drove rev 10 …
    state, actions = run_clock(state, range(5, 17))  # … the sensor runs on without more
    # rev 13 is 3 past 10: ramp over the next revolution not yet driven (14), zero after it
    assert actions == {13: WatchdogAction(14, "ramp"), 14: WatchdogAction(15, "zero"),
                       15: WatchdogAction(16, "zero"), 16: WatchdogAction(17, "zero")}
    assert state.safe and state.last_drive_rev == 17


def test_without_any_command_it_counts_from_the_first_revolution_seen() -> None:
    _, actions = run_clock(WatchdogState(), range(100, 104))
    assert actions == {103: WatchdogAction(104, "ramp")}


def test_the_ramp_skips_a_revolution_already_driven() -> None:
    """Commands address revolutions ahead of the clock (1 + delay): the ramp must not
    overwrite a drive already sent; zero drives resume once the clock catches up."""
    state = WatchdogState(plant_rev=0, last_commanded=5, last_drive_rev=9)
    state, action = DOG.on_clock(state, 8)
    assert action == WatchdogAction(10, "ramp")
    state, action = DOG.on_clock(state, 9)  # rev 10 already driven (the ramp): nothing
    assert action is None and state.last_drive_rev == 10
    state, action = DOG.on_clock(state, 10)
    assert action == WatchdogAction(11, "zero")


def test_a_command_rests_it_and_a_quiet_clock_leaves_it_alone() -> None:
    state, _ = run_clock(DOG.on_command(WatchdogState(), 0), range(0, 5))
    assert state.safe
    state = DOG.on_command(state, 6)
    assert not state.safe
    state, actions = run_clock(state, [5, 6, 7, 8])
    assert actions == {}  # 8 − 6 < 3
    state, actions = run_clock(state, [9])
    assert actions == {9: WatchdogAction(10, "ramp")}


def test_old_and_repeated_clock_revolutions_are_ignored() -> None:
    state, _ = run_clock(DOG.on_command(WatchdogState(), 10), [11, 12])
    again, actions = run_clock(state, [12, 11, 3, 12])
    assert actions == {} and again == state


def test_stale_commands_only_once_the_sensor_node_runs() -> None:
    start = DOG.on_command(WatchdogState(), 1)  # the start-up handshake drove revs 0–1
    assert not DOG.is_stale(start, 0) and not DOG.is_stale(start, 1)
    running, _ = DOG.on_clock(start, 0)
    assert DOG.is_stale(running, 1) and DOG.is_stale(running, 0)
    assert not DOG.is_stale(running, 2)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 40)), max_size=60))
def test_no_drive_for_a_revolution_twice_and_never_without_timeout(
        events: list[tuple[bool, int]]) -> None:
    """Any interleaving of commands and clock ticks: the watchdog never publishes for a
    revolution already driven, and never acts while a command is fresh."""
    state = WatchdogState()
    for is_command, rev in events:
        if is_command:
            if not DOG.is_stale(state, rev):
                state = DOG.on_command(state, rev)
            continue
        before = state
        state, action = DOG.on_clock(state, rev)
        if action is not None:
            assert action.rev > before.last_drive_rev and action.rev > rev
            assert state.last_commanded is not None
            assert rev - state.last_commanded >= DOG.timeout_revs
            assert state.safe


@pytest.mark.parametrize("bad", [0, -1, 2.5])
def test_timeout_must_be_a_positive_int(bad: object) -> None:
    with pytest.raises(ValueError, match="timeout_revs"):
        CommandWatchdog(bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Per stream: the clock's readings (common/wire/stream_clock.py), restarts, forged blocks.

A, C = 0xA, 0xC  # two epochs of the sensor stream


def test_a_restarted_stream_gets_a_watchdog_of_its_own() -> None:
    """The measured failure: the plant restarted at rev 0 after drives up to rev 210; every
    command for the new stream was stale. Staleness is never compared across streams."""
    state, _ = DOG.on_reading(WatchdogState(), ClockReading("new_track", A, 0))
    for rev in range(209):
        state = DOG.on_command(state, rev + 2)
        state, _ = DOG.on_reading(state, ClockReading("on_track", A, rev))
    assert state.last_drive_rev == 210 and state.stream == A
    state, action = DOG.on_reading(state, ClockReading("new_track", C, 0))
    assert action is None and state == WatchdogState(plant_rev=0, last_commanded=0,
                                                     last_drive_rev=-1, stream=C)
    assert DOG.refusal(state, apply_from_rev=2, stream_epoch=C) is None
    assert DOG.refusal(state, apply_from_rev=2, stream_epoch=0) is None  # not named: this one
    assert DOG.refusal(state, apply_from_rev=211, stream_epoch=A) == "stream"
    state = DOG.on_command(state, 2)
    assert DOG.refusal(state, apply_from_rev=2, stream_epoch=C) == "stale"


def test_the_first_stream_keeps_the_start_up_handshake() -> None:
    state = DOG.on_command(WatchdogState(), 1)  # zero commands for revs 0–1 before any block
    assert DOG.refusal(state, apply_from_rev=5, stream_epoch=A) is None  # no stream yet
    state, action = DOG.on_reading(state, ClockReading("new_track", A, 0))
    assert action is None and (state.stream, state.last_drive_rev) == (A, 1)
    assert DOG.refusal(state, apply_from_rev=1, stream_epoch=A) == "stale"


@pytest.mark.parametrize("kind", ["clock_jump", "other_stream"])
def test_blocks_that_are_not_the_clock_move_nothing(kind: str) -> None:
    state, _ = run_clock(DOG.on_command(WatchdogState(stream=A), 10), [8, 9])
    for _ in range(10):  # however many: the clock stays at 9, the command stays fresh
        after, action = DOG.on_reading(state, ClockReading(kind, A, 9))  # type: ignore[arg-type]
        assert after == state and action is None


NEAR = st.integers(-5 * 512, 5 * 512).map(lambda d: ("near", d))  # around the real index
FAR = st.integers(0, 2**48 - 64).map(lambda i: ("at", i))


@settings(max_examples=100, deadline=None)
@given(forged=st.lists(st.tuples(st.integers(0, 399), st.sampled_from([A, C, 2**63 - 1]),
                                 NEAR | FAR), max_size=30))
# the worst one on the track if the clock took jumps of 4 revolutions: at the end of rev 10 it
# would say rev 15, three past the command for rev 12 (the watchdog's timeout)
@example(forged=[(87, A, ("near", 4 * 512 + 64))])
def test_forged_blocks_never_trip_a_fed_watchdog(
        forged: list[tuple[int, int, tuple[str, int]]]) -> None:
    """A stream with a command every revolution (for 2 revolutions on), any single blocks
    (any epoch; any index, or one up to 5 revolutions from the real one) between
    its blocks: the watchdog never trips and no command is refused."""
    clock, at = StreamClock(512), {k: (e, where) for k, e, where in forged}
    state, dog = StreamClockState(), WatchdogState()
    for k in range(400):  # 50 revolutions of 64-sample blocks
        state, reading = clock.on_block(state, epoch=A, first_index=k * 64, n=64)
        dog, action = DOG.on_reading(dog, reading)
        assert action is None
        if k % 8 == 0:
            assert DOG.refusal(dog, apply_from_rev=k // 8 + 2, stream_epoch=A) is None
            dog = DOG.on_command(dog, k // 8 + 2)
        if k in at:
            epoch, (how, value) = at[k]
            index = max(0, k * 64 + value) if how == "near" else value
            state, reading = clock.on_block(state, epoch=epoch, first_index=index, n=64)
            dog, action = DOG.on_reading(dog, reading)
            assert action is None and dog.stream == A
