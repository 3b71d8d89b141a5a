"""The sensor node's clock as a consumer keeps it: per stream, never across streams.

ARCHITECTURE.md (Timing model): time is the sensor node's sample clock per stream epoch; a new
epoch (a restart) starts a new clock, staleness is never compared across epochs, and a jump
inside one epoch is rejected, not adopted. :class:`StreamClock` decides, block by block, which
sample blocks of ``sensor/accel`` are that clock. Pure: an immutable
:class:`StreamClockState` in, a new one and a :class:`ClockReading` out; no bus, no wall time.

Tracks. A *track* is a run of blocks of one epoch whose sample indices follow on from each
other: a block continues a track when it has the track's epoch and its ``first_index`` is
within ``max_jump_revs`` revolutions of the index after the track's latest block (a few lost
or reordered blocks stay on the track). The clock is one track, the *current* one, and its
revolution is the highest ``first_index // samples_per_rev`` among its blocks.

- The first block ever starts the current track (``new_track``).
- A block of the current track is ``on_track`` (it moves the clock forward, or not at all).
- A block of the current epoch that does not continue the current track is a ``clock_jump``:
  counted, never the clock. A block of another epoch is ``other_stream``. Either starts (or
  continues) a *candidate* track.
- A candidate becomes the current track (``new_track``) once the current track has been
  silent while ``handover_revs`` revolutions of the candidate's samples came in after its
  first block: a restarted sensor node (a new epoch, indices from 0 again), or one stream that
  resumed further on after an outage of the bus. So one block, however far its index and
  however long, never moves the clock, and a dead stream's clock never holds the live one
  back. During a conflict (below) the clock stays where it is: a stall of the current
  stream while the other's backlog comes is no handover; once the conflict has cleared
  (the current stream silent for ``window_revs``), the other takes over.

Receive clock. Silence and liveness are measured in samples received, on all tracks together
(:attr:`StreamClockState.tick`): no track's own index can be trusted to measure another's.

Conflict. Two tracks are *live at once* when each has delivered at least ``handover_revs``
revolutions of samples after the first block of its run (a run ends when the track is silent
for ``window_revs`` revolutions of the receive clock), the latest within those
``window_revs``, and each delivered a block after the other's run began (interleaved, so a
restart, where the old stream stops and the new one starts, is no conflict).
:attr:`StreamClockState.conflict` says so: two sensor streams on one rig's ``sensor/accel``,
so that nobody can tell which one is the gear. It clears ``window_revs`` revolutions after
one of them falls silent.

Examples
--------
>>> clock = StreamClock(samples_per_rev=512)
>>> s, r = clock.on_block(StreamClockState(), epoch=7, first_index=0, n=256)
>>> r.kind, r.rev
('new_track', 0)
>>> s, r = clock.on_block(s, epoch=7, first_index=256 + 10**7, n=256)  # one forged block
>>> r.kind, s.rev, s.clock_jumps
('clock_jump', 0, 1)
>>> s, r = clock.on_block(s, epoch=7, first_index=512, n=256)
>>> r.kind, r.rev
('on_track', 1)
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

ReadingKind = Literal["on_track", "new_track", "clock_jump", "other_stream"]
MAX_CANDIDATES = 4  # candidate tracks remembered besides the current one (oldest dropped)


@dataclass(frozen=True)
class Track:
    """One run of blocks of one epoch with consecutive indices."""

    epoch: int
    next_index: int
    """Sample index after the track's latest block (the highest seen)."""
    rev: int
    """Highest revolution ``first_index // samples_per_rev`` of its blocks."""
    last_tick: int
    """Receive clock (samples) after its latest block."""
    run_start: int
    """Receive clock before the first block of its current run (since its last silence)."""
    run: int
    """Samples it delivered in its current run after the run's first block (so that one
    block, however long, is never a run)."""


@dataclass(frozen=True)
class StreamClockState:
    """What :class:`StreamClock` carries from one block to the next."""

    current: Track | None = None
    """The track that is the clock (None before the first block)."""
    candidates: tuple[Track, ...] = ()
    """Other tracks seen lately, oldest first."""
    tick: int = 0
    """Receive clock: samples received on all tracks."""
    tracks: int = 0
    """Tracks that became the clock (the first one, and one per ``new_track`` after it)."""
    clock_jumps: int = 0
    """Blocks of the current epoch off the current track (``clock_jump`` readings)."""
    other_blocks: int = 0
    """Blocks of another epoch that did not become the clock (``other_stream`` readings)."""
    conflict: bool = False
    """Two tracks live at once (module docstring)."""
    conflicts: int = 0
    """Times a conflict began."""

    @property
    def epoch(self) -> int | None:
        """Epoch of the current track (None before the first block)."""
        return None if self.current is None else self.current.epoch

    @property
    def rev(self) -> int | None:
        """The clock: the current track's revolution (None before the first block)."""
        return None if self.current is None else self.current.rev


@dataclass(frozen=True)
class ClockReading:
    """What one block was to the clock: ``kind`` (module docstring), the current track's
    ``epoch`` and revolution ``rev`` after it."""

    kind: ReadingKind
    epoch: int
    rev: int


@dataclass(frozen=True)
class StreamClock:
    """Parameters of the per-stream clock (module docstring).

    Parameters
    ----------
    samples_per_rev : int
        Samples per revolution (>= 1).
    max_jump_revs : int or None
        Revolutions (>= 1) a block may start away from the index after its track's latest
        block and still continue it; None: any block of a track's epoch continues it. Keep it
        below the allocator's watchdog timeout (3 revolutions by default) and the controller's
        lead (``1 + delay_revs``): then one forged block on the track moves the clock by
        less than the watchdog tolerates.
    handover_revs : int
        Revolutions of samples (>= 0) of a candidate, with the current track silent, before
        the candidate becomes the clock; also the run that makes a track live. 0: every
        block of another track becomes the clock at once (the receive side before per-stream
        clocks: :meth:`following`).
    window_revs : int
        Revolutions of samples (receive clock, >= ``handover_revs``) within which a track's
        latest block must lie for it to be live.
    """

    samples_per_rev: int
    max_jump_revs: int | None = 2
    handover_revs: int = 1
    window_revs: int = 4

    def __post_init__(self) -> None:
        for name, low in (("samples_per_rev", 1), ("handover_revs", 0), ("window_revs", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"Parameter {name}={value!r} is not an int >= {low}!")
        jump = self.max_jump_revs
        if jump is not None and (isinstance(jump, bool) or not isinstance(jump, int)
                                 or jump < 1):
            raise ValueError(f"Parameter max_jump_revs={jump!r} is not None or an int >= 1!")
        if self.window_revs < self.handover_revs:
            raise ValueError(f"Parameter window_revs={self.window_revs} is below "
                             f"handover_revs={self.handover_revs}!")

    @classmethod
    def following(cls, samples_per_rev: int) -> StreamClock:
        """A clock that follows every new epoch at once and every index of its epoch."""
        return cls(samples_per_rev, max_jump_revs=None, handover_revs=0)

    def _continues(self, track: Track, epoch: int, first_index: int) -> bool:
        if track.epoch != epoch:
            return False
        return (self.max_jump_revs is None or abs(first_index - track.next_index)
                <= self.max_jump_revs * self.samples_per_rev)

    def _extend(self, track: Track | None, epoch: int, first_index: int, n: int, tick: int
                ) -> Track:
        """``track`` (None: a new one) with a block of ``n`` samples at ``first_index`` that
        ended at receive clock ``tick``."""
        rev = first_index // self.samples_per_rev
        if track is None:
            return Track(epoch, first_index + n, rev, tick, tick - n, 0)
        silent = tick - n - track.last_tick > self.window_revs * self.samples_per_rev
        return Track(epoch, max(track.next_index, first_index + n), max(track.rev, rev), tick,
                     tick - n if silent else track.run_start, 0 if silent else track.run + n)

    def _live(self, track: Track, tick: int) -> bool:
        spr = self.samples_per_rev
        return (tick - track.last_tick <= self.window_revs * spr
                and track.run >= self.handover_revs * spr)

    def _conflict(self, current: Track, candidates: tuple[Track, ...], tick: int) -> bool:
        return self._live(current, tick) and any(
            self._live(c, tick) and c.last_tick > current.run_start
            and current.last_tick > c.run_start for c in candidates)

    def on_block(self, state: StreamClockState, *, epoch: int, first_index: int, n: int
                 ) -> tuple[StreamClockState, ClockReading]:
        """One valid sample block of ``n`` samples (>= 1) from ``first_index`` of ``epoch``:
        the new state and what the block was to the clock."""
        tick = state.tick + n
        current = state.current
        if current is None:
            track = self._extend(None, epoch, first_index, n, tick)
            return (replace(state, current=track, tick=tick, tracks=1),
                    ClockReading("new_track", epoch, track.rev))
        if self._continues(current, epoch, first_index):
            current = self._extend(current, epoch, first_index, n, tick)
            return (self._judged(state, current, state.candidates, tick),
                    ClockReading("on_track", epoch, current.rev))
        found = next((c for c in state.candidates
                      if self._continues(c, epoch, first_index)), None)
        candidate = self._extend(found, epoch, first_index, n, tick)
        others = tuple(c for c in state.candidates if c is not found)
        handover = self.handover_revs * self.samples_per_rev
        if (tick - current.last_tick >= handover and candidate.run >= handover
                and not state.conflict):
            state = replace(state, tracks=state.tracks + 1)
            return (self._judged(state, candidate, (*others, current)[-MAX_CANDIDATES:], tick),
                    ClockReading("new_track", epoch, candidate.rev))
        kind: ReadingKind = "clock_jump" if epoch == current.epoch else "other_stream"
        state = replace(state, clock_jumps=state.clock_jumps + (kind == "clock_jump"),
                        other_blocks=state.other_blocks + (kind == "other_stream"))
        return (self._judged(state, current, (*others, candidate)[-MAX_CANDIDATES:], tick),
                ClockReading(kind, current.epoch, current.rev))

    def _judged(self, state: StreamClockState, current: Track, candidates: tuple[Track, ...],
                tick: int) -> StreamClockState:
        conflict = self._conflict(current, candidates, tick)
        return replace(state, current=current, candidates=candidates, tick=tick,
                       conflict=conflict,
                       conflicts=state.conflicts + (conflict and not state.conflict))
