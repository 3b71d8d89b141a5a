"""``meshguard notify``: POST each alert as JSON to a webhook, in order, once.

On start it catches up from the monitors' stored history (the ``monitor/alerts/history``
queryable), then follows ``monitor/alerts`` live; when a monitor comes up again it catches up
once more. Which alerts go out and in what order is ``meshguard.common.monitoring.delivery``'s:
after each alert dealt with, the rig's mark (the alert's raising time and id) is written to the
state file (atomically), so a restarted notifier — even after ``kill -9`` — delivers nothing twice
and skips nothing. A failed POST (network error, timeout, HTTP 5xx, 408, 429) is retried with
exponential back-off, holding back the alerts behind it; another HTTP error is logged and the
alert passed over. Each POST carries the header ``Idempotency-Key: <alert id>``.

It publishes nothing on the bus (subscribe, query, liveliness only).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import queue
import threading
import urllib.error
import urllib.request
from pathlib import Path

from meshguard.common.config import ConfigError
from meshguard.common.monitoring import delivery
from meshguard.common.monitoring.delivery import Mark
from meshguard.common.transport.bus import HealthSource, Inbox
from meshguard.common.transport.viewer import Alive, ViewerBus, ZenohViewerBus
from meshguard.common.wire import history, keys
from meshguard.common.wire.messages import Alert, MessageError, decode
from meshguard.services.options import (
    absolute,
    add_deployment_options,
    config_and_rig_selector,
    credentials_dir,
    state_dir,
)
from meshguard.services.rig_feed import history_selector

log = logging.getLogger("meshguard.notify")
RETRY_STATUS = {408, 429}
POST_TIMEOUT_S = 10.0
HISTORY_TIMEOUT_S = 10.0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``notify`` to the ``meshguard`` command line."""
    p = sub.add_parser(
        "notify", help="POST each alert as JSON to a webhook (in order, once)",
        description="Deliver MeshGuard alerts to a webhook: catch up from the stored history, "
                    "then follow live alerts; each alert is POSTed once, in order, as a JSON "
                    "object, retried with back-off while the webhook fails. Remembers the last "
                    "alert delivered in --state across restarts.")
    p.add_argument("--url", required=True, help="webhook URL (http:// or https://)")
    p.add_argument("--severity", choices=("info", "warning", "alarm"), default="alarm",
                   help="minimum severity to send (alarm); clearings are always sent")
    p.add_argument("--state", metavar="FILE",
                   help="where the last delivered alert is remembered (default: "
                        "<state-dir>/notify-<hash of the URL>.json)")
    add_deployment_options(p, rig_help="rig id, or '*' for every rig (default '*')")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """The ``notify`` command: parse, then deliver until SIGINT/SIGTERM."""
    from meshguard.services.runtime import graceful_stop, setup_logging

    if not args.url.startswith(("http://", "https://")):
        raise ConfigError(f"--url {args.url!r}: must start with http:// or https://")
    cfg, rig = config_and_rig_selector(args, default="*")
    state = absolute(args.state) if args.state else state_dir(args) / (
        f"notify-{hashlib.sha256(args.url.encode()).hexdigest()[:12]}.json")
    try:
        marks = delivery.load_marks(state.read_text()) if state.exists() else {}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--state {state}: {exc}") from None
    setup_logging("notify")
    notifier = Notifier(args.url, args.severity, state, marks)
    with graceful_stop() as stop:
        return notifier.run(cfg.bus.router_endpoint, rig, stop, home_rig=cfg.rig,
                            credentials=credentials_dir(args))


class Notifier:
    """Delivers alerts past each rig's mark and keeps the marks in ``state``."""

    def __init__(self, url: str, severity: str, state: Path, marks: dict[str, Mark]) -> None:
        self.url, self.severity, self.state = url, severity, state
        self.marks = marks
        self.delivered = 0
        self.failed = 0  # alerts the webhook refused for good (HTTP 4xx)

    def run(self, endpoint: str, rig: str, stop: threading.Event, *, home_rig: str,
            credentials: Path) -> int:
        """Deliver alerts of ``rig`` (or ``*``) until ``stop``; the liveliness token goes
        under ``rig``, or ``home_rig`` (the config's) when watching every rig."""
        inbox = Inbox("notify")
        monitors: queue.Queue[str] = queue.Queue()  # rigs whose monitor came up

        def on_token(token: Alive, present: bool) -> None:
            if present:
                monitors.put(token.rig)

        with ZenohViewerBus(endpoint, "notify", credentials, stop=stop) as bus:
            bus.subscribe(keys.topic(rig, keys.MONITOR_ALERTS), inbox)
            bus.watch_alive(keys.alive(rig, "monitor"), on_token, history=False)
            own_rig = home_rig if rig == "*" else rig
            bus.declare_alive(HealthSource(own_rig, "notify", inboxes=[inbox],
                                           hooks=[lambda: {"delivered": self.delivered,
                                                           "refused": self.failed}]))
            log.info("notify: %s alerts of rig %s to %s (state %s)", self.severity, rig,
                     self.url, self.state)
            self.catch_up(bus, rig, stop)
            while not stop.is_set():
                try:
                    monitor_rig = monitors.get_nowait()
                except queue.Empty:
                    pass
                else:
                    self.catch_up(bus, monitor_rig, stop)
                item = inbox.get(timeout=0.1)
                alert = None if item is None else inbox.decode(item, Alert)
                if alert is not None:
                    self.deal(alert, stop)
        log.info("notify stopped: %d delivered, %d refused by the webhook", self.delivered,
                 self.failed)
        return 0

    def catch_up(self, bus: ViewerBus, rig: str, stop: threading.Event) -> None:
        """Deliver the stored alerts of ``rig`` (or ``*``) past the marks; a rig whose
        history came from more than one session delivers none of it (logged)."""
        judged = history.judge([r for r in bus.get(history_selector(rig),
                                                   timeout=HISTORY_TIMEOUT_S) if r.ok])
        for conflict in judged.conflicts:
            log.error("%s", conflict.describe())
        stored = []
        for reply in judged.kept():
            try:
                stored.append(decode(reply.payload, Alert))
            except MessageError as exc:
                log.warning("bad history reply: %s", exc)
        for alert in delivery.in_order(stored):
            if stop.is_set():
                return
            self.deal(alert, stop)

    def deal(self, alert: Alert, stop: threading.Event) -> None:
        """Deliver ``alert`` if it is past its rig's mark and wanted; then move the mark."""
        if not delivery.is_new(alert, self.marks.get(alert.rig)):
            return
        if delivery.wanted(alert, self.severity) and not self.post(alert, stop):
            return  # stopped while retrying: the mark stays, it goes out next time
        self.marks[alert.rig] = delivery.mark(alert)
        tmp = self.state.with_suffix(".tmp")
        self.state.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w") as f:
            f.write(delivery.dump_marks(self.marks))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.state)

    def post(self, alert: Alert, stop: threading.Event) -> bool:
        """POST until the webhook takes it (True) or refuses it for good (True, counted);
        False if stopped first."""
        body = json.dumps(delivery.payload(alert)).encode()
        attempt = 0
        while not stop.is_set():
            request = urllib.request.Request(self.url, data=body, method="POST", headers={
                "Content-Type": "application/json", "Idempotency-Key": alert.id})
            try:
                with urllib.request.urlopen(request, timeout=POST_TIMEOUT_S):
                    pass
                self.delivered += 1
                log.info("delivered %s", alert.id)
                return True
            except urllib.error.HTTPError as exc:
                if exc.code < 500 and exc.code not in RETRY_STATUS:
                    self.failed += 1
                    log.error("webhook refused %s: HTTP %d %s", alert.id, exc.code, exc.reason)
                    return True
                reason = f"HTTP {exc.code}"
            except (urllib.error.URLError, OSError) as exc:
                reason = str(getattr(exc, "reason", exc))
            attempt += 1
            wait = delivery.backoff_s(attempt)
            log.warning("webhook failed for %s (%s); retry %d in %g s", alert.id, reason,
                        attempt, wait)
            stop.wait(wait)
        return False
