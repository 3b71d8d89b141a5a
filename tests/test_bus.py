"""The :class:`common.bus.Bus` interface: every behaviour a service relies on, run on the
in-memory bus and on a real zenoh router alike (``make_bus`` fixture), plus a service wired to
the in-memory bus."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from common import keys
from common.bus import Bus, Inbox, MemoryNetwork, QueryInbox, Wakeup
from common.config import Config
from common.messages import ActuatorDrive, AllocatorState, ControlCommand, Metrics
from services.allocator.service import AllocatorNode
from tests.conftest import BusFactory

TIMEOUT_S = 10.0


def until(predicate: Callable[[], bool], timeout: float = TIMEOUT_S) -> None:
    """Wait for ``predicate`` with a deadline (a real router needs a moment to route a new
    declaration; the memory bus is there at once)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s")
        time.sleep(0.01)


def connected(publisher_bus: Bus, subscriber: Bus) -> None:
    """Once ``publisher_bus`` sees the subscriber's liveliness token, declared after its
    subscriptions, the router routes its puts to them."""
    subscriber.declare_alive()
    until(lambda: any(s == subscriber.service for s, _ in publisher_bus.alive()))


@pytest.fixture
def stop() -> Iterator[threading.Event]:
    event = threading.Event()
    yield event
    event.set()


def metrics(rev: int) -> dict[str, Any]:
    return {"rev": rev, "values": {"rms_m_per_s2": float(rev)}}


def test_a_put_reaches_every_matching_subscriber(make_bus: BusFactory,
                                                 stop: threading.Event) -> None:
    a, b, c = make_bus("a"), make_bus("b"), make_bus("c")
    mine, every_rig, other = Inbox("b"), Inbox("c"), Inbox("b-other")
    b.subscribe(keys.MONITOR_METRICS, mine)
    b.subscribe(keys.MONITOR_TFD, other)
    c.subscribe(keys.MONITOR_METRICS, every_rig, rig="*")
    connected(a, b)
    connected(a, c)
    pub = a.publisher(keys.MONITOR_METRICS, control=False)
    for rev in range(3):
        pub.send(Metrics, **metrics(rev))
    for bus, inbox in ((b, mine), (c, every_rig)):
        got: list[Metrics | None] = []
        while len(got) < 3:
            assert bus.wait(stop, TIMEOUT_S)
            got += [inbox.decode(item, Metrics) for item in inbox.drain()]
        assert [m.rev for m in got if m is not None] == [0, 1, 2]
        assert inbox.rejects.total == 0 and inbox.seq.gaps == 0
    assert not other.peek()


def test_wait_wakes_on_a_message_from_another_thread(make_bus: BusFactory,
                                                     stop: threading.Event) -> None:
    a, b = make_bus("a"), make_bus("b")
    commands, states = Inbox("b"), Inbox("b-state")
    b.subscribe(keys.CONTROL_COMMAND, commands)
    b.subscribe(keys.CONTROL_STATE, states)
    connected(a, b)
    assert not b.wait(stop, 0.05)  # nothing arrived
    pub = a.publisher(keys.CONTROL_STATE, control=True)
    sender = threading.Timer(0.05, lambda: pub.send(
        AllocatorState, rev=1, peak_force_n=0.0, max_residual=0.0, clipped=False,
        watchdog=False, rejected=0, stale=0))
    sender.start()
    try:
        assert b.wait(stop, TIMEOUT_S)  # any of the bus's inboxes wakes it
    finally:
        sender.join()
    until(states.peek)
    assert not commands.peek()


def test_wait_returns_when_stop_is_set(make_bus: BusFactory) -> None:
    bus, stop = make_bus("a"), threading.Event()
    done = threading.Event()
    waiter = threading.Thread(target=lambda: (bus.wait(stop, 3600.0), done.set()))
    waiter.start()
    stop.set()
    waiter.join(timeout=TIMEOUT_S)
    assert done.is_set()


def test_a_queryable_is_answered_by_the_services_thread(make_bus: BusFactory,
                                                        stop: threading.Event) -> None:
    server, client = make_bus("server"), make_bus("client")
    queries = QueryInbox()
    server.queryable(f"{keys.MONITOR_ALERT_HISTORY}/**", queries)
    history = keys.topic("rig1", keys.MONITOR_ALERT_HISTORY)

    def serve() -> None:
        while not stop.is_set():
            server.wait(stop, TIMEOUT_S)
            for query in queries.drain():
                with query:
                    if query.parameters.get("fail"):
                        query.reply_err(b"bad parameters")
                        continue
                    for i in range(3):  # distinct keys: the default consolidation keeps all
                        query.reply(f"{history}/{i}", b"reply %d" % i)

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        connected(client, server)
        replies = client.get(f"{keys.MONITOR_ALERT_HISTORY}/**")
        assert sorted(r.payload for r in replies if r.ok) == [b"reply 0", b"reply 1",
                                                               b"reply 2"]
        assert sorted(r.key for r in replies) == [f"{history}/{i}" for i in range(3)]
        errors = client.get(f"{keys.MONITOR_ALERT_HISTORY}/**", parameters="fail=1")
        assert [(r.ok, r.payload) for r in errors] == [(False, b"bad parameters")]
        assert client.get(keys.SENSOR_INFO, timeout=1.0) == []  # nobody answers that key
    finally:
        stop.set()
        thread.join(timeout=TIMEOUT_S)


def test_liveliness_is_visible_until_the_bus_closes(make_bus: BusFactory) -> None:
    watcher, service = make_bus("watcher"), make_bus("monitor")
    assert watcher.alive("monitor") == []
    service.declare_alive()
    until(lambda: [s for s, _ in watcher.alive("monitor")] == ["monitor"])
    assert [s for s, _ in watcher.alive()] == ["monitor"]  # the watcher declared none
    service.close()
    until(lambda: watcher.alive("monitor") == [])


def test_the_memory_bus_delivers_synchronously_and_forgets_a_closed_bus() -> None:
    net = MemoryNetwork()
    a, b = net.bus("rig1", "a"), net.bus("rig1", "b")
    inbox = Inbox("b")
    b.subscribe(keys.MONITOR_METRICS, inbox)
    pub = a.publisher(keys.MONITOR_METRICS, control=False)
    pub.send(Metrics, **metrics(0))
    assert inbox.peek() and b.wait(threading.Event(), 0.0)
    b.close()
    pub.send(Metrics, **metrics(1))
    assert [item.key for item in inbox.drain()] == ["meshguard/rig1/monitor/metrics"]
    assert net.subscribers == [] and net.tokens == []


def test_a_memory_query_nobody_finalises_times_out_with_an_error_reply() -> None:
    net = MemoryNetwork()
    server, client = net.bus("rig1", "server"), net.bus("rig1", "client")
    server.queryable(keys.SENSOR_INFO, QueryInbox())  # declared, never answered
    assert [r.ok for r in client.get(keys.SENSOR_INFO, timeout=0.05)] == [False]


def test_a_reply_must_intersect_the_query_on_both_buses(make_bus: BusFactory,
                                                        stop: threading.Event) -> None:
    server, client = make_bus("server"), make_bus("client")
    queries = QueryInbox()
    server.queryable(f"{keys.MONITOR_ALERT_HISTORY}/**", queries)
    errors: list[Exception] = []

    def serve() -> None:
        while not stop.is_set():
            server.wait(stop, TIMEOUT_S)
            for query in queries.drain():
                with query:
                    try:
                        query.reply(keys.topic("rig1", "elsewhere"), b"x")
                    except Exception as exc:  # zenoh.ZError on both
                        errors.append(exc)

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        connected(client, server)
        assert client.get(f"{keys.MONITOR_ALERT_HISTORY}/**") == []
        assert len(errors) == 1 and "does not intersect" in str(errors[0])
    finally:
        stop.set()
        thread.join(timeout=TIMEOUT_S)


def test_wakeup_keeps_an_arrival_that_came_before_the_wait() -> None:
    wakeup, stop = Wakeup(), threading.Event()
    wakeup.notify()
    assert wakeup.wait(stop, 0.0)
    assert not wakeup.wait(stop, 0.0)  # consumed


# ---------------------------------------------------------------------------------------------
# A service wired to the bus: the allocator turns a command into a drive and a state.


def test_the_allocator_answers_a_command_with_a_drive(make_bus: BusFactory,
                                                      stop: threading.Event) -> None:
    cfg = Config()
    controller, allocator_bus = make_bus("controller"), make_bus("allocator")
    drives, states = Inbox("test-drives"), Inbox("test-states")
    controller.subscribe(keys.ACTUATOR_DRIVE, drives)
    controller.subscribe(keys.CONTROL_STATE, states)
    node = AllocatorNode(cfg, allocator_bus)  # declares its liveliness after subscribing
    thread = threading.Thread(target=node.run, args=(stop,))
    thread.start()
    try:
        until(lambda: any(s == "allocator" for s, _ in controller.alive()))
        connected(allocator_bus, controller)
        pub = controller.publisher(keys.CONTROL_COMMAND, control=True)
        pub.send(ControlCommand, apply_from_rev=3, orders=(16,), w_n=np.array([100.0]),
                 v_n=np.array([0.0]), mode="fixed")
        until(drives.peek)
        drive = drives.decode(next(drives.drain()), ActuatorDrive)
        assert drive is not None and drive.rev == 3 and drive.command_seq == 0
        assert 0 < np.abs(drive.forces).max() <= cfg.allocator.max_force_n
        until(states.peek)
        state = states.decode(next(states.drain()), AllocatorState)
        assert state is not None and state.rev == 3 and state.rejected == 0
    finally:
        stop.set()
        thread.join(timeout=TIMEOUT_S)
    assert not thread.is_alive()
