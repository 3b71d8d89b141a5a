"""Read-only bus feed into :class:`meshguard.services.rig_view.RigView`\\ s: subscribe, query,
liveliness.

A :class:`RigFeed` publishes nothing (it reads through a
:class:`~meshguard.common.transport.viewer.ViewerBus`): it subscribes to the chosen topics of
every rig matched by its selector, to the rigs' liveliness tokens, and queries each rig's alert
history (when the rig is first seen and whenever a monitor comes up) and its ``sensor/info``
(whenever a sensor node comes up). The bus's callbacks only copy into bounded inboxes and
queues; :meth:`RigFeed.pump`, called from the consumer's own thread, decodes and applies.

A history is taken from one monitor only (issue 15): the replies to each history query are
judged whole (:func:`meshguard.common.wire.history.judge`), and a rig whose replies came from
more than one session gets none of them merged; its view names the conflict
(:attr:`RigView.history_conflict`) until a later history of that rig comes from one answerer.

It never falls behind the bus: alerts are always taken whole, everything else within a time
budget per pump, and what is left over is discarded and counted in :attr:`RigFeed.dropped`
(with what the inboxes overflowed).
"""

from __future__ import annotations

import itertools
import queue
import time
from collections.abc import Callable, Iterable
from functools import partial

from meshguard.common.transport.bus import HealthSource, Inbox, Received, Reply
from meshguard.common.transport.viewer import Alive, ViewerBus
from meshguard.common.wire import history, keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    Alert,
    AllocatorState,
    ControllerState,
    Message,
    Metrics,
    SampleBlock,
    SensorInfo,
    TfdFrame,
)
from meshguard.services.rig_view import RigView

TOPIC_TYPES: dict[str, tuple[type[Message], ...]] = {
    keys.SENSOR_ACCEL: (SampleBlock,),
    keys.ACTUATOR_DRIVE: (ActuatorDrive,),
    keys.CONTROL_STATE: (ControllerState, AllocatorState),
    keys.MONITOR_ALERTS: (Alert,),
    keys.MONITOR_METRICS: (Metrics,),
    keys.MONITOR_TFD: (TfdFrame,),
}
SENSOR_NODES = ("plant", "daq")
QUERY_TIMEOUT_S = 5.0


def history_selector(rig: str) -> str:
    """The alert-history query of ``rig`` (or ``*``); ``/**`` matches the queryable whether its
    replies come on its own key or on keys below it."""
    return f"{keys.topic(rig, keys.MONITOR_ALERT_HISTORY)}/**"


class RigFeed:
    """Feeds a :class:`RigView` per rig from ``bus`` (see the module docstring)."""

    stream_limit = 1 << 16  # stream items looked at per pump (the rest wait for the next)

    def __init__(self, bus: ViewerBus, service: str, *, rig: str = "*",
                 topics: Iterable[str] = tuple(TOPIC_TYPES),
                 new_view: Callable[[str], RigView], maxsize: int = 4096) -> None:
        self.bus = bus
        self.rig = keys.check_rig(rig)
        self.new_view = new_view
        self.views: dict[str, RigView] = {}
        self.alerts = Inbox(f"{service}-alerts", maxsize)
        self.replies = Inbox(f"{service}-replies", maxsize)
        self.stream = Inbox(service, maxsize)
        self._alive: queue.Queue[tuple[Alive, bool]] = queue.Queue(maxsize)
        # finished queries: (a history query?, its replies)
        self._answers: queue.Queue[tuple[bool, list[Reply]]] = queue.Queue(maxsize)
        self.dropped = 0  # messages discarded by the time budget
        self.on_alert: Callable[[Alert, bool], None] | None = None  # (alert, live) per new id
        for topic in topics:
            bus.subscribe(keys.topic(self.rig, topic),
                          self.alerts if topic == keys.MONITOR_ALERTS else self.stream)
        bus.watch_alive(keys.alive(self.rig, "*"), self._on_token, history=True)
        self._ask_history(self.rig)

    # -- the bus's callbacks (copy only) ----------------------------------------------------
    def _on_token(self, token: Alive, present: bool) -> None:
        try:
            self._alive.put_nowait((token, present))
        except queue.Full:
            self.stream.overflow += 1

    def _on_replies(self, of_history: bool, replies: list[Reply]) -> None:
        try:
            self._answers.put_nowait((of_history, replies))
        except queue.Full:
            self.replies.overflow += len(replies)

    def _ask_history(self, rig: str) -> None:
        self.bus.query(history_selector(rig), partial(self._on_replies, True),
                       timeout=QUERY_TIMEOUT_S)

    def _ask_info(self, rig: str) -> None:
        self.bus.query(keys.topic(rig, keys.SENSOR_INFO), partial(self._on_replies, False),
                       timeout=QUERY_TIMEOUT_S)

    # -- the consumer's thread --------------------------------------------------------------
    @property
    def inboxes(self) -> tuple[Inbox, Inbox, Inbox]:
        """The alert, reply and stream inboxes (their rejects and gaps: the health's)."""
        return self.alerts, self.replies, self.stream

    def health_source(self, rig: str, service: str) -> HealthSource:
        """The health of a service that reads through this feed (``dropped``: messages
        discarded by the time budget)."""
        return HealthSource(rig, service, inboxes=list(self.inboxes),
                            hooks=[lambda: {"dropped": self.dropped}])

    @property
    def overflow(self) -> int:
        return self.alerts.overflow + self.replies.overflow + self.stream.overflow

    @property
    def lost(self) -> int:
        """Messages lost: overflowed, discarded by the budget, or missing by ``seq``."""
        return (self.overflow + self.dropped + self.alerts.seq.gaps + self.stream.seq.gaps)

    @property
    def rejected(self) -> int:
        return sum(i.rejects.total for i in (self.alerts, self.replies, self.stream))

    def view(self, rig: str) -> RigView:
        """The view of ``rig``, created (and its history queried) on first sight."""
        found = self.views.get(rig)
        if found is None:
            found = self.views[rig] = self.new_view(rig)
            self._ask_history(rig)
        return found

    def pump(self, budget_s: float) -> None:
        """Apply what arrived: liveliness and alerts whole, the rest within ``budget_s``."""
        deadline = time.monotonic() + budget_s
        while True:
            try:
                token, present = self._alive.get_nowait()
            except queue.Empty:
                break
            self._token(token, present)
        while True:
            try:
                of_history, replies = self._answers.get_nowait()
            except queue.Empty:
                break
            ok = [reply for reply in replies if reply.ok]
            for reply in self._one_monitor(ok) if of_history else ok:
                msg = self._decode_reply(Received(reply.key, reply.payload))
                if msg is not None:
                    self._apply(reply.key, msg, live=False)
        for item in self.alerts.drain():
            msg = self.alerts.decode(item, Alert)
            if msg is not None:
                self._apply(item.key, msg, live=True)
        for item in itertools.islice(self.stream.drain(), self.stream_limit):
            if time.monotonic() > deadline:
                self.dropped += 1
                continue
            msg = self.stream.decode_one_of(item, self._types(item.key))
            if msg is not None:
                self._apply(item.key, msg, live=True)

    def _one_monitor(self, replies: list[Reply]) -> list[Reply]:
        """The replies of the rigs one session answered for; each conflict is counted (reason
        ``history_conflict``, logged) and named in its rig's view."""
        judged = history.judge(replies)
        for conflict in judged.conflicts:
            text = conflict.describe()
            self.replies.rejects.add("history_conflict", text)
            if conflict.rig:
                self.view(conflict.rig).history_conflict = text
        for rig in judged.replies:
            if rig in self.views:
                self.views[rig].history_conflict = None
        return judged.kept()

    def _decode_reply(self, item: Received) -> Message | None:
        # replies carry the stored messages' own seq: no sequence check across them
        cls = SensorInfo if item.key.endswith(keys.SENSOR_INFO) else Alert
        return self.replies.decode(item, cls, check_seq=False)

    def _types(self, key: str) -> tuple[type[Message], ...]:
        try:
            _, topic = keys.parse(key)
        except ValueError:
            return ()
        return TOPIC_TYPES.get(topic, ())

    def _apply(self, key: str, msg: Message, *, live: bool) -> None:
        try:
            rig, _ = keys.parse(key)
        except ValueError:
            rig = ""
        inbox = self.stream if live else self.replies
        if rig != msg.rig:
            inbox.rejects.add("rig", f"{key}: body rig {msg.rig!r} is not the key's")
            return
        view = self.view(rig)
        if isinstance(msg, Alert):
            if view.alerts.add(msg) and self.on_alert is not None:
                self.on_alert(msg, live)
            return
        view.apply(msg)

    def _token(self, token: Alive, present: bool) -> None:
        self.view(token.rig).alive(token.service, token.pid, present)
        if present and token.service == "monitor":
            self._ask_history(token.rig)
        if present and token.service in SENSOR_NODES:
            self._ask_info(token.rig)
