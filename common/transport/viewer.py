"""The read-only tools' bus: one :class:`ViewerBus` interface, :class:`ZenohViewerBus` and its
in-memory twin :class:`MemoryViewerBus` side by side.

The dashboard, the exporter, the notifier, ``record``, ``alerts``, ``status`` and ``up``'s
watch publish nothing: they subscribe to key expressions of any rig, ask (the alert history,
``sensor/info``, health), watch the liveliness tokens and declare their own (with their health
query: :func:`~meshguard.common.transport.bus.declare_presence`). Unlike a
:class:`~meshguard.common.transport.bus.Bus` (one rig, topics relative to it) a viewer bus takes
whole key expressions (``meshguard/*/monitor/alerts``): these tools look at every rig.

Every reply names its answerer (:attr:`Reply.replier <meshguard.common.transport.bus.Reply>`,
the zenoh id of the session that sent it) and none is consolidated away: two answerers'
replies on one key both arrive, so a history can be judged whole
(:mod:`meshguard.common.wire.history`).

Callbacks (zenoh's threads, or the memory network's caller) only hand over: a sample to a
:class:`~meshguard.common.transport.bus.Receiver` (an ``Inbox``), a token change to
``on_change``, a finished query's replies to ``done``; none may block or call the bus.

:func:`alive` and :func:`wait_alive` ask which tokens are live, on a viewer bus or on any
zenoh session (the tests' and the benches').
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Protocol

import zenoh

from meshguard.common.transport.bus import (
    HealthResponder,
    HealthSource,
    MemoryNetwork,
    MemoryQueryable,
    Receiver,
    Reply,
    TokenWatcher,
    declare_presence,
    memory_id,
    received,
    zenoh_reply,
)
from meshguard.common.transport.credentials import open_session_as
from meshguard.common.wire import keys

log = logging.getLogger("meshguard.viewer")


@dataclass(frozen=True, order=True)
class Alive:
    """One liveliness token: a running service."""

    rig: str
    service: str
    pid: int


AliveChange = Callable[[Alive, bool], None]  # (token, present)
Replies = Callable[[list[Reply]], None]  # every reply of one query, once it finished


def _parsed(key: str) -> Alive | None:
    try:
        return Alive(*keys.parse_alive(key))
    except ValueError:
        return None


class ViewerBus(Protocol):
    """A read-only tool's connection to every rig; use it as a context manager (leaving it
    undeclares everything it declared)."""

    service: str

    def subscribe(self, key_expr: str, receiver: Receiver) -> None:
        """Deliver every sample on ``key_expr`` (any rig) to ``receiver.push``."""
    def get(self, selector: str, *, timeout: float = 5.0) -> list[Reply]:
        """Every reply to ``selector`` within ``timeout`` s, none consolidated away."""
    def query(self, selector: str, done: Replies, *, timeout: float = 5.0) -> None:
        """Ask ``selector`` without waiting: ``done(replies)`` once, when the query finished
        (every answerer finalised it, or ``timeout`` s passed)."""
    def watch_alive(self, key_expr: str, on_change: AliveChange, *, history: bool) -> None:
        """``on_change(token, present)`` as tokens on ``key_expr`` (``keys.alive(...)``) come
        and go; with ``history`` first for those live now."""
    def alive(self, rig: str = "*", *, service: str = "*", timeout_s: float = 1.0
              ) -> set[Alive]:
        """The live tokens of ``rig`` (or ``*``) and ``service`` (or ``*``) now."""
    def declare_alive(self, source: HealthSource) -> None:
        """Answer ``source``'s health query and declare its token (once per bus)."""
    def close(self) -> None: ...
    def __enter__(self) -> ViewerBus: ...
    def __exit__(self, *exc: object) -> None: ...


class ZenohViewerBus:
    """A read-only tool's zenoh client session, as the identity of ``service`` from the
    credential directory ``credentials``; waits up to ``timeout_s`` for the router (None: as
    long as it takes), not past ``stop``
    (:class:`~meshguard.common.transport.connect.RouterUnavailable`,
    :class:`~meshguard.common.transport.connect.ConnectInterrupted`)."""

    def __init__(self, endpoint: str, service: str, credentials: Path, *,
                 stop: threading.Event | None = None, timeout_s: float | None = None) -> None:
        self.service = service
        self.session = open_session_as(service, endpoint, credentials,
                                       stop=stop or threading.Event(), log=log,
                                       timeout_s=timeout_s)
        self._declared: list[Any] = []
        self._health: HealthResponder | None = None

    def __enter__(self) -> ZenohViewerBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for entity in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):  # already gone with a lost router
                entity.undeclare()
        self._declared.clear()
        if self._health is not None:
            self._health.close()
            self._health = None
        self.session.close()

    def subscribe(self, key_expr: str, receiver: Receiver) -> None:
        self._declared.append(self.session.declare_subscriber(
            key_expr, lambda sample: receiver.push(received(sample))))

    def get(self, selector: str, *, timeout: float = 5.0) -> list[Reply]:
        return [zenoh_reply(r) for r in self.session.get(
            selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)]

    def query(self, selector: str, done: Replies, *, timeout: float = 5.0) -> None:
        replies: list[Reply] = []

        def collect(reply: zenoh.Reply) -> None:
            replies.append(zenoh_reply(reply))
        # the handler's drop runs once the query is finished: every reply is in by then
        self.session.get(selector, zenoh.handlers.Callback(collect, lambda: done(replies)),
                         timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)

    def watch_alive(self, key_expr: str, on_change: AliveChange, *, history: bool) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            token = _parsed(str(sample.key_expr))
            if token is not None:
                on_change(token, sample.kind == zenoh.SampleKind.PUT)
        self._declared.append(self.session.liveliness().declare_subscriber(
            key_expr, on_sample, history=history))

    def alive(self, rig: str = "*", *, service: str = "*", timeout_s: float = 1.0
              ) -> set[Alive]:
        return alive(self.session, rig, service=service, timeout_s=timeout_s)

    def declare_alive(self, source: HealthSource) -> None:
        self._health, declared = declare_presence(self.session, source)
        self._declared += declared


class MemoryViewerBus:
    """A :class:`ViewerBus` on a :class:`~meshguard.common.transport.bus.MemoryNetwork`: the
    same network the ``MemoryBus``\\ es of the services it watches are on. :meth:`query` asks
    on a thread of its own (the network's ``get`` waits for the answering services)."""

    def __init__(self, network: MemoryNetwork, service: str) -> None:
        self.service = service
        self.network = network
        self.zid = memory_id()
        self._subscribed: list[tuple[str, Receiver]] = []
        self._queryables: list[MemoryQueryable] = []
        self._tokens: list[str] = []
        self._watchers: list[tuple[str, TokenWatcher]] = []
        self._queries: list[threading.Thread] = []
        self._health: HealthResponder | None = None

    def __enter__(self) -> MemoryViewerBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for thread in self._queries:
            thread.join()
        self._queries.clear()
        self.network.withdraw(subscribed=self._subscribed, queryables=self._queryables,
                              tokens=self._tokens, watchers=self._watchers)
        for own in (self._subscribed, self._queryables, self._tokens, self._watchers):
            own.clear()
        if self._health is not None:
            self._health.close()
            self._health = None

    def subscribe(self, key_expr: str, receiver: Receiver) -> None:
        entry = (key_expr, receiver)
        self._subscribed.append(entry)
        with self.network.lock:
            self.network.subscribers.append(entry)

    def get(self, selector: str, *, timeout: float = 5.0) -> list[Reply]:
        return self.network.get(selector, timeout)

    def query(self, selector: str, done: Replies, *, timeout: float = 5.0) -> None:
        thread = threading.Thread(target=lambda: done(self.network.get(selector, timeout)),
                                  name=f"query {selector}", daemon=True)
        self._queries = [t for t in self._queries if t.is_alive()] + [thread]
        thread.start()

    def watch_alive(self, key_expr: str, on_change: AliveChange, *, history: bool) -> None:
        def on_token(key: str, present: bool) -> None:
            token = _parsed(key)
            if token is not None:
                on_change(token, present)
        self._watchers.append(self.network.watch(key_expr, on_token, history=history))

    def alive(self, rig: str = "*", *, service: str = "*", timeout_s: float = 1.0
              ) -> set[Alive]:
        return {token for key in self.network.live(keys.alive(rig, service))
                if (token := _parsed(key)) is not None}

    def declare_alive(self, source: HealthSource) -> None:
        self._health, entry, token = self.network.declare_presence(source, self.zid)
        self._queryables.append(entry)
        self._tokens.append(token)


def alive(session: zenoh.Session, rig: str = "*", *, service: str = "*",
          timeout_s: float = 1.0) -> set[Alive]:
    """The services of ``rig`` (or ``*``) whose liveliness tokens the router knows now
    (``service``: only those of that service)."""
    found = set()
    for reply in session.liveliness().get(keys.alive(rig, service), timeout=timeout_s):
        if reply.ok is not None and (token := _parsed(str(reply.ok.key_expr))) is not None:
            found.add(token)
    return found


def wait_alive(source: ViewerBus | zenoh.Session, wanted: Iterable[tuple[str, str]], *,
               timeout_s: float, stop: threading.Event | None = None,
               check: Callable[[], None] = lambda: None) -> set[tuple[str, str]]:
    """Wait until every ``(rig, service)`` of ``wanted`` holds a token (asked on a viewer
    bus or a zenoh session); returns those still missing at ``timeout_s`` or when ``stop`` is
    set (empty: all alive). ``check()`` runs between polls (e.g. raising when a child died)."""
    ask: Callable[..., set[Alive]] = (partial(alive, source)
                                      if isinstance(source, zenoh.Session) else source.alive)
    stop = stop or threading.Event()
    missing = set(wanted)
    rigs = {rig for rig, _ in missing}
    selector = rigs.pop() if len(rigs) == 1 else "*"
    deadline = time.monotonic() + timeout_s
    while missing and not stop.is_set() and time.monotonic() < deadline:
        missing -= {(a.rig, a.service) for a in ask(selector, timeout_s=0.5)}
        check()
        if missing:
            stop.wait(0.05)
    return missing
