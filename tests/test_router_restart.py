"""``kill -9`` of the router under ``meshguard up`` (issue 7, item 4): ``up`` restarts it,
every service reconnects, a gap in the stream is a gap and not a fault (no false
``tooth_fault`` alarm on a healthy gear), and no stored alert is lost (the history before the
kill ⊆ the history after)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from pathlib import Path

import pytest
import zenoh

from meshguard.common.transport.credentials import client_config_for
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Alert, MessageError, SampleBlock, decode
from meshguard.services import procs
from meshguard.services.rig_feed import history_selector
from tests.conftest import gone, until
from tests.test_faults import RESTART_S, RIG, SERVICES, STARTUP_S, Up, run_cli, service_pid

REVS_AFTER = 100  # revolutions judged after the router's return (10 s at 600 RPM)


def history(endpoint: str) -> list[dict[str, object]]:
    """``meshguard alerts --history --json``: every stored alert of the rig."""
    proc = run_cli("alerts", "--history", "--json", "--router", endpoint, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]


def stored(session: zenoh.Session) -> list[Alert]:
    """The alert history as the viewer's plain ``get`` with zenoh's default options."""
    return [decode(r.ok.payload.to_bytes(), Alert, key=str(r.ok.key_expr))
            for r in session.get(history_selector(RIG), timeout=5.0) if r.ok is not None]


@pytest.mark.timeout(300)
def test_no_false_alarm_and_no_lost_alert_after_kill_9_of_the_router(tmp_path: Path,
                                                                      creds: Path) -> None:
    up = Up(tmp_path, "--speed", "1", "--control", "off")
    try:
        router_pid = up.wait_up({"router", *SERVICES})["router"]
        with zenoh.open(client_config_for(creds, "viewer", up.endpoint)) as session:
            live: list[Alert] = []
            blocks: list[tuple[float, int]] = []  # (arrival, rev)

            def on_alert(sample: zenoh.Sample) -> None:
                with contextlib.suppress(MessageError):
                    live.append(decode(sample.payload.to_bytes(), Alert))

            def on_block(sample: zenoh.Sample) -> None:
                blocks.append((time.monotonic(),
                               decode(sample.payload.to_bytes(), SampleBlock).rev))

            session.declare_subscriber(keys.topic(RIG, keys.MONITOR_ALERTS), on_alert)
            session.declare_subscriber(keys.topic(RIG, keys.SENSOR_ACCEL), on_block)
            # something in the history first: the controller killed → the allocator's
            # watchdog → the monitor's `watchdog` alert (and its clearing after the restart)
            controller = until(lambda: service_pid(session, "controller"), 30, "controller")
            os.kill(controller, signal.SIGKILL)
            until(lambda: any(a.kind == "watchdog" for a in stored(session)), 60,
                  "a watchdog alert stored")
            before = history(up.endpoint)
            assert before and {a.id for a in stored(session)} == {a["id"] for a in before}

            os.kill(router_pid, signal.SIGKILL)
            t_kill = time.monotonic()
            until(lambda: up.restarted("router"), RESTART_S, "router restarted by up")
            until(lambda: gone(router_pid), 5, "the killed router reaped")
            host, port = "127.0.0.1", int(up.endpoint.rsplit(":", 1)[1])
            until(lambda: procs.port_accepts(host, port), STARTUP_S, "the router back")
            t_back = time.monotonic()
            first = until(lambda: [r for t, r in list(blocks) if t > t_back], RESTART_S,
                          "sensor blocks again after the router's return")[0]
            until(lambda: {a.service for a in procs.alive(session, RIG, timeout_s=0.5)}
                  >= set(SERVICES), RESTART_S, "every service reconnected")
            until(lambda: max(r for _, r in blocks) >= first + REVS_AFTER, 60,
                  f"{REVS_AFTER} revolutions after the return")
            after = history(up.endpoint)
            print(f"router back {t_back - t_kill:.2f} s after kill -9; alerts before "
                  f"{[(a['kind'], a['rev']) for a in before]}, after "
                  f"{[(a['kind'], a['rev']) for a in after]}")
        assert up.proc.poll() is None
        after_by_id = {a["id"]: a for a in after}
        assert all(after_by_id.get(a["id"]) == a for a in before)  # before ⊆ after
        assert not [a for a in after if a["kind"] == "tooth_fault"]
        assert not [a for a in live if a.kind == "tooth_fault"]
    finally:
        up.close()
