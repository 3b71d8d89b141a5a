"""A small layer over zenoh: sessions from config, publishers that number their messages,
subscribers that hand raw samples to a bounded queue, validation counters, liveliness.

Zenoh callbacks run on zenoh's threads; they only copy the payload into an :class:`Inbox`
(never decode, never call zenoh). The service's own thread takes items off the inbox and
decodes them with :meth:`Inbox.decode`, which validates, counts rejects by reason and logs each
reason at most once per ``LOG_INTERVAL_S``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from . import keys
from .messages import (
    Message,
    MessageError,
    SampleBlock,
    SchemaMismatch,
    decode,
    decode_any,
)
from .revolution import AssemblerState, Revolution, feed
from .zenoh_config import client_config, router_config  # noqa: F401 (re-exported)

log = logging.getLogger("meshguard.bus")
M = TypeVar("M", bound=Message)
LOG_INTERVAL_S = 10.0


@dataclass
class Received:
    """One raw sample off the bus."""

    key: str
    payload: bytes
    deleted: bool = False


class Rejects:
    """Counts rejected messages by ``reason`` and logs each reason with a rate limit."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.counts: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}

    def add(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -LOG_INTERVAL_S) >= LOG_INTERVAL_S:
            self._last_log[reason] = now
            log.warning("%s: rejected message (%s, %d so far): %s", self.service, reason,
                        self.counts[reason], detail)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class SeqTracker:
    """Per-key sequence check: gaps are counted, repeats and regressions rejected as stale.

    The first ``seq`` seen on a key is accepted whatever it is, with no gap counted. After
    that a ``seq`` of 0 after a higher one is taken as the publisher restarting (accepted, no
    gap); any other ``seq`` not above the last accepted one, a repeated 0 included, is stale.
    """

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.gaps = 0

    def accept(self, key: str, seq: int) -> bool:
        """Whether ``seq`` is new on ``key`` (then it becomes the last one); False if stale."""
        last = self.last.get(key)
        restart = seq == 0 and last is not None and last > 0
        if last is not None and seq <= last and not restart:
            return False
        if last is not None and seq > last + 1:
            self.gaps += seq - last - 1
        self.last[key] = seq
        return True


class Inbox:
    """Bounded queue fed by zenoh callbacks; overflow drops the new sample and counts it."""

    def __init__(self, service: str, maxsize: int = 4096) -> None:
        self._q: queue.Queue[Received] = queue.Queue(maxsize=maxsize)
        self.rejects = Rejects(service)
        self.seq = SeqTracker()
        self.overflow = 0

    def callback(self, sample: zenoh.Sample) -> None:
        """The zenoh handler: copy and enqueue, nothing else."""
        item = Received(str(sample.key_expr), sample.payload.to_bytes(),
                        sample.kind == zenoh.SampleKind.DELETE)
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.overflow += 1

    def get(self, timeout: float) -> Received | None:
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None

    def peek(self) -> bool:
        """Whether anything is waiting."""
        return not self._q.empty()

    def drain(self) -> Iterator[Received]:
        while True:
            try:
                yield self._q.get_nowait()
            except queue.Empty:
                return

    def decode(self, item: Received, cls: type[M], *, check_seq: bool = True) -> M | None:
        """Validate ``item`` as ``cls``; on failure count and log the reason, return None."""
        msg = self._accept(item, lambda payload: decode(payload, cls), check_seq)
        return msg if msg is None or isinstance(msg, cls) else None

    def decode_one_of(self, item: Received, classes: tuple[type[Message], ...]
                      ) -> Message | None:
        """Like :meth:`decode` for a topic that carries several message types."""
        def parse(payload: bytes) -> Message:
            msg = decode_any(payload)
            if not isinstance(msg, classes):
                raise SchemaMismatch(f"unexpected message type {msg.TYPE!r}")
            return msg
        return self._accept(item, parse, True)

    def _accept(self, item: Received, parse: Callable[[bytes], Message], check_seq: bool
                ) -> Message | None:
        try:
            msg = parse(item.payload)
        except MessageError as exc:
            self.rejects.add(exc.reason, f"{item.key}: {exc}")
            return None
        stream = f"{item.key}#{msg.TYPE}"  # one publisher per key and message type
        if check_seq and not self.seq.accept(stream, msg.seq):
            self.rejects.add("stale", f"{item.key}: seq {msg.seq} not after "
                                      f"{self.seq.last[stream]}")
            return None
        return msg


class QueryInbox:
    """Bounded queue of incoming queries, answered by the service's thread; overflow drops."""

    def __init__(self, maxsize: int = 64) -> None:
        self._q: queue.Queue[zenoh.Query] = queue.Queue(maxsize=maxsize)

    def callback(self, query: zenoh.Query) -> None:
        """The zenoh handler: enqueue, nothing else."""
        try:
            self._q.put_nowait(query)
        except queue.Full:
            query.drop()

    def drain(self) -> Iterator[zenoh.Query]:
        while True:
            try:
                yield self._q.get_nowait()
            except queue.Empty:
                return


class SampleInbox(Inbox):
    """An inbox for ``sensor/accel`` that validates the blocks and assembles revolutions."""

    def __init__(self, service: str, samples_per_rev: int, maxsize: int = 4096) -> None:
        super().__init__(service, maxsize)
        self.samples_per_rev = samples_per_rev
        self.assembler = AssemblerState(samples_per_rev)
        self.last_block_samples = 0

    def backlog_samples(self) -> int:
        """Samples waiting in the queue (approximate: block size from the last block)."""
        return self._q.qsize() * self.last_block_samples

    @property
    def lost(self) -> int:
        """Revolutions that could not be completed, plus missing or overflowed blocks."""
        return self.assembler.dropped + self.seq.gaps + self.overflow

    def next_revolutions(self, timeout: float) -> list[Revolution]:
        """Wait up to ``timeout`` s for one block; return the revolutions it completed."""
        item = self.get(timeout)
        block = None if item is None else self.decode(item, SampleBlock)
        if block is None:
            return []
        if block.samples_per_rev != self.samples_per_rev:
            self.rejects.add("value", f"samples_per_rev {block.samples_per_rev}, configured "
                                      f"{self.samples_per_rev}")
            return []
        self.last_block_samples = block.n
        return feed(self.assembler, block.first_index, block.angle_rad, block.samples)


class Bus:
    """One service's zenoh session for one rig. Use as a context manager.

    ``publisher(topic, control=True)`` gives the control-path QoS of ARCHITECTURE.md (reliable,
    congestion control BLOCK, real-time priority, express); ``control=False`` the sensor-stream
    QoS (DROP: a slow consumer never throttles the sensor node).
    """

    def __init__(self, endpoint: str, rig: str, service: str) -> None:
        self.rig = keys.check_rig(rig)
        self.service = service
        self.session = zenoh.open(client_config(endpoint))
        self._token: Any = None
        self._lock = threading.Lock()
        self._declared: list[Any] = []

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            for entity in reversed(self._declared):
                with contextlib.suppress(zenoh.ZError):  # already gone with a lost router
                    entity.undeclare()
            self._declared.clear()
            self.session.close()

    def declare_alive(self) -> None:
        """Declare ``meshguard/<rig>/alive/<service>/<pid>`` while the session lives."""
        self._token = self.session.liveliness().declare_token(
            keys.alive(self.rig, self.service, os.getpid()))
        self._declared.append(self._token)

    def publisher(self, topic: str, *, control: bool) -> NumberedPublisher:
        key = keys.topic(self.rig, topic)
        if control:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME, express=True,
                reliability=zenoh.Reliability.RELIABLE)
        else:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP)
        self._declared.append(pub)
        return NumberedPublisher(pub, self.rig)

    def queryable(self, topic: str, inbox: QueryInbox) -> None:
        """Declare a queryable whose queries wait in ``inbox``."""
        self._declared.append(
            self.session.declare_queryable(keys.topic(self.rig, topic), inbox.callback))

    def subscribe(self, topic: str, inbox: Inbox, *, rig: str | None = None) -> None:
        sub = self.session.declare_subscriber(keys.topic(rig or self.rig, topic), inbox.callback)
        self._declared.append(sub)


class NumberedPublisher:
    """Builds messages with this publisher's rig and next ``seq`` and puts them."""

    def __init__(self, publisher: zenoh.Publisher, rig: str) -> None:
        self._pub = publisher
        self.rig = rig
        self.seq = 0

    def build(self, cls: type[M], **fields: Any) -> M:
        """A message stamped with this publisher's rig and next ``seq`` (not yet sent)."""
        return cls(rig=self.rig, seq=self.seq, **fields)

    def put(self, msg: Message) -> None:
        """Send a message from :meth:`build`; the next one gets the next ``seq``."""
        if msg.seq != self.seq:
            raise ValueError(f"message seq {msg.seq} is not this publisher's next, {self.seq}")
        self._pub.put(msg.encode())
        self.seq += 1

    def send(self, cls: type[M], **fields: Any) -> M:
        msg = self.build(cls, **fields)
        self.put(msg)
        return msg
