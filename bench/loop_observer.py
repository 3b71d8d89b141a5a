"""The closed-loop bench's view of the bus: subscriptions whose callbacks only stamp each
arrival and keep the payload, decoded and filed by revolution after the run."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

import zenoh
from latency import Stamps

from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    AllocatorState,
    ControlCommand,
    ControllerState,
    MessageError,
    SampleBlock,
    SensorInfo,
    decode,
    decode_any,
)


class Observer:
    """Subscriptions of the bench session. During the run the callbacks only stamp the
    arrival time and keep the raw payload (so that this process loads the machine as little
    as possible); :meth:`finish` decodes everything with ``meshguard.common.wire.messages`` and
    files it by revolution."""

    KINDS = ("accel", "command", "drive", "state")

    def __init__(self, spr: int, block: int) -> None:
        self.spr, self.block = spr, block
        self.raw: dict[str, list[tuple[int, bytes]]] = {k: [] for k in self.KINDS}
        self.first_block: dict[int, int] = {}  # rev → plant t_ns of its first block
        self.last_block: dict[int, tuple[int, int]] = {}  # rev → (t_ns, received ns)
        self.commands: dict[int, tuple[int, int]] = {}  # apply_from_rev → (t_ns, seq)
        self.drives: dict[int, tuple[int, int]] = {}  # rev → (received ns, command_seq)
        self.states: dict[int, ControllerState] = {}  # rev → controller state
        self.duplicate_drives = 0
        self.watchdog_drives = 0
        self.clipped_drives = 0
        self.rejected = 0
        self.accel_gaps = 0
        self.gap_revs: list[int] = []  # rev of the block after each gap, once per lost block
        self.watchdog_revs: list[int] = []
        self.alloc_done: dict[int, int] = {}  # rev → t_ns of the AllocatorState (after the put)
        self._accel_seq: int | None = None

    def callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        append, clock = self.raw[kind].append, time.time_ns

        def on_sample(sample: zenoh.Sample) -> None:
            append((clock(), sample.payload.to_bytes()))
        return on_sample

    def latest_rev(self, kind: str) -> int:
        """Revolution of the newest sensor block or drive received so far (−1 for none)."""
        items = self.raw[kind]
        if not items:
            return -1
        payload = items[-1][1]
        with contextlib.suppress(MessageError):
            if kind == "accel":
                return decode(payload, SampleBlock).rev
            return decode(payload, ActuatorDrive).rev
        return -1

    def finish(self) -> None:
        """Decode and file everything received (call after the subscriptions are gone)."""
        for kind in self.KINDS:
            items, self.raw[kind] = self.raw[kind], []
            for recv, payload in items:
                try:
                    self._file(kind, recv, payload)
                except MessageError:
                    self.rejected += 1

    def stamps(self) -> Stamps:
        """The time stamps filed by :meth:`finish`, for :func:`latency.latency_series`."""
        return Stamps(last_block=self.last_block, first_block=self.first_block,
                      commands=self.commands, alloc_done=self.alloc_done, drives=self.drives)

    def subscribe(self, session: zenoh.Session, rig: str) -> list[zenoh.Subscriber]:
        """Declare the four subscriptions on ``session`` (undeclare them before finish)."""
        return [session.declare_subscriber(keys.topic(rig, topic), self.callback(kind))
                for topic, kind in ((keys.SENSOR_ACCEL, "accel"),
                                    (keys.CONTROL_COMMAND, "command"),
                                    (keys.ACTUATOR_DRIVE, "drive"),
                                    (keys.CONTROL_STATE, "state"))]

    def _file(self, kind: str, recv: int, payload: bytes) -> None:
        if kind == "accel":
            b = decode(payload, SampleBlock)
            rev, offset = divmod(b.first_index, self.spr)
            if self._accel_seq is not None and b.seq > self._accel_seq + 1:
                self.accel_gaps += b.seq - self._accel_seq - 1
                self.gap_revs.extend([rev] * (b.seq - self._accel_seq - 1))
            self._accel_seq = b.seq
            if offset == 0:
                self.first_block[rev] = b.t_ns
            if offset + b.n == self.spr:
                self.last_block[rev] = (b.t_ns, recv)
        elif kind == "command":
            cmd = decode(payload, ControlCommand)
            self.commands.setdefault(cmd.apply_from_rev, (cmd.t_ns, cmd.seq))
        elif kind == "drive":
            d = decode(payload, ActuatorDrive)
            if d.watchdog or d.command_seq < 0:
                self.watchdog_drives += 1
                self.watchdog_revs.append(d.rev)
                return
            self.clipped_drives += d.clipped
            if d.rev in self.drives:
                self.duplicate_drives += 1
            else:
                self.drives[d.rev] = (recv, d.command_seq)
        elif kind == "state":
            msg = decode_any(payload)
            if isinstance(msg, ControllerState):
                self.states[msg.rev] = msg
            elif isinstance(msg, AllocatorState) and not msg.watchdog:
                self.alloc_done.setdefault(msg.rev, msg.t_ns)


def query_info(session: zenoh.Session, rig: str, timeout: float = 3.0) -> SensorInfo | None:
    """The plant's ``sensor/info`` (late drives, rejects, next index), None without a reply."""
    for reply in session.get(keys.topic(rig, keys.SENSOR_INFO), timeout=timeout):
        if reply.ok is not None:
            with contextlib.suppress(MessageError):
                return decode(reply.ok.payload.to_bytes(), SensorInfo)
    return None
