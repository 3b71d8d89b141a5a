"""The health query every service answers (``meshguard/<rig>/health/<service>``,
common/wire/health.py, ``Bus.declare_alive``) and what ``meshguard status`` makes of it."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import msgpack
import numpy as np
import pytest

from meshguard.common.transport.bus import (
    HealthSource,
    Inbox,
    Received,
    SampleInbox,
    StreamInbox,
)
from meshguard.common.transport.viewer import ZenohViewerBus
from meshguard.common.wire import health, keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    ControlCommand,
    Health,
    InvalidValue,
    SampleBlock,
    decode,
)
from meshguard.services import up
from tests.conftest import BusFactory, SessionAs, Spawn, wait_alive

RIG = "rig1"


def test_counters_name_publishers_rejects_and_hooks() -> None:
    boxes = [health.InboxCounts({"malformed": 2, "stale": 1}, gaps=3, overflow=0),
             health.InboxCounts({"malformed": 1}, gaps=0, overflow=4, stream_restarts=1,
                                incomplete_revs=2)]
    assert health.counters({"actuator/drive": 7}, boxes, [{"late_drives": 5}]) == {
        "published/actuator/drive": 7, "rejected/malformed": 3, "rejected/stale": 1,
        "gaps": 3, "overflow": 4, "stream_restarts": 1, "incomplete_revs": 2,
        "late_drives": 5}


def test_last_error_handler_is_one_per_process_and_keeps_the_last_warning() -> None:
    handler = health.last_error_handler()
    assert health.last_error_handler() is handler
    logging.getLogger("meshguard.test").info("not an error")
    logging.getLogger("meshguard.test").warning("disk %s", "x" * 600)
    assert handler.last is not None
    assert handler.last[1].startswith("WARNING disk xxx") and len(handler.last[1]) == 512


def _health(**changes: object) -> Health:
    fields: dict = {"rig": RIG, "seq": 0, "service": "allocator", "pid": 1234,
                    "uptime_s": 75.0, "counters": {"rejected/value": 2.0, "gaps": 1.0},
                    "last_error": "rejected (value): x", "last_error_t_ns": 1_000_000_000}
    fields.update(changes)
    return Health(**fields)


@pytest.mark.parametrize("changes", [
    {"pid": 0}, {"uptime_s": -1.0}, {"uptime_s": float("nan")},
    {"counters": {"gaps": 1.5}}, {"counters": {"gaps": -1.0}}, {"counters": {"gaps": 2.0**63}},
    {"counters": {"Gaps": 1.0}}, {"counters": {"": 1.0}}, {"counters": {"x" * 65: 1.0}},
    {"counters": {f"c{i}": 1.0 for i in range(129)}}, {"service": "Plant"},
    {"last_error": "x" * 513}, {"last_error_t_ns": -1}])
def test_health_fields_are_range_checked(changes: dict) -> None:
    with pytest.raises(InvalidValue):
        _health(**changes).encode()


def test_health_counters_travel_as_ints() -> None:
    data = _health(last_error=None, last_error_t_ns=None).encode()
    assert msgpack.unpackb(data)["counters"] == {"rejected/value": 2, "gaps": 1}
    assert decode(data, Health).counters == {"rejected/value": 2.0, "gaps": 1.0}


def test_status_table_has_one_line_per_service() -> None:
    now = 31_000_000_000
    rows = [{"rig": RIG, "service": "allocator", "pid": 1234,
             "health": {**_health().__dict__}},
            {"rig": RIG, "service": "plant", "pid": 99, "health": None}]
    lines = health.table(rows, now)
    assert len(lines) == 3
    assert lines[1].split()[:6] == ["rig1", "allocator", "1234", "1m15s", "2", "1"]
    assert lines[1].endswith("30s ago: rejected (value): x")
    assert lines[2].endswith("(alive, but no health reply)")


def test_status_says_when_the_monitors_alert_store_fails() -> None:
    now = 31_000_000_000
    failing = {**_health().__dict__, "counters": {"store_failed": 1, "store_pending": 3}}
    rows = [{"rig": RIG, "service": "monitor", "pid": 5, "health": failing},
            {"rig": RIG, "service": "allocator", "pid": 6, "health": {**_health().__dict__}}]
    lines = health.table(rows, now)
    assert "STORE FAILED: 30s ago: rejected (value): x" in lines[1]
    assert "STORE FAILED" not in lines[2]
    assert health.summary(failing, now)["store_failed"] is True


def _ask(bus_factory: BusFactory, service: str) -> Health:
    asker = bus_factory("viewer")
    replies = [r for r in asker.get(f"{keys.HEALTH}/{service}", timeout=5.0) if r.ok]
    assert len(replies) == 1, replies
    return decode(replies[0].payload, Health, key=replies[0].key)


def test_a_bus_answers_its_health_with_its_counters(make_bus: BusFactory) -> None:
    """A service's bus (memory and zenoh): its publishers' counts, its inboxes' rejects by
    reason, gaps and stream restarts, a hook's counter and the last reject — answered on the
    health thread while the service's own thread does nothing."""
    bus = make_bus("allocator")
    commands, clock = Inbox("allocator"), SampleInbox("allocator", 512)
    bus.subscribe(keys.CONTROL_COMMAND, commands)
    bus.subscribe(keys.SENSOR_ACCEL, clock)
    pub = bus.publisher(keys.ACTUATOR_DRIVE, control=True)
    bus.add_counters(lambda: {"watchdog_drives": 4})
    bus.declare_alive()
    for rev in range(3):
        pub.send(ActuatorDrive, rev=rev, forces=np.zeros((3, 512)), command_seq=-1)
    key = keys.topic(RIG, keys.CONTROL_COMMAND)
    assert commands.decode(Received(key, b"\xc1"), ControlCommand) is None
    assert commands.decode(Received(key, msgpack.packb({"type": "x"})), ControlCommand) is None
    for epoch in (5, 6):  # two sensor streams: one restart
        block = SampleBlock(rig=RIG, epoch=epoch, seq=0, first_index=0, fs_hz=5120.0,
                            samples_per_rev=512, angle_rad=0.0, samples=np.zeros((3, 64)))
        clock.revolutions_of(Received(keys.topic(RIG, keys.SENSOR_ACCEL), block.encode()))
    h = _ask(make_bus, "allocator")
    assert (h.service, h.pid, h.rig) == ("allocator", os.getpid(), RIG)
    assert h.uptime_s >= 0.0
    c = h.counters
    assert c["published/actuator/drive"] == 3 and c["watchdog_drives"] == 4
    assert c["rejected/malformed"] == 1 and c["rejected/schema"] == 1
    assert c["stream_restarts"] == 1 and c["gaps"] == 0 and c["overflow"] == 0
    assert h.last_error is not None and "expected 'control_command'" in h.last_error
    assert h.last_error_t_ns is not None
    assert _ask(make_bus, "allocator").seq == h.seq + 1



def test_an_inbox_on_two_topics_is_counted_once(make_bus: BusFactory) -> None:
    """One inbox may take several topics (say, commands and the sensor stream, to read them
    in the order they came): its rejects and restarts are counted once, not once a topic."""
    bus = make_bus("allocator")
    inbox = StreamInbox("allocator", 512)
    bus.subscribe(keys.CONTROL_COMMAND, inbox)
    bus.subscribe(keys.SENSOR_ACCEL, inbox)
    bus.declare_alive()
    assert inbox.decode(Received(keys.topic(RIG, keys.CONTROL_COMMAND), b"\xc1"),
                        ControlCommand) is None
    for epoch in (5, 6):
        block = SampleBlock(rig=RIG, epoch=epoch, seq=0, first_index=0, fs_hz=5120.0,
                            samples_per_rev=512, angle_rad=0.0, samples=np.zeros((3, 64)))
        inbox.read(Received(keys.topic(RIG, keys.SENSOR_ACCEL), block.encode()))
    c = _ask(make_bus, "allocator").counters
    assert c["rejected/malformed"] == 1 and c["stream_restarts"] == 1

def test_a_query_does_not_wait_for_the_service_loop(make_bus: BusFactory) -> None:
    """The health thread answers while the service's thread is blocked (here: never runs)."""
    bus = make_bus("plant")
    bus.subscribe(keys.ACTUATOR_DRIVE, Inbox("plant"))
    bus.declare_alive()
    assert _ask(make_bus, "plant").service == "plant"


def test_status_shows_health_and_a_silent_service(session_as: SessionAs, router: str,
                                                  creds: object) -> None:
    """``up.status``: per live token its health, None for a token without a health reply."""
    from meshguard.common.transport.bus import ZenohBus
    with ZenohBus(router, RIG, "monitor", creds) as bus:  # type: ignore[arg-type]
        bus.subscribe(keys.CONTROL_STATE, Inbox("monitor"))
        bus.declare_alive()
        silent = session_as("controller")
        token = silent.liveliness().declare_token(keys.alive(RIG, "controller", 4242))
        viewer = session_as("viewer")
        wait_alive(viewer, RIG, "monitor", timeout=10)
        wait_alive(viewer, RIG, "controller", timeout=10)
        rows = up.status(router, RIG, timeout_s=2.0, credentials=creds)  # type: ignore[arg-type]
        token.undeclare()
    by = {r["service"]: r for r in rows}
    assert by["controller"]["pid"] == 4242 and by["controller"]["health"] is None
    assert by["monitor"]["pid"] == os.getpid()
    assert by["monitor"]["health"]["counters"]["gaps"] == 0
    json.dumps(rows)  # --json prints them as they are


def test_cli_status_prints_the_table_and_json(router: str, spawn: Spawn,
                                              session_as: SessionAs) -> None:
    """Real processes: ``meshguard status`` lists the allocator with its uptime and counters;
    ``--json`` carries its whole health."""
    spawn("run", "allocator", "--router", router)
    wait_alive(session_as("viewer"), RIG, "allocator")
    table = spawn("status", "--router", router)
    out, _ = table.communicate(timeout=60)
    assert table.returncode == 0
    lines = out.splitlines()
    assert lines[0].split()[:6] == ["rig", "service", "pid", "uptime", "rejected", "gaps"]
    row = next(line for line in lines if " allocator " in line).split()
    assert row[0] == RIG and row[4:6] == ["0", "0"]
    as_json = spawn("status", "--router", router, "--json")
    out, _ = as_json.communicate(timeout=60)
    (found,) = [r for r in json.loads(out) if r["service"] == "allocator"]
    assert found["health"]["service"] == "allocator"
    assert found["health"]["counters"]["published/actuator/drive"] == 0


def test_a_read_only_tool_serves_its_health(session_as: SessionAs, router: str,
                                           creds: Path) -> None:
    """The read-only services (dashboard, exporter, notify) hold a viewer bus, not a service
    bus: they serve a :class:`HealthSource` of their inboxes with its ``declare_alive``; the
    viewer identity may answer on their keys (deploy/router.json5)."""
    inbox = Inbox("notify")
    inbox.decode(Received(keys.topic(RIG, keys.MONITOR_ALERTS), b"\x00"), ControlCommand)
    source = HealthSource(RIG, "notify", inboxes=[inbox], hooks=[lambda: {"delivered": 2}])
    with ZenohViewerBus(router, "notify", creds) as bus:
        bus.declare_alive(source)
        replies = list(session_as("viewer").get(keys.health(RIG, "notify"), timeout=5.0))
    assert len(replies) == 1 and replies[0].ok is not None, replies
    h = decode(replies[0].ok.payload.to_bytes(), Health, key=str(replies[0].ok.key_expr))
    assert h.counters["rejected/malformed"] == 1 and h.counters["delivered"] == 2
