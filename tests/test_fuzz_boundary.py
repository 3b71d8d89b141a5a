"""Fuzz at the router boundary (issue 7): hostile messages against a running system.

A router with the shipped policy (deploy/router.json5) and the real plant, allocator,
controller (``--mode off``: every legitimate command, so every drive, is zero) and monitor,
as processes. The fuzzer publishes as the identities an attacker could steal: the
controller's on ``control/command`` and ``control/state``, the sensor node's on
``sensor/accel``, the allocator's on ``actuator/drive`` — payloads every consumer must reject
(tests/adversarial.py: hypothesis strategies for structure, derandomized, plus a seeded
generator for volume) — and tries keys each identity may not publish (valid forgeries too: a
500 N drive, a 900 N command, a restarted sensor stream, an ALARM), the viewer's on every key.

Asserted: no service crashes or restarts (same pids, no liveliness token lost); every hostile
message that reaches a service is counted in its health (``rejected/<reason>`` + ``overflow``
grow by exactly the number sent to it, the forbidden ones by nothing); every drive stays zero;
no alert; no sensor-stream restart.

``MESHGUARD_FUZZ_N`` sets the number of hostile messages on the allowed keys (default the
issue's 10⁵: measured 12 600 msgs/s published and counted, ~8 s, ~17 s with the start-up).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings

from meshguard.common.transport.credentials import client_config_for, router_config_for
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    Alert,
    ControlCommand,
    Health,
    MessageError,
    SampleBlock,
    decode,
)
from meshguard.services import procs
from meshguard.services.router import DEFAULT_POLICY
from tests import adversarial as adv
from tests.conftest import free_port, up_config, wait_alive

RIG = adv.RIG
SERVICES = ("allocator", "controller", "monitor", "plant")
FUZZ_N = int(os.environ.get("MESHGUARD_FUZZ_N", "100000"))  # ~8 s here (12 k msgs/s)
BATCH = 200  # per key and round: below the smallest inbox (the allocator's clock: 256)
SETTLE_S = 60.0  # longest wait for the services to count a round
RECEIVERS = {  # who subscribes to each allowed key (ARCHITECTURE.md)
    keys.CONTROL_COMMAND: ("allocator",),
    keys.CONTROL_STATE: ("controller", "monitor"),
    keys.SENSOR_ACCEL: ("allocator", "controller", "monitor"),
    keys.ACTUATOR_DRIVE: ("plant",),
}
ALLOWED = [("controller", keys.CONTROL_COMMAND), ("controller", keys.CONTROL_STATE),
           ("sensor", keys.SENSOR_ACCEL), ("allocator", keys.ACTUATOR_DRIVE)]
FORBIDDEN = {
    "controller": (keys.ACTUATOR_DRIVE, keys.SENSOR_ACCEL, keys.MONITOR_ALERTS),
    "sensor": (keys.ACTUATOR_DRIVE, keys.CONTROL_COMMAND, keys.CONTROL_STATE),
    "allocator": (keys.CONTROL_COMMAND, keys.SENSOR_ACCEL, keys.MONITOR_ALERTS),
    "viewer": (keys.ACTUATOR_DRIVE, keys.CONTROL_COMMAND, keys.CONTROL_STATE,
               keys.SENSOR_ACCEL, keys.MONITOR_ALERTS),
}
HYPOTHESIS = settings(derandomize=True, database=None, max_examples=250, deadline=None,
                      suppress_health_check=list(HealthCheck))


def counted(h: Health) -> int:
    """What a service counted of hostile messages: rejects for any reason but ``stale``
    (which real traffic may cause), plus inbox overflow."""
    return int(sum(v for k, v in h.counters.items()
                   if k.startswith("rejected/") and k != "rejected/stale")
               + h.counters["overflow"])


@dataclass
class Observer:
    """The viewer's view of the run: every drive, alert and liveliness change."""

    drives: list[ActuatorDrive] = field(default_factory=list)  # every valid one
    alerts: list[bytes] = field(default_factory=list)
    tokens: set[str] = field(default_factory=set)  # live now
    tokens_lost: list[str] = field(default_factory=list)

    def on_drive(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(MessageError):  # the fuzzer's, on the allocator's key
            self.drives.append(decode(sample.payload.to_bytes(), ActuatorDrive))

    def on_alert(self, sample: zenoh.Sample) -> None:
        self.alerts.append(sample.payload.to_bytes())

    def on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE:
            self.tokens.discard(key)
            self.tokens_lost.append(key)
        else:
            self.tokens.add(key)

    def pids(self) -> set[tuple[str, int]]:
        """(service, pid) of every live token."""
        return {keys.parse_alive(key)[1:] for key in list(self.tokens)}


@dataclass
class System:
    endpoint: str
    creds: Path
    viewer: zenoh.Session
    observer: Observer
    procs: dict[str, subprocess.Popen[bytes]]
    logs: Path

    def health(self, service: str) -> Health:
        replies = [r.ok for r in self.viewer.get(keys.health(RIG, service), timeout=5.0)
                   if r.ok is not None]
        assert len(replies) == 1, f"{service}: {len(replies)} health replies"
        return decode(replies[0].payload.to_bytes(), Health, key=str(replies[0].key_expr))


@pytest.fixture(scope="module")
def system(creds: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[System]:
    tmp = tmp_path_factory.mktemp("fuzz")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--router", endpoint, "--config", up_config(tmp)]
    argv = {"allocator": ["run", "allocator", *common],
            "controller": ["run", "controller", *common, "--mode", "off"],
            "monitor": ["run", "monitor", *common],
            "plant": ["run", "plant", *common, "--speed", "1"]}
    started: dict[str, subprocess.Popen[bytes]] = {}
    with zenoh.open(router_config_for(creds, config_file=DEFAULT_POLICY, listen=[endpoint])), \
            zenoh.open(client_config_for(creds, "viewer", endpoint)) as viewer:
        observer = Observer()
        viewer.declare_subscriber(keys.topic(RIG, keys.ACTUATOR_DRIVE), observer.on_drive)
        viewer.declare_subscriber(keys.topic(RIG, keys.MONITOR_ALERTS), observer.on_alert)
        viewer.liveliness().declare_subscriber(keys.alive(RIG, "*"), observer.on_token,
                                               history=True)
        try:
            for name in SERVICES:  # the plant last, once the others listen
                with open(tmp / f"{name}.log", "wb") as log:
                    started[name] = procs.start(argv[name], stderr=log)
                if name != "plant":
                    wait_alive(viewer, RIG, name, timeout=60)
            wait_alive(viewer, RIG, "plant", timeout=60)
            deadline = time.monotonic() + 60
            while len(observer.drives) < 10 and time.monotonic() < deadline:
                time.sleep(0.05)  # a poll interval: the condition decides
            assert len(observer.drives) >= 10, "the closed loop did not start"
            yield System(endpoint, creds, viewer, observer, started, tmp)
        finally:
            procs.stop(started.values())


def _forgeries(topic: str, rev: int) -> list[bytes]:
    """Valid messages an attacker would like to land on ``topic`` (a restart: seq 0)."""
    spr, order = 512, 16
    k = np.arange(spr)
    return {
        keys.ACTUATOR_DRIVE: [ActuatorDrive(rig=RIG, seq=0, rev=r, command_seq=-1, forces=np.tile(
            500.0 * np.cos(2 * np.pi * order * k / spr), (3, 1))).encode()
            for r in range(rev + 2, rev + 12)],
        keys.CONTROL_COMMAND: [ControlCommand(
            rig=RIG, seq=0, apply_from_rev=rev + 2, orders=(order,), w_n=np.array([900.0]),
            v_n=np.array([0.0]), mode="fixed").encode()],
        keys.SENSOR_ACCEL: [SampleBlock(rig=RIG, seq=0, first_index=0, fs_hz=5120.0,
                                        samples_per_rev=spr, angle_rad=0.0,
                                        samples=np.full((3, 64), 50.0)).encode()],
        keys.MONITOR_ALERTS: [Alert(rig=RIG, seq=0, id="rig1:forged", kind="tooth_fault",
                                    severity="alarm", rev=rev, message="forged",
                                    evidence={}).encode()],
    }.get(topic, [])


def _hypothesis_corpus(topic: str) -> list[bytes]:
    """The payloads hypothesis generates for ``topic`` (derandomized: the same every run)."""
    found: list[bytes] = []

    @HYPOTHESIS
    @given(adv.hostile_payloads(topic))
    def gather(example: tuple[str, bytes]) -> None:
        found.append(example[1])

    gather()
    return found


@pytest.mark.parametrize("topic", list(adv.ACCEPTED))
def test_every_hostile_payload_is_rejected_by_the_decoder(topic: str) -> None:
    """The corpus's promise, checked offline: both drivers only make payloads that every
    consumer of the topic rejects in its decoder (so a count at a service is exact)."""
    corpus = _hypothesis_corpus(topic) + list(adv.seeded(topic, 5000, seed=11))
    assert all(adv.rejected_by_consumers(topic, p) for p in corpus)
    pick = adv.RngChooser(3)
    kinds = Counter(adv.hostile(topic, pick)[0] for _ in range(500))
    assert set(kinds) == set(adv.KINDS)


def _publishers(system: System, stack: list[zenoh.Session], identity: str, topics: tuple[str, ...]
                ) -> dict[str, zenoh.Publisher]:
    session = zenoh.open(client_config_for(system.creds, identity, system.endpoint))
    stack.append(session)
    return {topic: session.declare_publisher(
        keys.topic(RIG, topic), congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE) for topic in topics}


def _wait_counted(system: System, base: dict[str, int], expected: Counter[str]) -> dict[str, int]:
    """Poll the services' health until each counted ``expected`` more than ``base``."""
    deadline = time.monotonic() + SETTLE_S
    while True:
        now = {s: counted(system.health(s)) for s in expected}
        if all(now[s] - base[s] >= expected[s] for s in expected):
            return now
        if time.monotonic() > deadline:
            raise AssertionError(f"not counted within {SETTLE_S} s: {now} vs {base} + "
                                 f"{dict(expected)}")
        time.sleep(0.01)  # a poll interval: the condition decides


@pytest.mark.timeout(900)
def test_hostile_messages_are_counted_and_move_nothing(system: System) -> None:
    before = {s: system.health(s) for s in SERVICES}
    pids = system.observer.pids()
    assert pids == {(s, h.pid) for s, h in before.items()}, pids
    base = {s: counted(h) for s, h in before.items()}
    drives_before = len(system.observer.drives)
    rev = max(d.rev for d in system.observer.drives)
    sessions: list[zenoh.Session] = []
    try:
        # the forbidden keys first: valid forgeries and hostile payloads, dropped by the router
        tried = 0
        for identity, topics in FORBIDDEN.items():
            pubs = _publishers(system, sessions, identity, topics)
            for topic, pub in pubs.items():
                payloads = _forgeries(topic, rev) + (list(adv.seeded(topic, 100, seed=5))
                                                     if topic in adv.ACCEPTED else [])
                for payload in payloads:
                    pub.put(payload)
                tried += len(payloads)
        # the allowed keys: hypothesis's corpus, then the seeded volume, in rounds
        allowed = {(identity, topic): _publishers(system, sessions, identity, (topic,))[topic]
                   for identity, topic in ALLOWED}
        corpus: dict[tuple[str, str], Iterator[bytes]] = {}
        total = 0
        for seed, (identity, topic) in enumerate(ALLOWED):
            structured = _hypothesis_corpus(topic)
            n = max(0, FUZZ_N // len(ALLOWED) - len(structured))
            corpus[identity, topic] = itertools.chain(structured, adv.seeded(topic, n, seed))
            total += len(structured) + n
        expected: Counter[str] = Counter()
        start = time.perf_counter()
        while corpus:
            for (identity, topic), stream in list(corpus.items()):
                chunk = list(itertools.islice(stream, BATCH))
                if not chunk:
                    del corpus[identity, topic]
                for payload in chunk:
                    allowed[identity, topic].put(payload)
                for service in RECEIVERS[topic]:
                    expected[service] += len(chunk)
            _wait_counted(system, base, expected)
        elapsed = time.perf_counter() - start
    finally:
        for session in sessions:
            session.close()
    print(f"fuzz: {total} hostile messages on the allowed keys (+{tried} tried on forbidden "
          f"ones) published and counted in {elapsed:.1f} s: {total / elapsed:.0f} msgs/s")
    after = {s: system.health(s) for s in SERVICES}
    for service in SERVICES:  # exactly: nothing forbidden arrived, nothing went uncounted
        assert counted(after[service]) - base[service] == expected[service], service
        assert after[service].pid == before[service].pid
        assert after[service].counters.get("stream_restarts", 0) == \
            before[service].counters.get("stream_restarts", 0), service
    assert not system.observer.tokens_lost  # no token undeclared or lost: no restart
    assert all(p.poll() is None for p in system.procs.values())
    assert system.observer.pids() == pids
    drives = system.observer.drives[drives_before:]
    assert len(drives) > 10, "the closed loop stopped"
    assert all(np.abs(d.forces).max() == 0.0 for d in system.observer.drives)
    # no alarm of any kind; the one alert a flood may truthfully cause is sensor_gap: the
    # sensor stream's DROP QoS lets zenoh shed real blocks under it (seq gaps the monitor
    # counts), never a fault, a control alarm or a forged alert
    alerts = [decode(a, Alert) for a in system.observer.alerts]
    assert {a.kind for a in alerts} <= {"sensor_gap"}, [a.message for a in alerts]
    def lost(h: Health) -> float:
        return h.counters["gaps"] + h.counters["incomplete_revs"]
    assert not alerts or lost(after["monitor"]) > lost(before["monitor"]), \
        "a sensor_gap alert without a loss counted during the fuzz"
    print("rejected by reason:", {s: {k: int(v) for k, v in after[s].counters.items()
                                      if k.startswith("rejected/")} for s in SERVICES})
