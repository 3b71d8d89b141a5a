"""Key expressions: everything lives under ``meshguard/<rig>/`` (ARCHITECTURE.md).

``rig`` is ``[a-z0-9-]+``, or ``*`` in a subscription to match every rig.
"""

from __future__ import annotations

import re

ROOT = "meshguard"
_RIG = re.compile(r"\*|[a-z0-9-]{1,32}")

SENSOR_ACCEL = "sensor/accel"
SENSOR_INFO = "sensor/info"
ACTUATOR_DRIVE = "actuator/drive"
CONTROL_COMMAND = "control/command"
CONTROL_STATE = "control/state"
MONITOR_ALERTS = "monitor/alerts"
MONITOR_ALERT_HISTORY = "monitor/alerts/history"  # queryable .../history/**, replies below it
MONITOR_TFD = "monitor/tfd"
MONITOR_METRICS = "monitor/metrics"
HEALTH = "health"  # queryable health/<service>: every service's own (messages.Health)


def check_rig(rig: str) -> str:
    """Return ``rig`` if it is a valid rig id (or ``*``); raise ValueError naming it otherwise."""
    if not _RIG.fullmatch(rig):
        raise ValueError(f"rig id {rig!r} must match [a-z0-9-]{{1,32}} (or '*' to match all)")
    return rig


def topic(rig: str, name: str) -> str:
    """``meshguard/<rig>/<name>``, e.g. ``topic("rig1", SENSOR_ACCEL)``."""
    return f"{ROOT}/{check_rig(rig)}/{name}"


def history_reply(rig: str, index: int) -> str:
    """``meshguard/<rig>/monitor/alerts/history/<index>``: the key of the ``index``-th reply
    to a history query (distinct keys, so zenoh's default consolidation keeps every reply)."""
    return f"{topic(rig, MONITOR_ALERT_HISTORY)}/{index}"


def alive(rig: str, service: str = "*", pid: int | None = None) -> str:
    """Liveliness key ``meshguard/<rig>/alive/<service>/<pid>``; without ``pid`` the selector
    ``.../alive/<service>/*`` (``service="*"``: every service of the rig)."""
    return f"{ROOT}/{check_rig(rig)}/alive/{service}/{'*' if pid is None else pid}"


def health(rig: str, service: str = "*") -> str:
    """``meshguard/<rig>/health/<service>``: the key ``service`` answers its health query on
    (``service="*"``: the selector of every service of the rig)."""
    return f"{topic(rig, HEALTH)}/{service}"


def parse_alive(key: str) -> tuple[str, str, int]:
    """``meshguard/<rig>/alive/<service>/<pid>`` → ``(rig, service, pid)``."""
    rig, rest = parse(key)
    parts = rest.split("/")
    if len(parts) != 3 or parts[0] != "alive" or not parts[2].isdigit():
        raise ValueError(f"{key!r} is not a liveliness key (meshguard/<rig>/alive/<svc>/<pid>)")
    return rig, parts[1], int(parts[2])


def parse(key: str) -> tuple[str, str]:
    """Split ``meshguard/<rig>/<rest>`` into ``(rig, rest)``; ValueError if not ours."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != ROOT:
        raise ValueError(f"{key!r} is not a MeshGuard key (meshguard/<rig>/...)")
    return parts[1], parts[2]
