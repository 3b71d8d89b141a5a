"""``meshguard alerts``: follow live fault alerts, or print the monitor's stored history.

``--history`` exits 0 (printed, or no stored alerts), 1 (the monitor refused the query, or no
monitor of the rig runs), or :data:`CONFLICT` = 3: more than one session answered a rig's
history, so none of that rig's replies is printed and a line on stderr names the answerers
(common/wire/history.py).
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
from pathlib import Path
from typing import TextIO

from meshguard.common.transport.bus import Inbox
from meshguard.common.transport.connect import WAIT_S
from meshguard.common.transport.viewer import ViewerBus, ZenohViewerBus
from meshguard.common.wire import history as answers
from meshguard.common.wire import keys
from meshguard.common.wire.messages import SEVERITY_RANK, Alert, Health, MessageError, decode
from meshguard.services.echo import to_json

CONFLICT = 3  # exit status of --history: more than one session answered a rig's history


def line(alert: Alert, as_json: bool) -> str:
    if as_json:
        return json.dumps(to_json(alert))
    where = "" if alert.angle_deg is None else f" at {alert.angle_deg:.0f}°"
    state = "cleared" if alert.cleared else alert.severity.upper()
    return f"[{alert.rig} rev {alert.rev}] {state} {alert.kind}{where}: {alert.message}"


def follow(endpoint: str, rig: str, *, severity: str, as_json: bool, stop: threading.Event,
           credentials: Path, out: TextIO = sys.stdout) -> int:
    """Print live alerts of ``rig`` (or ``*``) at or above ``severity`` until stopped (the
    viewer identity of ``credentials``; waits ``WAIT_S`` for the router)."""
    inbox = Inbox("alerts")
    with ZenohViewerBus(endpoint, "alerts", credentials, timeout_s=WAIT_S, stop=stop) as bus:
        bus.subscribe(keys.topic(rig, keys.MONITOR_ALERTS), inbox)
        while not stop.is_set():
            item = inbox.get(timeout=0.1)
            if item is None:
                continue
            alert = inbox.decode(item, Alert)
            if alert is not None and (alert.cleared or SEVERITY_RANK[alert.severity]
                                      >= SEVERITY_RANK[severity]):
                out.write(line(alert, as_json) + "\n")
                out.flush()
    return 0


def history(endpoint: str, rig: str, *, from_rev: int | None, to_rev: int | None,
            severity: str, as_json: bool, timeout: float, credentials: Path,
            out: TextIO = sys.stdout) -> int:
    """Print the stored alerts (one reply per alert, each on its own key below
    ``monitor/alerts/history/``), each rig's from one monitor only.

    Exit code 1 if the monitor refused the query or no monitor of the rig is alive: with a
    live monitor, no reply means no stored alerts. :data:`CONFLICT` (3) when more than one
    session answered a rig's history (a second monitor, or a forger with the monitor's
    credentials): one line on stderr per such rig names its answerers (with the service and
    pid their health query gives, where one answers) and none of its replies is printed; the
    other rigs' alerts are."""
    params = ";".join(f"{k}={v}" for k, v in (("from_rev", from_rev), ("to_rev", to_rev),
                                              ("severity", severity)) if v is not None)
    selector = f"{keys.topic(rig, keys.MONITOR_ALERT_HISTORY)}/**?{params}"
    with ZenohViewerBus(endpoint, "alerts", credentials, timeout_s=timeout) as bus:
        replies = bus.get(selector, timeout=timeout)
        judged = answers.judge([reply for reply in replies if reply.ok])
        names = _answerers(bus, {c.rig for c in judged.conflicts}, timeout)
        monitor_alive = bool(judged.replies or judged.conflicts) or bool(
            bus.alive(rig, service="monitor", timeout_s=timeout))
    refused = False
    for reply in replies:
        if not reply.ok:
            text = reply.payload.decode(errors="replace") or "no reply"
            print(f"meshguard alerts: {text}", file=sys.stderr)
            refused = True
    for conflict in judged.conflicts:
        print(f"meshguard alerts: {conflict.describe(names)}", file=sys.stderr)
    if refused:
        return CONFLICT if judged.conflicts else 1
    if not monitor_alive:
        print(f"meshguard alerts: no monitor of rig {rig!r} is running (nothing answered)",
              file=sys.stderr)
        return 1
    alerts = []
    for reply in judged.kept():
        try:
            alerts.append(decode(reply.payload, Alert, key=reply.key))
        except MessageError as exc:
            print(f"meshguard alerts: bad reply: {exc}", file=sys.stderr)
    if not alerts and not judged.conflicts:
        print(f"meshguard alerts: no stored alerts for rig {rig!r}", file=sys.stderr)
    for alert in sorted(alerts, key=lambda a: (a.rig, a.rev, a.t_ns)):
        out.write(line(alert, as_json) + "\n")
    return CONFLICT if judged.conflicts else 0


def _answerers(bus: ViewerBus, rigs: set[str], timeout: float) -> dict[str, str]:
    """What the health query of each rig's services says of the sessions (replier id →
    ``"monitor pid 4242"``): the names a conflict line gives its answerers."""
    names = {}
    for rig in sorted(r for r in rigs if r):
        for reply in bus.get(keys.health(rig), timeout=timeout):
            if reply.ok:
                with contextlib.suppress(MessageError):
                    h = decode(reply.payload, Health, key=reply.key)
                    names[reply.replier] = f"{h.service} pid {h.pid}"
    return names
