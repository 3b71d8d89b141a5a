"""Forged publishers for process tests on a real router: a session of an identity the
router's access control lets put a key (the sensor's ``sensor/accel``, the controller's
``control/command``, the allocator's ``actuator/drive``), and :class:`Mirror`, a second sensor
stream on the same indices as the real one."""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass

import zenoh

from meshguard.common.wire import keys
from meshguard.common.wire.messages import Message, SampleBlock, decode, new_epoch


@dataclass
class Forger:
    """A session (of the identity whose key it forges) that puts on the rig's ``topic``."""

    session: zenoh.Session
    rig: str = "rig1"
    topic: str = keys.SENSOR_ACCEL

    def put(self, msg: Message) -> None:
        self.session.put(keys.topic(self.rig, self.topic), msg.encode())


class Mirror:
    """A second stream on the same indices: every block of the real stream ``stream`` again
    (its samples × 1.5), in an epoch of its own, from the sensor identity (a thread; the
    zenoh callback only queues)."""

    def __init__(self, forger: Forger, client: zenoh.Session, stream: int) -> None:
        self.forger, self.stream = forger, stream
        self.epoch = new_epoch()
        self.blocks: queue.Queue[bytes] = queue.Queue(maxsize=1000)
        self.sent = 0
        self.stop = threading.Event()
        self.sub = client.declare_subscriber(keys.topic(forger.rig, keys.SENSOR_ACCEL),
                                             self._queue)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _queue(self, sample: zenoh.Sample) -> None:
        if not self.stop.is_set():
            self.blocks.put_nowait(sample.payload.to_bytes())

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                block = decode(self.blocks.get(timeout=0.1), SampleBlock)
            except queue.Empty:
                continue
            if block.epoch == self.stream:
                self.forger.put(SampleBlock(
                    rig=self.forger.rig, epoch=self.epoch, seq=self.sent,
                    first_index=block.first_index, fs_hz=block.fs_hz,
                    samples_per_rev=block.samples_per_rev, angle_rad=block.angle_rad,
                    samples=1.5 * block.samples))
                self.sent += 1

    def __enter__(self) -> Mirror:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.sub.undeclare()
