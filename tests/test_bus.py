"""The :class:`meshguard.common.transport.bus.Bus` interface: every behaviour a service relies on,
run on the in-memory bus and on a real zenoh router alike (``make_bus`` fixture); services (the
allocator, the monitor's history) wired to both; and the attacks on message trust of issue 7 that
land in this layer (forged sequence numbers, replays, another rig's body, restarts, history
queries)."""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from meshguard.common.config import Config, override
from meshguard.common.transport.bus import (
    Bus,
    Inbox,
    MemoryNetwork,
    QueryInbox,
    Received,
    SampleInbox,
    Wakeup,
    ZenohBus,
)
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    Alert,
    AllocatorState,
    ControlCommand,
    Metrics,
    SampleBlock,
    decode,
)
from meshguard.services import alerts
from meshguard.services.allocator.service import AllocatorNode
from meshguard.services.monitor.service import MonitorNode
from tests.conftest import BusFactory, until

TIMEOUT_S = 10.0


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
    a, b, c = make_bus("monitor"), make_bus("dashboard"), make_bus("record")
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
    a, b = make_bus("allocator"), make_bus("dashboard")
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
    bus, stop = make_bus("dashboard"), threading.Event()
    done = threading.Event()
    waiter = threading.Thread(target=lambda: (bus.wait(stop, 3600.0), done.set()))
    waiter.start()
    stop.set()
    waiter.join(timeout=TIMEOUT_S)
    assert done.is_set()


def test_a_queryable_is_answered_by_the_services_thread(make_bus: BusFactory,
                                                        stop: threading.Event) -> None:
    server, client = make_bus("monitor"), make_bus("dashboard")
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
    watcher, service = make_bus("dashboard"), make_bus("monitor")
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
    server, client = make_bus("monitor"), make_bus("dashboard")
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
    watcher = make_bus("dashboard")  # the controller may not hear actuator/drive: a viewer
    drives, states = Inbox("test-drives"), Inbox("test-states")
    watcher.subscribe(keys.ACTUATOR_DRIVE, drives)
    watcher.subscribe(keys.CONTROL_STATE, states)
    node = AllocatorNode(cfg, allocator_bus)  # declares its liveliness after subscribing
    thread = threading.Thread(target=node.run, args=(stop,))
    thread.start()
    try:
        until(lambda: any(s == "allocator" for s, _ in controller.alive()))
        connected(allocator_bus, watcher)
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


# ---------------------------------------------------------------------------------------------
# Message trust (issue 7): attacks that land in the bus layer, on both buses.


def state(**fields: Any) -> dict[str, Any]:
    return {"rev": 1, "peak_force_n": 0.0, "max_residual": 0.0, "clipped": False,
            "watchdog": False, "rejected": 0, "stale": 0, **fields}


def received(bus: Bus, inbox: Inbox, stop: threading.Event, n: int) -> list[Received]:
    got: list[Received] = []
    while len(got) < n:
        assert bus.wait(stop, TIMEOUT_S), f"{len(got)} of {n} messages"
        got += list(inbox.drain())
    return got


def test_a_forged_huge_seq_never_locks_the_real_publisher_out(
        make_bus: BusFactory, stop: threading.Event) -> None:
    # the forger: a session of an identity the router lets put control/state (the
    # controller's); what it forges is the allocator's state
    real, forger, consumer = make_bus("allocator"), make_bus("controller"), make_bus("monitor")
    inbox = Inbox("monitor")
    consumer.subscribe(keys.CONTROL_STATE, inbox)
    connected(real, consumer)
    connected(forger, consumer)
    pub, forged = (b.publisher(keys.CONTROL_STATE, control=True) for b in (real, forger))
    got: list[Received] = []  # two sessions' puts keep no order between them: each in turn

    def then(n: int) -> None:
        got.extend(received(consumer, inbox, stop, n))

    pub.send(AllocatorState, **state(rev=1))
    then(1)
    forged.seq = 2**62  # seq 2⁶² of the forger's own epoch …
    forged.send(AllocatorState, **state(rev=2, watchdog=True))
    then(1)
    for rev in (3, 4):
        pub.send(AllocatorState, **state(rev=rev))  # … and the real publisher carries on
    then(2)
    forged.seq = 0  # the forger's "restart" from seq 0 is stale: same epoch
    forged.send(AllocatorState, **state(rev=5, watchdog=True))
    replay = forger.publisher(keys.CONTROL_STATE, control=True)
    replay.epoch = real.epoch  # seq 0 of the real publisher's epoch, replayed: stale
    replay.send(AllocatorState, **state(rev=6, watchdog=True))
    then(2)
    decoded = [inbox.decode(item, AllocatorState) for item in got]
    accepted = [(s.epoch == real.epoch, s.rev) for s in decoded if s is not None]
    assert sorted(accepted) == [(False, 2), (True, 1), (True, 3), (True, 4)]
    assert dict(inbox.rejects.counts) == {"stale": 2} and inbox.seq.gaps == 0


def test_a_body_for_another_rig_is_rejected(make_bus: BusFactory,
                                            stop: threading.Event) -> None:
    forger, consumer = make_bus("allocator"), make_bus("controller")
    inbox = Inbox("controller")
    consumer.subscribe(keys.CONTROL_STATE, inbox)
    connected(forger, consumer)
    pub = forger.publisher(keys.CONTROL_STATE, control=True)  # meshguard/rig1/control/state
    pub.rig = "evil"
    pub.send(AllocatorState, **state())
    [item] = received(consumer, inbox, stop, 1)
    assert inbox.decode(item, AllocatorState) is None
    assert dict(inbox.rejects.counts) == {"rig": 1}


def test_a_restarted_sensor_node_is_followed_at_once(make_bus: BusFactory,
                                                     stop: threading.Event) -> None:
    consumer = make_bus("monitor")
    inbox = SampleInbox("monitor", samples_per_rev=16)
    consumer.subscribe(keys.SENSOR_ACCEL, inbox)
    revs: list[tuple[int, int]] = []
    for run in range(2):  # the node's first run reaches rev 4, the restarted one counts again
        node = make_bus("plant")
        connected(node, consumer)
        pub = node.publisher(keys.SENSOR_ACCEL, control=False)
        for first in range(0, 16 * (5 - 3 * run), 8):
            pub.send(SampleBlock, first_index=first, fs_hz=160.0, samples_per_rev=16,
                     angle_rad=0.0, samples=np.full((3, 8), float(run)))
        for item in received(consumer, inbox, stop, 2 * (5 - 3 * run)):
            revs += [(r.rev, int(r.samples[0, 0])) for r in inbox.revolutions_of(item)]
        node.close()
    assert revs == [(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (0, 1), (1, 1)]
    assert inbox.restarts == 1 and inbox.rejects.total == 0 and inbox.lost == 0


@pytest.fixture
def monitor(make_bus: BusFactory, tmp_path: Path, stop: threading.Event
            ) -> Iterator[tuple[MonitorNode, Bus]]:
    """A monitor node on the bus answering history queries in a thread, three alerts
    stored, and a client bus."""
    cfg = override(Config(), monitor={"data_dir": str(tmp_path)})
    node = MonitorNode(cfg, make_bus("monitor"))
    for rev in (10, 20, 30):
        node.store.add(node.alert_pub.build(
            Alert, id=f"rig1:sensor_gap:{rev}:raise:test", kind="sensor_gap",
            severity="warning", rev=rev, message="gap", evidence={"gaps": 1.0}))
    client = make_bus("dashboard")
    thread = threading.Thread(target=node.run, args=(stop,))
    thread.start()
    try:
        until(lambda: [s for s, _ in client.alive("monitor")] == ["monitor"])
        yield node, client
    finally:
        stop.set()
        thread.join(timeout=TIMEOUT_S)
    assert not thread.is_alive()


def test_every_stored_alert_comes_back_with_the_default_consolidation(
        monitor: tuple[MonitorNode, Bus]) -> None:
    _, client = monitor
    replies = client.get(f"{keys.MONITOR_ALERT_HISTORY}/**")
    assert sorted(r.key for r in replies) == [keys.history_reply("rig1", i) for i in range(3)]
    alerts = [decode(r.payload, Alert, key=r.key) for r in replies]
    assert sorted(a.rev for a in alerts) == [10, 20, 30]
    later = client.get(f"{keys.MONITOR_ALERT_HISTORY}/**", parameters="from_rev=15")
    assert sorted(decode(r.payload, Alert).rev for r in later) == [20, 30]
    plain = client.get(keys.MONITOR_ALERT_HISTORY)  # answered on its one key: no crash
    assert plain and all(r.ok and r.key.endswith("/history") for r in plain)


@pytest.mark.parametrize("parameters", ["to_rev=9223372036854775808", "from_rev=-1",
                                        "to_rev=1e3", "severity=panic", "to_rev=" + "9" * 5000])
def test_a_bad_history_query_gets_an_error_reply_and_the_monitor_carries_on(
        monitor: tuple[MonitorNode, Bus], parameters: str) -> None:
    _, client = monitor
    [error] = client.get(f"{keys.MONITOR_ALERT_HISTORY}/**", parameters=parameters)
    assert not error.ok and error.payload
    assert len(client.get(f"{keys.MONITOR_ALERT_HISTORY}/**")) == 3  # still answering


def test_alerts_history_tells_no_alerts_from_no_monitor(
        router: str, creds: Path, tmp_path: Path, stop: threading.Event,
        capsys: pytest.CaptureFixture[str]) -> None:
    def history(**params: Any) -> tuple[int, list[str], str]:
        out = io.StringIO()
        code = alerts.history(router, "rig1", **{"from_rev": None, "to_rev": None, **params},
                              severity="info", as_json=True, timeout=2.0, credentials=creds,
                              out=out)
        return code, out.getvalue().splitlines(), capsys.readouterr().err

    code, lines, err = history()
    assert (code, lines) == (1, []) and "no monitor" in err
    cfg = override(Config(), monitor={"data_dir": str(tmp_path)})
    with ZenohBus(router, "rig1", "monitor", creds) as bus:
        node = MonitorNode(cfg, bus)
        thread = threading.Thread(target=node.run, args=(stop,))
        thread.start()
        try:
            until(lambda: bool(bus.alive("monitor")))
            code, lines, err = history()
            assert (code, lines) == (0, []) and "no stored alerts" in err
            for rev in (5, 6):
                node.store.add(node.alert_pub.build(
                    Alert, id=f"rig1:watchdog:{rev}:raise:test", kind="watchdog",
                    severity="warning", rev=rev, message="no commands", evidence={}))
            code, lines, _ = history()
            assert code == 0 and [json.loads(line)["rev"] for line in lines] == [5, 6]
            code, lines, err = history(to_rev=9223372036854775808)
            assert (code, lines) == (1, []) and "to_rev=9223372036854775808" in err
            assert thread.is_alive()
        finally:
            stop.set()
            thread.join(timeout=TIMEOUT_S)


def test_a_block_of_other_rows_is_counted_by_the_fusion_and_taken_by_the_clock(
        make_bus: BusFactory, stop: threading.Event) -> None:
    node, controller, allocator = make_bus("daq"), make_bus("controller"), make_bus("allocator")
    fusion, clock = SampleInbox("controller", samples_per_rev=16), Inbox("allocator-clock")
    controller.subscribe(keys.SENSOR_ACCEL, fusion)
    allocator.subscribe(keys.SENSOR_ACCEL, clock)
    connected(node, controller)
    connected(node, allocator)
    pub = node.publisher(keys.SENSOR_ACCEL, control=False)
    for i, rows in enumerate((1, 4, 3)):
        pub.send(SampleBlock, first_index=16 * i, fs_hz=160.0, samples_per_rev=16,
                 angle_rad=0.0, samples=np.ones((rows, 16)))
    revs = [r.rev for item in received(controller, fusion, stop, 3)
            for r in fusion.revolutions_of(item)]
    assert revs == [2] and dict(fusion.rejects.counts) == {"channels": 2}
    blocks = [clock.decode(item, SampleBlock) for item in received(allocator, clock, stop, 3)]
    assert [b.channels for b in blocks if b is not None] == [1, 4, 3]
