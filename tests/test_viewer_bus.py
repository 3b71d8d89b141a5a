"""The read-only tools' :class:`~meshguard.common.transport.viewer.ViewerBus`: every behaviour
they rely on, run on the in-memory network and on a real zenoh router alike (the ``net``
fixture: services on :class:`Bus`\\ es, the tool on a viewer bus beside them)."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from meshguard.common.transport.bus import (
    Bus,
    HealthSource,
    Inbox,
    MemoryNetwork,
    QueryInbox,
    Received,
    Reply,
    ZenohBus,
)
from meshguard.common.transport.viewer import (
    Alive,
    MemoryViewerBus,
    ViewerBus,
    ZenohViewerBus,
    wait_alive,
)
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Alert, Health, Metrics, decode
from meshguard.services.notify import Notifier
from meshguard.services.rig_feed import RigFeed
from meshguard.services.rig_view import RigView
from tests.conftest import until

TIMEOUT_S = 10.0
HISTORY = f"{keys.MONITOR_ALERT_HISTORY}/**"


@dataclass
class Net:
    """Services' buses and tools' viewer buses on one network (memory, or one real router
    with each identity's access control); all closed at teardown."""

    kind: str
    endpoint: str
    creds: Path
    network: MemoryNetwork = field(default_factory=MemoryNetwork)
    made: list[Bus | ViewerBus] = field(default_factory=list)
    answerers: list[Answerer] = field(default_factory=list)

    def bus(self, service: str, rig: str = "rig1") -> Bus:
        bus: Bus = (self.network.bus(rig, service) if self.kind == "memory"
                    else ZenohBus(self.endpoint, rig, service, self.creds))
        self.made.append(bus)
        return bus

    def viewer(self, service: str) -> ViewerBus:
        viewer: ViewerBus = (MemoryViewerBus(self.network, service) if self.kind == "memory"
                             else ZenohViewerBus(self.endpoint, service, self.creds))
        self.made.append(viewer)
        return viewer

    def answering(self, bus: Bus, topic: str, replies: list[tuple[str, bytes]]) -> Answerer:
        """``bus`` answers every query on ``topic`` with ``replies`` (key, payload), on a
        thread of its own, until teardown."""
        answerer = Answerer(bus, topic, replies)
        self.answerers.append(answerer)
        return answerer

    def close(self) -> None:
        for answerer in self.answerers:
            answerer.stop()
        for made in reversed(self.made):
            made.close()


class Answerer:
    """A service's queryable answered by its own thread, as a service answers."""

    def __init__(self, bus: Bus, topic: str, replies: list[tuple[str, bytes]]) -> None:
        self.bus, self.replies = bus, replies
        self.queries = QueryInbox()
        self._stop = threading.Event()
        bus.queryable(topic, self.queries)
        self._thread = threading.Thread(target=self._serve, name=f"answer {topic}")
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            self.bus.wait(self._stop, TIMEOUT_S)
            for query in self.queries.drain():
                with query:
                    for key, payload in self.replies:
                        query.reply(key, payload)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=TIMEOUT_S)


@pytest.fixture(params=["memory", "zenoh"])
def net(request: pytest.FixtureRequest, creds: Path) -> Iterator[Net]:
    endpoint = request.getfixturevalue("router") if request.param == "zenoh" else ""
    made = Net(request.param, endpoint, creds)
    yield made
    made.close()


def live(viewer: ViewerBus, net: Net, service: str) -> None:
    """Declare ``viewer``'s presence as ``service`` of rig1 and wait until a service's bus
    sees it: from then on the router routes puts to the viewer's subscriptions."""
    viewer.declare_alive(HealthSource("rig1", service))
    probe = net.bus("monitor")
    until(lambda: any(s == service for s, _ in probe.alive(service)))


def test_a_viewer_hears_every_rig_and_serves_its_own_health(net: Net) -> None:
    viewer = net.viewer("dashboard")
    metrics, other = Inbox("dashboard"), Inbox("dashboard-tfd")
    viewer.subscribe(keys.topic("*", keys.MONITOR_METRICS), metrics)
    viewer.subscribe(keys.topic("*", keys.MONITOR_TFD), other)
    live(viewer, net, "dashboard")
    for rev, rig in enumerate(("rig1", "rig2")):
        net.bus("monitor", rig).publisher(keys.MONITOR_METRICS, control=False).send(
            Metrics, rev=rev, values={"rms_m_per_s2": 1.0})
    items: list[Received] = []
    until(lambda: items.extend(metrics.drain()) or len(items) == 2)
    got = [metrics.decode(item, Metrics) for item in items]
    assert sorted((m.rig, m.rev) for m in got if m is not None) == [("rig1", 0), ("rig2", 1)]
    assert not other.peek()
    [reply] = net.viewer("alerts").get(keys.health("rig1", "dashboard"))
    assert decode(reply.payload, Health, key=reply.key).service == "dashboard"


def test_every_reply_names_its_answerer_and_none_is_consolidated_away(net: Net) -> None:
    """Two sessions answer one key: the viewer gets both replies, each with its session's id
    (the judgement of a history needs them all: common/wire/history.py)."""
    key = keys.history_reply("rig1", 0)
    first, second = net.bus("monitor"), net.bus("monitor")
    net.answering(first, HISTORY, [(key, b"first")])
    net.answering(second, HISTORY, [(key, b"second")])
    viewer = net.viewer("alerts")
    selector = keys.topic("*", HISTORY)
    replies: list[Reply] = []

    def both_answer() -> bool:  # once the router has routed both queryables
        replies[:] = viewer.get(selector)
        return len(replies) == 2
    until(both_answer)
    assert sorted(r.payload for r in replies if r.ok) == [b"first", b"second"]
    repliers = {r.payload: r.replier for r in replies}
    assert repliers[b"first"] and repliers[b"second"] and len(set(repliers.values())) == 2
    done = threading.Event()
    asked: list[list[Reply]] = []
    viewer.query(selector, lambda got: (asked.append(got), done.set()), timeout=TIMEOUT_S)
    assert done.wait(TIMEOUT_S)
    assert len(asked) == 1 and sorted(asked[0], key=lambda r: r.payload) == sorted(
        replies, key=lambda r: r.payload)


def test_a_viewer_watches_tokens_come_and_go(net: Net) -> None:
    early = net.bus("controller")
    early.declare_alive()
    viewer = net.viewer("dashboard")
    until(lambda: viewer.alive(service="controller"))
    changes: list[tuple[Alive, bool]] = []
    viewer.watch_alive(keys.alive("*", "*"), lambda token, up: changes.append((token, up)),
                       history=True)
    until(lambda: changes)  # the token live before the watch began
    late = net.bus("allocator", "rig2")
    late.declare_alive()
    until(lambda: len(changes) == 2)
    late.close()
    until(lambda: len(changes) == 3)
    pid = os.getpid()
    assert changes == [(Alive("rig1", "controller", pid), True),
                       (Alive("rig2", "allocator", pid), True),
                       (Alive("rig2", "allocator", pid), False)]
    assert viewer.alive() == {Alive("rig1", "controller", pid)}
    assert wait_alive(viewer, {("rig1", "controller"), ("rig2", "allocator")},
                      timeout_s=0.3) == {("rig2", "allocator")}


def stored(rig: str, n: int, *, said: str) -> list[tuple[str, bytes]]:
    """``n`` alerts of ``rig`` as a history queryable replies them (key, payload)."""
    return [(keys.history_reply(rig, i), Alert(
        rig=rig, seq=i, id=f"{rig}:sensor_gap:{i}:raise:{said}", kind="sensor_gap",
        severity="warning", rev=i, message=said, evidence={}).encode()) for i in range(n)]


def test_a_feed_shows_a_history_conflict_instead_of_merging(net: Net) -> None:
    """A second session answers rig1's history with 200 forged alerts beside the monitor's 3:
    the feed merges none of them, and the view names the conflict; once the forger is gone,
    the history asked when the monitor comes up is merged and the conflict cleared."""
    monitor, forger = net.bus("monitor"), net.bus("monitor")
    net.answering(monitor, HISTORY, stored("rig1", 3, said="real"))
    forged = net.answering(forger, HISTORY, stored("rig1", 200, said="forged"))
    net.answering(net.bus("monitor", "rig2"), HISTORY, stored("rig2", 2, said="real"))
    viewer = net.viewer("dashboard")
    selector = keys.topic("*", HISTORY)
    until(lambda: len(viewer.get(selector)) == 205)  # every answerer routed
    repliers = {(a.rig, a.message): r.replier for r in viewer.get(selector)
                if (a := decode(r.payload, Alert))}
    feed = RigFeed(viewer, "dashboard", new_view=lambda rig: RigView(
        rig, teeth=16, gravity_m_per_s2=9.81))

    def pumped(what: Callable[[], object]) -> Callable[[], object]:
        return lambda: feed.pump(1.0) or what()
    until(pumped(lambda: "rig1" in feed.views and feed.views["rig1"].history_conflict
                 and "rig2" in feed.views and len(feed.views["rig2"].alerts.by_id) == 2))
    conflict = feed.views["rig1"].history_conflict
    assert conflict is not None
    assert repliers["rig1", "forged"] in conflict and repliers["rig1", "real"] in conflict
    assert repliers["rig2", "real"] not in conflict
    assert "200 replies" in conflict and "3 replies" in conflict
    assert feed.views["rig1"].alerts.by_id == {}  # neither side's replies merged
    assert feed.views["rig2"].history_conflict is None
    assert feed.replies.rejects.counts["history_conflict"] >= 1
    forged.stop()
    forger.close()
    until(lambda: len(viewer.get(keys.topic("rig1", HISTORY))) == 3)
    monitor.declare_alive()  # the monitor comes up: its history is asked again
    until(pumped(lambda: feed.views["rig1"].history_conflict is None))
    assert sorted(a.message for a in feed.views["rig1"].alerts.by_id.values()) == ["real"] * 3


class Posting(Notifier):
    """A notifier whose webhook takes every alert (kept in :attr:`posted`)."""

    def __init__(self, state: Path) -> None:
        super().__init__("http://127.0.0.1:9/", "info", state, {})
        self.posted: list[Alert] = []

    def post(self, alert: Alert, stop: threading.Event) -> bool:
        self.posted.append(alert)
        return True


def test_the_notifier_delivers_no_history_of_a_conflicting_rig(net: Net, tmp_path: Path) -> None:
    net.answering(net.bus("monitor"), HISTORY, stored("rig1", 3, said="real"))
    net.answering(net.bus("monitor"), HISTORY, stored("rig1", 200, said="forged"))
    net.answering(net.bus("monitor", "rig2"), HISTORY, stored("rig2", 2, said="real"))
    viewer = net.viewer("notify")
    until(lambda: len(viewer.get(keys.topic("*", HISTORY))) == 205)
    notifier = Posting(tmp_path / "notify.json")
    notifier.catch_up(viewer, "*", threading.Event())
    assert [(a.rig, a.rev) for a in notifier.posted] == [("rig2", 0), ("rig2", 1)]
