"""Shared fixtures: a real zenoh router on a free loopback port, client sessions, and
MeshGuard processes started the way a user starts them (:mod:`services.procs`)."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

import pytest
import zenoh

from common.bus import Bus, MemoryNetwork, ZenohBus, client_config, router_config
from services import procs
from services.procs import ROOT, free_port

__all__ = ["ROOT", "Spawn", "free_port", "gone", "up_config", "wait_alive"]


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
        proc = procs.start(args, stdout=subprocess.PIPE, stderr=log, text=True)
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        procs.stop(self.procs)
        for proc in self.procs:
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
    if procs.wait_alive(session, {(rig, service)}, timeout_s=timeout):
        raise AssertionError(f"{service} of rig {rig} not alive within {timeout} s")


def gone(pid: int) -> bool:
    """Whether no process ``pid`` exists (a zombie still counts as existing)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def up_config(tmp_path: Path) -> str:
    """A config file for ``meshguard up`` keeping the monitor's store in ``tmp_path``."""
    path = tmp_path / "up.toml"
    path.write_text(f'[monitor]\ndata_dir = "{tmp_path / "data"}"\n')
    return str(path)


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
