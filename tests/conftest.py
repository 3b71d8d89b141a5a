"""Shared fixtures: a real zenoh router on a free loopback port, client sessions, and
MeshGuard processes started the way a user starts them."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

import pytest
import zenoh

from common.bus import Bus, MemoryNetwork, ZenohBus, client_config, router_config

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def router() -> Iterator[str]:
    """An in-process router session; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(router_config(endpoint)):
        yield endpoint


@pytest.fixture
def client(router: str) -> Iterator[zenoh.Session]:
    with zenoh.open(client_config(router)) as session:
        yield session


class Spawn:
    """Starts ``meshguard ARGS...`` as child processes (stderr to a log in ``tmp_path``) and
    stops them all: at teardown, or earlier with :meth:`stop_all`."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.procs: list[subprocess.Popen[str]] = []
        self.logs: list[IO[str]] = []

    def __call__(self, *args: str) -> subprocess.Popen[str]:
        log = open(self.tmp_path / f"proc{len(self.procs)}.log", "w")  # noqa: SIM115
        self.logs.append(log)
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=log, text=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if proc.stdout:
                proc.stdout.close()
        self.procs.clear()


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Spawn]:
    spawner = Spawn(tmp_path)
    yield spawner
    spawner.stop_all()
    for log in spawner.logs:
        log.close()


def wait_alive(session: zenoh.Session, rig: str, service: str, timeout: float = 30.0) -> None:
    """Block until ``service`` of ``rig`` has declared its liveliness token (it declares it
    after its subscriptions, so from then on it hears everything)."""
    from common import keys

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = session.liveliness().get(keys.alive(rig, service), timeout=1.0)
        if any(r.ok is not None for r in replies):
            return
        time.sleep(0.05)
    raise AssertionError(f"{service} of rig {rig} not alive within {timeout} s")


BusFactory = Callable[[str], Bus]


@pytest.fixture(params=["memory", "zenoh"])
def make_bus(request: pytest.FixtureRequest) -> Iterator[BusFactory]:
    """``make_bus(service)``: a bus for rig ``rig1``, all on one in-memory network or all
    clients of one real router (the same test runs on both); closed at teardown."""
    made: list[Bus] = []
    network = MemoryNetwork()
    endpoint = request.getfixturevalue("router") if request.param == "zenoh" else ""

    def make(service: str) -> Bus:
        bus: Bus = (network.bus("rig1", service) if request.param == "memory"
                    else ZenohBus(endpoint, "rig1", service))
        made.append(bus)
        return bus

    yield make
    for bus in reversed(made):
        bus.close()
