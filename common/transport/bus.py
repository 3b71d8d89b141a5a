"""The bus a service talks to: one :class:`Bus` interface, two implementations side by side.

- :class:`ZenohBus`: one zenoh client session for one rig (the services' real bus).
- :class:`MemoryBus`: buses on one in-process :class:`MemoryNetwork`, for unit tests of wiring
  and for benches: a put is delivered synchronously into every matching subscriber's inbox,
  queries reach the matching queryables, liveliness tokens are visible to every bus.

The read-only tools' bus, across rigs, is beside it (common/transport/viewer.py); both declare
their liveliness tokens through :func:`declare_presence` (or the memory network's).

Both take the same inboxes. Zenoh callbacks (or the memory network) only copy the payload into
an :class:`Inbox` (never decode, never call zenoh) and wake the bus's :class:`Wakeup`; the
service's own thread blocks in :meth:`Bus.wait` until anything arrived in any of its inboxes
(or ``stop`` is set), takes the items off and decodes them with :meth:`Inbox.decode`, which
validates, counts rejects by reason and logs each reason at most once per ``LOG_INTERVAL_S``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import secrets
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, TypeVar

import zenoh

from meshguard.common.dsp.revolution import AssemblerState, Revolution, feed, restart
from meshguard.common.transport.connect import open_client
from meshguard.common.transport.credentials import client_config_for
from meshguard.common.transport.zenoh_config import client_config, router_config  # noqa: F401 (re-exported)
from meshguard.common.wire import health, keys
from meshguard.common.wire.messages import (
    Health,
    Message,
    MessageError,
    SampleBlock,
    SchemaMismatch,
    decode,
    decode_any,
    new_epoch,
    process_epoch,
)
from meshguard.common.wire.stream_clock import ClockReading, StreamClock, StreamClockState

log = logging.getLogger("meshguard.bus")
M = TypeVar("M", bound=Message)
T = TypeVar("T")
LOG_INTERVAL_S = 10.0
STOP_CHECK_S = 0.1  # longest a Bus.wait goes without looking at its stop event


@dataclass
class Received:
    """One raw sample off the bus."""

    key: str
    payload: bytes
    deleted: bool = False


@dataclass(frozen=True)
class Reply:
    """One reply to :meth:`Bus.get`: ``ok`` False for an error reply (``payload`` its text);
    ``replier`` names the session that answered (its zenoh id; "" when zenoh does not say)."""

    key: str
    payload: bytes
    ok: bool
    replier: str = ""


class Receiver(Protocol):
    """Where a subscription delivers (an :class:`Inbox`): :meth:`push` is called on zenoh's
    thread (or the putting one), so it only copies or counts."""

    def push(self, item: Received) -> None: ...


def received(sample: zenoh.Sample) -> Received:
    """A zenoh sample as a :class:`Received` (its payload copied)."""
    return Received(str(sample.key_expr), sample.payload.to_bytes(),
                    sample.kind == zenoh.SampleKind.DELETE)


def zenoh_reply(reply: zenoh.Reply) -> Reply:
    """A zenoh reply as a :class:`Reply` (its payload copied, its replier's zenoh id)."""
    replier = reply.replier_id
    by = "" if replier is None else str(replier.zid)
    if reply.ok is not None:
        return Reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True, by)
    err = reply.err
    return Reply("", err.payload.to_bytes() if err else b"", False, by)


class Wakeup:
    """One wake-up for all of a service's inboxes: callbacks :meth:`notify`, the service's
    thread blocks in :meth:`wait`."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pending = False

    def notify(self) -> None:
        with self._cond:
            self._pending = True
            self._cond.notify_all()

    def wait(self, stop: threading.Event, timeout: float) -> bool:
        """Block until something arrived since the last wait, ``stop`` is set, or ``timeout``
        s passed (``stop`` is looked at every ``STOP_CHECK_S``); True if something arrived."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._pending and not stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, STOP_CHECK_S))
            arrived, self._pending = self._pending, False
        return arrived


class Rejects:
    """Counts rejected messages by ``reason`` and logs each reason with a rate limit."""

    def __init__(self, service: str) -> None:
        self.service = service
        self.counts: Counter[str] = Counter()
        self._last_log: dict[str, float] = {}
        self.last: health.Stamped | None = None  # the last reject (its health's last error)

    def add(self, reason: str, detail: str) -> None:
        self.counts[reason] += 1
        self.last = (time.time_ns(), health.clip(f"rejected ({reason}): {detail}"))
        now = time.monotonic()
        if now - self._last_log.get(reason, -LOG_INTERVAL_S) >= LOG_INTERVAL_S:
            self._last_log[reason] = now
            log.warning("%s: rejected message (%s, %d so far): %s", self.service, reason,
                        self.counts[reason], detail)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


class SeqTracker:
    """Sequence check per stream (a key and message type) and publisher epoch.

    Every (stream, epoch) has its own counter. The first ``seq`` of an epoch not seen before
    is accepted whatever it is (a publisher that started, or one joined mid-stream), with no
    gap counted; after that ``seq > last + 1`` counts the missing ones as gaps and
    ``seq ≤ last`` is stale. So a restart (a new epoch) is taken at once, a replayed message
    of a known epoch is stale, and a forged huge ``seq`` only advances the forger's own
    epoch, never the real publisher's. The ``EPOCHS_KEPT`` most recent epochs of each stream
    are remembered; an older one counts as new again.
    """

    EPOCHS_KEPT = 4

    def __init__(self) -> None:
        self.streams: dict[str, OrderedDict[int, int]] = {}  # stream → epoch → last seq
        self.gaps = 0
        self.new_epochs = 0  # epochs that joined a stream after its first one

    def accept(self, stream: str, epoch: int, seq: int) -> bool:
        """Whether ``seq`` of ``epoch`` is new on ``stream`` (it becomes the last); False if
        stale."""
        epochs = self.streams.setdefault(stream, OrderedDict())
        last = epochs.get(epoch)
        if last is not None and seq <= last:
            return False
        if last is None:
            self.new_epochs += bool(epochs)
        elif seq > last + 1:
            self.gaps += seq - last - 1
        epochs[epoch] = seq
        epochs.move_to_end(epoch)
        while len(epochs) > self.EPOCHS_KEPT:
            epochs.popitem(last=False)
        return True

    def last(self, stream: str, epoch: int) -> int | None:
        """The last ``seq`` accepted from ``epoch`` on ``stream``, if any."""
        epochs = self.streams.get(stream)
        return None if epochs is None else epochs.get(epoch)


class Inbox:
    """Bounded queue fed by zenoh callbacks (or a :class:`MemoryNetwork`); overflow drops the
    new sample and counts it. :meth:`Bus.subscribe` attaches the bus's :class:`Wakeup`."""

    def __init__(self, service: str, maxsize: int = 4096) -> None:
        self._q: queue.Queue[Received] = queue.Queue(maxsize=maxsize)
        self.rejects = Rejects(service)
        self.seq = SeqTracker()
        self.overflow = 0
        self.wakeup: Wakeup | None = None

    def push(self, item: Received) -> None:
        """Enqueue ``item`` (or count it as overflow) and wake the service."""
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.overflow += 1
        if self.wakeup is not None:
            self.wakeup.notify()

    def callback(self, sample: zenoh.Sample) -> None:
        """The zenoh handler: copy and enqueue, nothing else."""
        self.push(received(sample))

    def get(self, timeout: float) -> Received | None:
        """The next item, waiting up to ``timeout`` s (0: only what is already there)."""
        try:
            return self._q.get(timeout=timeout) if timeout > 0 else self._q.get_nowait()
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

    def counts(self) -> health.InboxCounts:
        """What this inbox counted so far (read from any thread)."""
        return health.InboxCounts(dict(self.rejects.counts), self.seq.gaps, self.overflow)

    def decode(self, item: Received, cls: type[M], *, check_seq: bool = True) -> M | None:
        """Validate ``item`` as ``cls`` (its ``rig`` the key's, its ``seq`` new for its
        epoch); on failure count and log the reason, return None."""
        msg = self._accept(item, lambda: decode(item.payload, cls, key=item.key), check_seq)
        return msg if msg is None or isinstance(msg, cls) else None

    def decode_one_of(self, item: Received, classes: tuple[type[Message], ...]
                      ) -> Message | None:
        """Like :meth:`decode` for a topic that carries several message types."""
        def parse() -> Message:
            msg = decode_any(item.payload, key=item.key)
            if not isinstance(msg, classes):
                raise SchemaMismatch(f"unexpected message type {msg.TYPE!r}")
            return msg
        return self._accept(item, parse, True)

    def _accept(self, item: Received, parse: Callable[[], Message], check_seq: bool
                ) -> Message | None:
        try:
            msg = parse()
        except MessageError as exc:
            self.rejects.add(exc.reason, f"{item.key}: {exc}")
            return None
        stream = f"{item.key}#{msg.TYPE}"  # the two publishers of control/state are apart
        if check_seq and not self.seq.accept(stream, msg.epoch, msg.seq):
            self.rejects.add("stale", f"{item.key}: seq {msg.seq} of epoch {msg.epoch:x} not "
                                      f"after {self.seq.last(stream, msg.epoch)}")
            return None
        return msg


class Query(Protocol):
    """What a service uses of a query waiting in a :class:`QueryInbox` (``zenoh.Query``, or a
    :class:`MemoryQuery`). Use it as a context manager: leaving it finalises the query."""

    @property
    def key_expr(self) -> Any: ...
    @property
    def parameters(self) -> Any: ...  # .get(name) -> str | None
    def reply(self, key_expr: Any, payload: Any) -> Any: ...
    def reply_err(self, payload: Any) -> Any: ...
    def drop(self) -> None: ...
    def __enter__(self) -> Any: ...
    def __exit__(self, *exc: Any) -> Any: ...


class QueryInbox:
    """Bounded queue of incoming queries, answered by the service's thread; overflow drops."""

    def __init__(self, maxsize: int = 64) -> None:
        self._q: queue.Queue[Query] = queue.Queue(maxsize=maxsize)
        self.wakeup: Wakeup | None = None

    def callback(self, query: Query) -> None:
        """The zenoh handler: enqueue, nothing else."""
        try:
            self._q.put_nowait(query)
        except queue.Full:
            query.drop()
        if self.wakeup is not None:
            self.wakeup.notify()

    def drain(self) -> Iterator[Query]:
        while True:
            try:
                yield self._q.get_nowait()
            except queue.Empty:
                return


class HealthResponder(QueryInbox):
    """Answers health queries on a thread of its own, never the service's loop: the zenoh
    handler only enqueues (bounded, overflow dropped); the thread replies on ``key`` with
    ``build(n)``'s encoding, the n-th health message (n = 0, 1, … its ``seq``)."""

    def __init__(self, key: str, build: Callable[[int], Health]) -> None:
        super().__init__(maxsize=16)
        self.key = key
        self.wakeup = self._wake = Wakeup()
        self._build = build
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"health {key}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._stop, 1.0)
            for query in self.drain():
                with query:
                    if not self._stop.is_set():
                        self._answer(query)
        for query in self.drain():
            query.drop()

    def _answer(self, query: Query) -> None:
        try:
            payload = self._build(self._seq).encode()
        except Exception as exc:  # a counter hook failed or gave something unsendable
            log.error("health of %s: cannot answer: %s: %s", self.key, type(exc).__name__, exc)
            query.reply_err(str(exc).encode())
            return
        self._seq += 1
        if not reply_on(query, self.key, payload):
            log.debug("health of %s: the reply was not accepted", self.key)

    def close(self) -> None:
        """Stop the thread (pending queries are finalised unanswered)."""
        self._stop.set()
        self._wake.notify()
        self._thread.join(timeout=5.0)


@dataclass
class HealthSource:
    """What a service's health is made of: its publishers (topic → publisher), inboxes,
    counter hooks (called on the health thread: they must only read) and this process's
    :class:`~meshguard.common.wire.health.LastError`. A :class:`Bus` keeps one; a read-only
    tool makes its own and serves it with its viewer bus's ``declare_alive``."""

    rig: str
    service: str
    epoch: int = field(default_factory=new_epoch)
    publishers: dict[str, NumberedPublisher] = field(default_factory=dict)
    inboxes: list[Inbox] = field(default_factory=list)
    hooks: list[Callable[[], Mapping[str, int]]] = field(default_factory=list)
    uptime: health.Uptime = field(default_factory=health.Uptime)
    last_error: health.LastError = field(default_factory=health.last_error_handler)

    def health(self, seq: int = 0) -> Health:
        """The health message now, as the ``seq``-th reply."""
        inboxes = list(self.inboxes)
        counts = health.counters({t: p.seq for t, p in list(self.publishers.items())},
                                 [inbox.counts() for inbox in inboxes],
                                 [hook() for hook in self.hooks])
        last = health.latest(self.last_error.last, *(inbox.rejects.last for inbox in inboxes))
        return Health(rig=self.rig, epoch=self.epoch, seq=seq, service=self.service,
                      pid=os.getpid(), uptime_s=self.uptime.seconds(),
                      counters={k: float(v) for k, v in counts.items()},
                      last_error=None if last is None else last[1],
                      last_error_t_ns=None if last is None else last[0])


class StreamInbox(Inbox):
    """An inbox for ``sensor/accel`` that validates the blocks and runs each one through a
    per-stream clock (common/wire/stream_clock.py): :meth:`read` returns the block and what it
    was to the clock. A block of the current epoch off its track is rejected as
    ``clock_jump`` (counted, logged with the rate limit, never the clock); a new track of the
    clock is logged and counted in ``stream_restarts``. ``clock`` defaults to
    :meth:`StreamClock.following` (every new epoch at once, every index of its epoch)."""

    def __init__(self, service: str, samples_per_rev: int, maxsize: int = 4096, *,
                 clock: StreamClock | None = None) -> None:
        super().__init__(service, maxsize)
        self.samples_per_rev = samples_per_rev
        self.clock = clock or StreamClock.following(samples_per_rev)
        self.clock_state = StreamClockState()
        self.last_block_samples = 0

    def _admit(self, block: SampleBlock) -> bool:
        """Whether ``block`` may reach the clock (a subclass's checks; counted if not)."""
        if block.samples_per_rev != self.samples_per_rev:
            self.rejects.add("value", f"samples_per_rev {block.samples_per_rev}, configured "
                                      f"{self.samples_per_rev}")
            return False
        return True

    def read(self, item: Received) -> tuple[SampleBlock, ClockReading] | None:
        """Validate ``item`` as a block and clock it; None if it was rejected."""
        block = self.decode(item, SampleBlock)
        if block is None or not self._admit(block):
            return None
        self.clock_state, reading = self.clock.on_block(
            self.clock_state, epoch=block.epoch, first_index=block.first_index, n=block.n)
        if reading.kind == "clock_jump":
            self.rejects.add("clock_jump", f"{item.key}: a block at index {block.first_index} "
                                           f"of epoch {block.epoch:x}, whose clock is at "
                                           f"revolution {reading.rev}")
        elif reading.kind == "new_track" and self.restarts:
            log.info("%s: a new sensor stream (epoch %x, from index %d): a new clock",
                     self.rejects.service, block.epoch, block.first_index)
        return block, reading

    @property
    def restarts(self) -> int:
        """New tracks the clock took after the first (restarted sensor nodes, say)."""
        return max(0, self.clock_state.tracks - 1)

    def counts(self) -> health.InboxCounts:
        return replace(super().counts(), stream_restarts=self.restarts)

    def clock_counters(self) -> dict[str, int]:
        """The clock's own counts for a service's health (``Bus.add_counters``):
        ``other_stream_blocks`` (blocks of another epoch that were not the clock) and
        ``sensor_conflicts`` (times two streams began to be live at once)."""
        state = self.clock_state
        return {"other_stream_blocks": state.other_blocks, "sensor_conflicts": state.conflicts}

    def backlog_samples(self) -> int:
        """Samples waiting in the queue (approximate: block size from the last block)."""
        return self._q.qsize() * self.last_block_samples


class SampleInbox(StreamInbox):
    """A :class:`StreamInbox` that assembles the revolutions of the stream that is its clock.

    A block with another number of rows than ``channels`` is rejected and counted (reason
    ``channels``); with ``channels=None`` the first block of each stream fixes its rows (1–16,
    :attr:`stream_channels`) and a later block of that stream with other rows is rejected.
    Only the clock's track is assembled; when a new track becomes the clock (the sensor node
    restarted, its indices counting from 0 again, perhaps with other channels; or, with a
    clock that allows it, its stream resumed further on) the assembly starts afresh
    (:func:`revolution.restart`) instead of ignoring the stream until it passes the old index,
    from the new track's blocks that came before it was the clock (the last
    ``handover_revs + 1`` revolutions of blocks off the clock are held for that), so that its
    first revolution is not lost to the handover; a consumer that reads rows by name asks
    ``sensor/info`` again then.
    """

    def __init__(self, service: str, samples_per_rev: int, maxsize: int = 4096, *,
                 channels: int | None = 3, clock: StreamClock | None = None) -> None:
        super().__init__(service, samples_per_rev, maxsize, clock=clock)
        self.channels = channels  # rows a block must have (None: those of its stream)
        self.assembler = AssemblerState(samples_per_rev, channels or 1)
        self.epoch: int | None = None  # of the stream being assembled
        self._off_clock: deque[SampleBlock] = deque()  # latest blocks that were not the clock
        self._off_clock_limit = (self.clock.handover_revs + 1) * samples_per_rev  # samples

    @property
    def stream_channels(self) -> int:
        """Rows of the blocks of the stream being assembled."""
        return self.assembler.channels

    def _reject_rows(self, rows: int) -> None:
        self.rejects.add("channels", f"a block of {rows} rows; "
                                     f"{self.channels or self.stream_channels} expected")

    def _admit(self, block: SampleBlock) -> bool:
        if not super()._admit(block):
            return False
        if self.channels is not None and block.channels != self.channels:
            self._reject_rows(block.channels)
            return False
        return True

    def counts(self) -> health.InboxCounts:
        return replace(super().counts(), incomplete_revs=self.assembler.dropped)

    @property
    def lost(self) -> int:
        """Revolutions that could not be completed, plus missing or overflowed blocks."""
        return self.assembler.dropped + self.seq.gaps + self.overflow

    def next_revolutions(self, timeout: float) -> list[Revolution]:
        """Take one block, waiting up to ``timeout`` s (0: only if one is already there);
        return the revolutions it completed."""
        item = self.get(timeout)
        return [] if item is None else self.revolutions_of(item)

    def revolutions_of(self, item: Received) -> list[Revolution]:
        """Validate ``item`` as a block and return the revolutions it completed."""
        got = self.read(item)
        if got is None:
            return []
        block, reading = got
        if reading.kind == "new_track":
            self.assembler = restart(self.assembler, channels=block.channels)
            self.epoch = block.epoch
            return [rev for b in (*self._held_for(block), block) for rev in self._feed(b)]
        if reading.kind != "on_track":
            self._off_clock.append(block)
            while sum(b.n for b in self._off_clock) > self._off_clock_limit:
                self._off_clock.popleft()
            return []
        if block.channels != self.stream_channels:
            self._reject_rows(block.channels)
            return []
        return self._feed(block)

    def _held_for(self, block: SampleBlock) -> list[SampleBlock]:
        """The held blocks of the track that ``block`` made the clock (and no more held)."""
        earliest = block.first_index - self._off_clock_limit
        held = [b for b in self._off_clock if b.epoch == block.epoch
                and b.channels == block.channels and earliest <= b.first_index < block.first_index]
        self._off_clock.clear()
        return sorted(held, key=lambda b: b.first_index)

    def _feed(self, block: SampleBlock) -> list[Revolution]:
        self.last_block_samples = block.n
        return feed(self.assembler, block.first_index, block.angle_rad, block.samples)


class Sink(Protocol):
    """Where a :class:`NumberedPublisher` puts its bytes (a ``zenoh.Publisher``, say)."""

    def put(self, payload: bytes, /) -> Any: ...


class NumberedPublisher:
    """Builds messages with this publisher's rig, epoch (default: the process's) and next
    ``seq`` and puts them."""

    def __init__(self, sink: Sink, rig: str, epoch: int | None = None) -> None:
        self._sink = sink
        self.rig = rig
        self.epoch = process_epoch() if epoch is None else epoch
        self.seq = 0

    def build(self, cls: type[M], **fields: Any) -> M:
        """A message stamped with this publisher's rig, epoch and next ``seq`` (not sent)."""
        return cls(rig=self.rig, epoch=self.epoch, seq=self.seq, **fields)

    def put(self, msg: Message) -> None:
        """Send a message from :meth:`build`; the next one gets the next ``seq``."""
        if msg.seq != self.seq:
            raise ValueError(f"message seq {msg.seq} is not this publisher's next, {self.seq}")
        self._sink.put(msg.encode())
        self.seq += 1

    def send(self, cls: type[M], **fields: Any) -> M:
        msg = self.build(cls, **fields)
        self.put(msg)
        return msg


class Bus(Protocol):
    """One service's connection to the bus for one rig; use it as a context manager.

    ``publisher(topic, control=True)`` gives the control-path QoS of ARCHITECTURE.md (reliable,
    congestion control BLOCK, real-time priority, express); ``control=False`` the sensor-stream
    QoS (DROP: a slow consumer never throttles the sensor node). Topics are relative to
    ``meshguard/<rig>/`` (``meshguard.common.wire.keys``); ``subscribe`` may name another rig, or
    ``*``.
    """

    rig: str
    service: str
    epoch: int  # of every message this bus publishes: drawn afresh for each bus

    def publisher(self, topic: str, *, control: bool) -> NumberedPublisher: ...
    def subscribe(self, topic: str, inbox: Inbox, *, rig: str | None = None) -> None: ...
    def queryable(self, topic: str, inbox: QueryInbox) -> None:
        """Declare a queryable whose queries wait in ``inbox``."""
    def get(self, topic: str, *, parameters: str = "", timeout: float = 5.0
            ) -> list[Reply]:
        """Query ``meshguard/<rig>/<topic>?<parameters>``; every reply within ``timeout`` s."""
    def declare_alive(self) -> None:
        """Declare ``meshguard/<rig>/alive/<service>/<pid>`` while the bus lives, after the
        health queryable ``meshguard/<rig>/health/<service>`` (:meth:`health`, answered on a
        thread of its own): a live token means the health query is answered."""
    def add_counters(self, hook: Callable[[], Mapping[str, int]]) -> None:
        """Add a service's own counters to its health (``hook`` is called on the health
        thread: it must only read)."""
    def health(self, seq: int = 0) -> Health:
        """This process's health now: counters of every publisher and inbox of this bus,
        the ``add_counters`` hooks', the last error."""
    def alive(self, service: str = "*", *, timeout: float = 1.0) -> list[tuple[str, int]]:
        """``(service, pid)`` of every live token of this rig (``service="*"``: all)."""
    def wait(self, stop: threading.Event, timeout: float) -> bool:
        """Block until anything arrived in any of this bus's inboxes, ``stop`` is set, or
        ``timeout`` s passed; True if something arrived."""
    def close(self) -> None: ...
    def __enter__(self) -> Bus: ...
    def __exit__(self, *exc: object) -> None: ...


class _Wiring:
    """What both implementations share: rig, service, epoch, the wake-up, the context
    manager."""

    def __init__(self, rig: str, service: str) -> None:
        self.rig = keys.check_rig(rig)
        self.service = service
        self.epoch = new_epoch()
        self.wakeup = Wakeup()
        self.health_source = HealthSource(self.rig, service, self.epoch)
        self._health: HealthResponder | None = None

    def _attach(self, inbox: Inbox | QueryInbox) -> None:
        inbox.wakeup = self.wakeup
        if isinstance(inbox, Inbox) and inbox not in self.health_source.inboxes:
            self.health_source.inboxes.append(inbox)  # once, if it takes several topics

    def _numbered(self, topic: str, sink: Sink) -> NumberedPublisher:
        pub = NumberedPublisher(sink, self.rig, self.epoch)
        self.health_source.publishers[topic] = pub
        return pub

    def _close_health(self) -> None:
        if self._health is not None:
            self._health.close()
            self._health = None

    def add_counters(self, hook: Callable[[], Mapping[str, int]]) -> None:
        self.health_source.hooks.append(hook)

    def health(self, seq: int = 0) -> Health:
        return self.health_source.health(seq)

    def wait(self, stop: threading.Event, timeout: float) -> bool:
        return self.wakeup.wait(stop, timeout)

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> _Wiring:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _selector(rig: str, topic: str, parameters: str) -> str:
    key = keys.topic(rig, topic)
    return f"{key}?{parameters}" if parameters else key


def _alive_pairs(found: list[str]) -> list[tuple[str, int]]:
    return sorted({keys.parse_alive(key)[1:] for key in found})


class ZenohBus(_Wiring):
    """One service's zenoh session for one rig (:class:`Bus`), as the identity of ``service``
    from the credential directory ``credentials`` (common/transport/credentials.py). Waits for the
    router as long as it takes, until ``stop`` is set
    (:class:`~meshguard.common.transport.connect.ConnectInterrupted`)."""

    def __init__(self, endpoint: str, rig: str, service: str, credentials: Path, *,
                 stop: threading.Event | None = None) -> None:
        super().__init__(rig, service)
        self.session = open_session(endpoint, service, credentials,
                                    stop=stop or threading.Event(), rig=rig)
        self._lock = threading.Lock()
        self._declared: list[Any] = []

    def __enter__(self) -> ZenohBus:
        return self

    def close(self) -> None:
        self._close_health()
        with self._lock:
            for entity in reversed(self._declared):
                with contextlib.suppress(zenoh.ZError):  # already gone with a lost router
                    entity.undeclare()
            self._declared.clear()
            self.session.close()

    def declare_alive(self) -> None:
        self._health, declared = declare_presence(self.session, self.health_source)
        self._declared += declared

    def alive(self, service: str = "*", *, timeout: float = 1.0) -> list[tuple[str, int]]:
        replies = self.session.liveliness().get(keys.alive(self.rig, service), timeout=timeout)
        return _alive_pairs([str(r.ok.key_expr) for r in replies if r.ok is not None])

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
        return self._numbered(topic, pub)

    def queryable(self, topic: str, inbox: QueryInbox) -> None:
        self._attach(inbox)
        self._declared.append(
            self.session.declare_queryable(keys.topic(self.rig, topic), inbox.callback))

    def subscribe(self, topic: str, inbox: Inbox, *, rig: str | None = None) -> None:
        self._attach(inbox)
        sub = self.session.declare_subscriber(keys.topic(rig or self.rig, topic), inbox.callback)
        self._declared.append(sub)

    def get(self, topic: str, *, parameters: str = "", timeout: float = 5.0) -> list[Reply]:
        return [zenoh_reply(reply) for reply in
                self.session.get(_selector(self.rig, topic, parameters), timeout=timeout)]


def reply_on(query: Query, key: str, payload: bytes) -> bool:
    """Reply on ``key`` if the query accepts it (``key`` intersects the query's key
    expression), else on the query's own key expression; False if neither was accepted."""
    for target in (key, query.key_expr):
        try:
            query.reply(target, payload)
            return True
        except zenoh.ZError:
            continue
    return False


def _serve_health(session: zenoh.Session, source: HealthSource
                  ) -> tuple[HealthResponder, zenoh.Queryable[None]]:
    responder = HealthResponder(keys.health(source.rig, source.service), source.health)
    return responder, session.declare_queryable(responder.key, responder.callback)


def declare_presence(session: zenoh.Session, source: HealthSource
                     ) -> tuple[HealthResponder, list[Any]]:
    """Answer ``meshguard/<rig>/health/<service>`` from ``source`` (on the responder's
    thread), then declare the liveliness token ``meshguard/<rig>/alive/<service>/<pid>``, so a
    live token means the health query is answered: the one place a zenoh token is declared.
    Returns the responder (close it) and the queryable and token (undeclare them, the token
    first)."""
    responder, queryable = _serve_health(session, source)
    token = session.liveliness().declare_token(
        keys.alive(source.rig, source.service, os.getpid()))
    return responder, [queryable, token]


def open_session(endpoint: str, service: str, credentials: Path, *, stop: threading.Event,
                 rig: str | None = None) -> zenoh.Session:
    """The one place a MeshGuard service opens its zenoh session: as ``service``'s identity
    (bound to ``rig`` where the credential set has per-rig identities), waiting for the router
    for ever ("waiting for router at …" once) but not past ``stop``."""
    return open_client(lambda ms: client_config_for(credentials, service, endpoint,
                                                    connect_timeout_ms=ms, rig=rig),
                       endpoint, timeout_s=None, stop=stop, log=log)


# ---------------------------------------------------------------------------------------------
# The in-memory twin.


def _intersects(a: str, b: str) -> bool:
    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


class MemoryQuery:
    """A query on a :class:`MemoryNetwork`, answered like a ``zenoh.Query``: replies must
    intersect its key expression and carry the answering bus's ``replier`` id; leaving the
    ``with`` block (or :meth:`drop`) finalises it."""

    def __init__(self, key_expr: str, parameters: str, replier: str = "") -> None:
        self.key_expr = key_expr
        self.parameters: dict[str, str] = dict(
            part.partition("=")[::2] for part in parameters.split(";") if part)
        self.replier = replier
        self.replies: list[Reply] = []
        self.done = threading.Event()

    def reply(self, key_expr: Any, payload: bytes) -> None:
        key = str(key_expr)
        if not _intersects(key, self.key_expr):
            raise zenoh.ZError(f"Attempted to reply on `{key}`, which does not intersect "
                               f"with query `{self.key_expr}`")
        self.replies.append(Reply(key, bytes(payload), True, self.replier))

    def reply_err(self, payload: bytes) -> None:
        self.replies.append(Reply("", bytes(payload), False, self.replier))

    def drop(self) -> None:
        self.done.set()

    def __enter__(self) -> MemoryQuery:
        return self

    def __exit__(self, *exc: object) -> None:
        self.drop()


MemoryQueryable = tuple[str, QueryInbox, str]  # key expression, inbox, replier id
TokenWatcher = Callable[[str, bool], None]  # (token key, present)


def memory_id() -> str:
    """A fresh id for a bus on a :class:`MemoryNetwork` (what a zenoh session's id is to
    its replies)."""
    return secrets.token_hex(16)


@dataclass
class MemoryNetwork:
    """The in-process stand-in for a router: every :class:`MemoryBus` made by :meth:`bus`
    sees the others' puts (delivered synchronously, in the putting thread), queryables and
    liveliness tokens; a token watcher hears tokens come and go (in the declaring thread).
    Key expressions match as in zenoh (``*``, ``**``)."""

    subscribers: list[tuple[str, Receiver]] = field(default_factory=list)
    queryables: list[MemoryQueryable] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    watchers: list[tuple[str, TokenWatcher]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def bus(self, rig: str, service: str) -> MemoryBus:
        return MemoryBus(self, rig, service)

    def put(self, key: str, payload: bytes) -> None:
        with self.lock:
            targets = [inbox for expr, inbox in self.subscribers if _intersects(expr, key)]
        for inbox in targets:
            inbox.push(Received(key, payload))

    def get(self, selector: str, timeout: float) -> list[Reply]:
        """Hand a query to every matching queryable; wait (up to ``timeout`` s) until each
        finalised it, as a zenoh ``get`` does (an unanswered one yields an error reply)."""
        key, _, parameters = selector.partition("?")
        with self.lock:
            targets = [(inbox, replier) for expr, inbox, replier in self.queryables
                       if _intersects(expr, key)]
        queries = [MemoryQuery(key, parameters, replier) for _, replier in targets]
        for (inbox, _), query in zip(targets, queries, strict=True):
            inbox.callback(query)
        deadline = time.monotonic() + timeout
        out: list[Reply] = []
        for query in queries:
            if not query.done.wait(max(0.0, deadline - time.monotonic())):
                out.append(Reply("", b"Timeout", False))
            out.extend(query.replies)
        return out

    def live(self, selector: str) -> list[str]:
        with self.lock:
            return [token for token in self.tokens if _intersects(selector, token)]

    def watch(self, selector: str, on_change: TokenWatcher, *, history: bool
              ) -> tuple[str, TokenWatcher]:
        """Call ``on_change(token, present)`` as tokens matching ``selector`` come and go
        (with ``history``, first for those live now); the entry to :meth:`withdraw`."""
        entry = (selector, on_change)
        with self.lock:
            self.watchers.append(entry)
            present = [t for t in self.tokens if _intersects(selector, t)] if history else []
        for token in present:
            on_change(token, True)
        return entry

    def declare_presence(self, source: HealthSource, replier: str
                         ) -> tuple[HealthResponder, MemoryQueryable, str]:
        """The twin of :func:`declare_presence`: the health queryable answered from
        ``source``, then the token; returns the responder and what to :meth:`withdraw`."""
        responder = HealthResponder(keys.health(source.rig, source.service), source.health)
        entry: MemoryQueryable = (responder.key, responder, replier)
        token = keys.alive(source.rig, source.service, os.getpid())
        with self.lock:
            self.queryables.append(entry)
            self.tokens.append(token)
        self._tell(token, True)
        return responder, entry, token

    def withdraw(self, *, subscribed: Iterable[tuple[str, Receiver]] = (),
                 queryables: Iterable[MemoryQueryable] = (), tokens: Iterable[str] = (),
                 watchers: Iterable[tuple[str, TokenWatcher]] = ()) -> None:
        """Remove what a bus declared (its tokens' watchers hear them go)."""
        gone = list(tokens)
        with self.lock:
            _remove(self.subscribers, subscribed)
            _remove(self.queryables, queryables)
            _remove(self.watchers, watchers)
            for token in gone:
                self.tokens.remove(token)
        for token in gone:
            self._tell(token, False)

    def _tell(self, token: str, present: bool) -> None:
        with self.lock:
            watching = [w for selector, w in self.watchers if _intersects(selector, token)]
        for on_change in watching:
            on_change(token, present)


def _remove(entries: list[T], own: Iterable[T]) -> None:
    mine = list(own)
    entries[:] = [e for e in entries if e not in mine]


class MemoryBus(_Wiring):
    """A :class:`Bus` on a :class:`MemoryNetwork` (no zenoh session, no threads)."""

    def __init__(self, network: MemoryNetwork, rig: str, service: str) -> None:
        super().__init__(rig, service)
        self.network = network
        self.zid = memory_id()
        self._subscribed: list[tuple[str, Receiver]] = []
        self._queryables: list[MemoryQueryable] = []
        self._tokens: list[str] = []

    def __enter__(self) -> MemoryBus:
        return self

    def close(self) -> None:
        self._close_health()
        self.network.withdraw(subscribed=self._subscribed, queryables=self._queryables,
                              tokens=self._tokens)
        self._subscribed.clear()
        self._queryables.clear()
        self._tokens.clear()

    def publisher(self, topic: str, *, control: bool) -> NumberedPublisher:
        return self._numbered(topic, _MemorySink(self.network, keys.topic(self.rig, topic)))

    def subscribe(self, topic: str, inbox: Inbox, *, rig: str | None = None) -> None:
        self._attach(inbox)
        entry: tuple[str, Receiver] = (keys.topic(rig or self.rig, topic), inbox)
        self._subscribed.append(entry)
        with self.network.lock:
            self.network.subscribers.append(entry)

    def queryable(self, topic: str, inbox: QueryInbox) -> None:
        self._attach(inbox)
        entry = (keys.topic(self.rig, topic), inbox, self.zid)
        self._queryables.append(entry)
        with self.network.lock:
            self.network.queryables.append(entry)

    def get(self, topic: str, *, parameters: str = "", timeout: float = 5.0) -> list[Reply]:
        return self.network.get(_selector(self.rig, topic, parameters), timeout)

    def declare_alive(self) -> None:
        self._health, entry, token = self.network.declare_presence(self.health_source,
                                                                   self.zid)
        self._queryables.append(entry)
        self._tokens.append(token)

    def alive(self, service: str = "*", *, timeout: float = 1.0) -> list[tuple[str, int]]:
        return _alive_pairs(self.network.live(keys.alive(self.rig, service)))


@dataclass(frozen=True)
class _MemorySink:
    network: MemoryNetwork
    key: str

    def put(self, payload: bytes, /) -> None:
        self.network.put(self.key, payload)
