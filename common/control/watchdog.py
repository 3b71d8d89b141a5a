"""The allocator's command watchdog, on the sensor node's clock, as an immutable state.

Time is the sensor node's revolution counter (the ``rev`` of its sample blocks), never wall
time, and it is kept per stream (common/wire/stream_clock.py):
:meth:`CommandWatchdog.on_reading` takes the clock's reading of each block, and a new track of
the clock (a restarted sensor node, its revolutions counting from 0 again) starts a watchdog
of its own, so that nothing of the old stream (its revolutions driven, its trip) is compared
with the new one. Blocks that are not the clock (a jump, another stream) move nothing.

The watchdog trips when the sensor node has run ``timeout_revs`` revolutions past the last
one a valid command addressed (counting from the first revolution seen if no command came
yet): the allocator then ramps the drive to zero over the next revolution not yet driven
(:attr:`WatchdogAction.kind` ``"ramp"``) and sends zero drives every revolution after that
(``"zero"``) until a command returns (:meth:`CommandWatchdog.on_command`).

Stale commands: once the sensor node runs, a command addressed to a revolution already driven
is stale (:meth:`CommandWatchdog.is_stale`); before that, the controller's start-up handshake
may re-address revolutions already driven, and those are accepted. A command addressed in
another stream than the clock's (its ``stream_epoch``) is refused as ``stream``
(:meth:`CommandWatchdog.refusal`): its revolutions are not this stream's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

from meshguard.common.wire.stream_clock import ClockReading

Refusal = Literal["stream", "stale"]


@dataclass(frozen=True)
class WatchdogState:
    """What :class:`CommandWatchdog` carries between messages."""

    plant_rev: int | None = None
    """Latest revolution of the sensor node's clock (None before its first block)."""
    last_commanded: int | None = None
    """Revolution that the last valid command addressed."""
    last_drive_rev: int = -1
    """Latest revolution a drive was published for."""
    safe: bool = False
    """Tripped: the drive has been ramped to zero and no command came since."""
    stream: int | None = None
    """Epoch of the sensor stream whose revolutions these are (None before its first block)."""


@dataclass(frozen=True)
class WatchdogAction:
    """A drive the allocator must publish for revolution ``rev``: the last drive ramped to
    zero over that revolution (``ramp``), or all zeros (``zero``)."""

    rev: int
    kind: Literal["ramp", "zero"]


@dataclass(frozen=True)
class CommandWatchdog:
    """Parameters: ``timeout_revs`` (>= 1) sensor revolutions without a valid command."""

    timeout_revs: int

    def __post_init__(self) -> None:
        if not (isinstance(self.timeout_revs, int) and self.timeout_revs >= 1):
            raise ValueError(f"Parameter timeout_revs={self.timeout_revs!r} is not an int "
                             f">= 1!")

    def is_stale(self, state: WatchdogState, apply_from_rev: int) -> bool:
        """A command for ``apply_from_rev`` comes after a drive for that revolution or a later
        one, while the sensor node runs."""
        return state.plant_rev is not None and apply_from_rev <= state.last_drive_rev

    def refusal(self, state: WatchdogState, *, apply_from_rev: int, stream_epoch: int
                ) -> Refusal | None:
        """Why a command for ``apply_from_rev`` of stream ``stream_epoch`` (0: not named)
        must not be driven, or None: ``stream`` if it names another stream than the clock's,
        ``stale`` (:meth:`is_stale`)."""
        if stream_epoch and state.stream is not None and stream_epoch != state.stream:
            return "stream"
        return "stale" if self.is_stale(state, apply_from_rev) else None

    def on_command(self, state: WatchdogState, apply_from_rev: int) -> WatchdogState:
        """A valid command was driven for ``apply_from_rev``: the watchdog is quiet again."""
        return replace(state, last_commanded=apply_from_rev, last_drive_rev=apply_from_rev,
                       safe=False)

    def on_reading(self, state: WatchdogState, reading: ClockReading
                   ) -> tuple[WatchdogState, WatchdogAction | None]:
        """A block's reading of the stream clock: the new state and the drive to publish,
        if any. A ``new_track`` after the first starts afresh for its stream (the first
        keeps the start-up handshake's commands); blocks that are not the clock do
        nothing."""
        if reading.kind == "new_track":
            state = (replace(state, stream=reading.epoch) if state.stream is None
                     else WatchdogState(stream=reading.epoch))
        elif reading.kind != "on_track":
            return state, None
        return self.on_clock(state, reading.rev)

    def on_clock(self, state: WatchdogState, rev: int
                 ) -> tuple[WatchdogState, WatchdogAction | None]:
        """The sensor node reached revolution ``rev``: the new state and the drive to
        publish, if any. Revolutions at or before the latest seen are ignored."""
        if state.plant_rev is not None and rev <= state.plant_rev:
            return state, None
        last = rev if state.last_commanded is None else state.last_commanded
        state = replace(state, plant_rev=rev, last_commanded=last)
        if rev - last < self.timeout_revs:
            return state, None
        nxt = max(rev + 1, state.last_drive_rev + 1)
        if not state.safe:
            return replace(state, safe=True, last_drive_rev=nxt), WatchdogAction(nxt, "ramp")
        if nxt == rev + 1:
            return replace(state, last_drive_rev=nxt), WatchdogAction(nxt, "zero")
        return state, None
