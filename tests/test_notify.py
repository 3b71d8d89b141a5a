"""Webhook alerting: which alerts go out and in what order (pure), and a real notifier process
that delivers every alert exactly once, in order, across a ``kill -9`` and restart."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import zenoh

from meshguard.common.monitoring import delivery
from meshguard.common.monitoring.delivery import Mark
from meshguard.common.wire.messages import Alert, decode
from meshguard.services.rig_feed import history_selector
from tests.conftest import ROOT, Spawn, wait_alive
from tests.test_monitor_process import start


def alert(id_: str, t_ns: int, *, severity: str = "alarm", cleared: bool = False) -> Alert:
    return Alert(rig="rig1", seq=0, t_ns=t_ns, id=id_, kind="tooth_fault", severity=severity,
                 rev=t_ns, message="m", evidence={}, angle_span_deg=(180.0, 200.0),
                 cleared=cleared)


def test_order_marks_and_filters() -> None:
    a, b, c = alert("a", 10), alert("b", 20, severity="warning"), alert("c", 20)
    assert [x.id for x in delivery.in_order([c, a, b, a])] == ["a", "b", "c"]
    assert delivery.is_new(a, None) and not delivery.is_new(a, delivery.mark(a))
    assert delivery.is_new(c, delivery.mark(b)) and not delivery.is_new(b, delivery.mark(c))
    assert delivery.wanted(c, "alarm") and not delivery.wanted(b, "alarm")
    assert delivery.wanted(alert("d", 30, severity="info", cleared=True), "alarm")
    assert [delivery.backoff_s(n) for n in (1, 2, 3)] == [0.5, 1.0, 2.0]
    assert delivery.backoff_s(100) == delivery.BACKOFF_MAX_S
    body = delivery.payload(a)
    assert body["type"] == "alert" and body["id"] == "a" and body["angle_span_deg"] == [180, 200]
    json.dumps(body)


def test_marks_round_trip_and_a_bad_state_file_is_named() -> None:
    marks = {"rig1": Mark(5, "x"), "rig2": Mark(7, "y")}
    assert delivery.load_marks(delivery.dump_marks(marks)) == marks
    for text in ("", "[]", '{"rigs": {"r": {"t_ns": "x"}}}', '{"version": 2, "rigs": {}}'):
        with pytest.raises(ValueError, match="state file"):
            delivery.load_marks(text)


def test_bad_options_exit_2_with_one_line(tmp_path: Path) -> None:
    bad_state = tmp_path / "state.json"
    bad_state.write_text("garbage")
    for args in (["--url", "ftp://x"], ["--url", "http://x", "--rig", "A B"],
                 ["--url", "http://x", "--state", str(bad_state)]):
        proc = subprocess.run([sys.executable, "-m", "meshguard.services.cli", "notify", *args],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


class Webhook:
    """A local HTTP server recording each POSTed alert; the first ``fail`` POSTs, and every
    POST while ``refusing`` is set, get 503 (and are not recorded)."""

    def __init__(self, fail: int) -> None:
        self.received: list[dict[str, object]] = []
        self.fail = fail
        self.refused = 0
        self.refusing = threading.Event()
        self.lock = threading.Lock()
        hook = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers["Content-Length"]))
                with hook.lock:
                    refuse = hook.fail > 0 or hook.refusing.is_set()
                    hook.fail -= hook.fail > 0
                    hook.refused += refuse
                    if not refuse:
                        hook.received.append(json.loads(body))
                self.send_response(503 if refuse else 204)
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def ids(self) -> list[str]:
        with self.lock:
            return [str(r["id"]) for r in self.received]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def webhook() -> Iterator[Webhook]:
    hook = Webhook(fail=2)
    yield hook
    hook.close()


def wait(what: str, predicate: object, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return
        time.sleep(0.1)
    raise AssertionError(f"{what}: not within {timeout} s")


def stored(client: zenoh.Session) -> list[Alert]:
    replies = client.get(history_selector("rig1"), timeout=10.0,
                         consolidation=zenoh.ConsolidationMode.NONE)
    return [decode(r.ok.payload.to_bytes(), Alert) for r in replies if r.ok is not None]


@pytest.mark.timeout(300)
def test_every_alert_once_in_order_across_kill_9(router: str, spawn: Spawn,
                                                 client: zenoh.Session, tmp_path: Path,
                                                 webhook: Webhook) -> None:
    """Saturation, divergence and a crack raise several alerts; the notifier is killed after
    its first delivery and restarted: the webhook gets each alert once, in order."""
    state = tmp_path / "notify.json"
    notify = ("notify", "--router", router, "--url", webhook.url, "--severity", "info",
              "--state", str(state))
    first = spawn(*notify)
    wait_alive(client, "rig1", "notify", timeout=60)
    start(spawn, router, client, tmp_path, {
        "plant": {"scenario": "cracked", "fault_onset_rev": 20},
        "allocator": {"max_force_n": 30.0},
        "controller": {"path_phase_error_deg": 150.0}}, revs=150, plant=("--speed", "0.5"))
    wait("the first delivery", lambda: webhook.ids(), 120)
    # the webhook goes down; once the notifier is retrying, kill -9 it (so no POST it sent
    # has reached the webhook without the notifier knowing), then restart it
    refused = webhook.refused
    webhook.refusing.set()
    wait("the notifier retrying", lambda: webhook.refused > refused, 60)
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=10)
    delivered_before = len(webhook.ids())
    webhook.refusing.clear()
    spawn(*notify)

    def all_delivered() -> bool:
        history = stored(client)
        return len(history) >= 3 and webhook.ids() == [a.id for a in
                                                       delivery.in_order(history)]

    try:
        wait("every stored alert at the webhook", all_delivered, 180)
    except AssertionError:
        print("stored:", [a.id for a in delivery.in_order(stored(client))], "webhook:",
              webhook.ids())
        raise
    ids = webhook.ids()
    print(f"{len(ids)} alerts delivered ({delivered_before} before kill -9): {ids}")
    assert len(ids) == len(set(ids))
    assert len(ids) > delivered_before  # the restarted notifier delivered the rest
    # the mark is written once the webhook has acknowledged the POST, so it may trail it
    wait("the state file marking the last delivery",
         lambda: json.loads(state.read_text())["rigs"]["rig1"]["id"] == ids[-1], 10)
