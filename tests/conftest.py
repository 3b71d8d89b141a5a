"""Shared fixtures: a real zenoh router on a free loopback port (the shipped access-control
policy, user/password authentication), client sessions as each identity, and MeshGuard
processes started the way a user starts them (:mod:`meshguard.services.procs`).

One credential set serves the whole test session; every process a test starts finds it
through ``$MESHGUARD_CREDENTIALS`` (a test that runs ``meshguard up`` takes
:func:`own_deployment`, a state directory of its own).

Helpers every test file uses: :func:`until` (the one poll with a deadline), :data:`GFD` and
:data:`needs_gfd` (the real gearbox recordings beside the checkout)."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import IO, TypeVar

import pytest
import zenoh

from meshguard.common.transport import credentials
from meshguard.common.transport.bus import Bus, MemoryNetwork, ZenohBus
from meshguard.services import procs
from meshguard.services.procs import free_port
from meshguard.services.router import DEFAULT_POLICY

ROOT = Path(__file__).resolve().parent.parent
"""The checkout this test run is in."""
GFD = ROOT.parent / "shared" / "data" / "gfd"
"""The real gearbox recordings (0 % and 90 % load, healthy and broken tooth), beside the
checkout in ``../shared`` (as CI lays it)."""
needs_gfd = pytest.mark.skipif(not GFD.is_dir(), reason=f"the real gearbox recordings are not "
                               f"at {GFD} (../shared/data/gfd beside the checkout)")
T = TypeVar("T")


def until(fn: Callable[[], T], timeout_s: float = 10.0, what: str | Callable[[], str] = "the "
          "condition", *, interval_s: float = 0.02) -> T:
    """Call ``fn`` until it returns a true value, and return that value; AssertionError naming
    ``what`` (a text, or a function making one at the failure) after ``timeout_s``. The
    interval is a poll period, not a synchronisation: the condition decides."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = fn()
        if value:
            return value
        if time.monotonic() > deadline:
            said = what() if callable(what) else what
            raise AssertionError(f"{said}: not within {timeout_s:g} s (last: {value!r})")
        time.sleep(interval_s)

__all__ = ["GFD", "ROOT", "SessionAs", "Spawn", "free_port", "gone", "needs_gfd", "until",
           "up_config", "wait_alive"]

SessionAs = Callable[[str], zenoh.Session]


@pytest.fixture(scope="session", autouse=True)
def creds(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The test session's credential set, in ``$MESHGUARD_CREDENTIALS`` for every process."""
    directory = tmp_path_factory.mktemp("credentials") / "set"
    credentials.init_for_run(directory)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(credentials.DIRECTORY_ENV, str(directory))
        yield directory


@pytest.fixture
def own_deployment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A state directory of this test's own (``$MESHGUARD_STATE_DIR``, no
    ``$MESHGUARD_CREDENTIALS``) for the ``meshguard up`` it runs and the commands it runs
    beside: up makes its run's credential set there, its service identities bound to its
    rigs, instead of replacing the session's. Returns that set's directory."""
    state = tmp_path / "state"
    monkeypatch.delenv(credentials.DIRECTORY_ENV, raising=False)
    monkeypatch.setenv("MESHGUARD_STATE_DIR", str(state))
    return state / credentials.STATE_SUBDIR


@pytest.fixture
def router(creds: Path) -> Iterator[str]:
    """An in-process router with the shipped access-control policy (deploy/router.json5) and
    the session's credentials; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(credentials.router_config_for(creds, config_file=DEFAULT_POLICY,
                                                  listen=[endpoint])):
        yield endpoint


@pytest.fixture
def session_as(router: str, creds: Path) -> Iterator[SessionAs]:
    """``session_as("controller")``: a client session of the router as that identity (or a
    service's: ``"plant"`` is ``sensor``), closed at teardown."""
    with ExitStack() as stack:
        yield lambda identity: stack.enter_context(
            zenoh.open(credentials.client_config_for(creds, identity, router)))


@pytest.fixture
def client(session_as: SessionAs) -> zenoh.Session:
    """A read-only (viewer) session: hears everything, its puts are dropped by the router."""
    return session_as("viewer")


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
    clients of one real router (the same test runs on both), each as ``service``'s identity
    (the router's access control applies: name services that may do what the test does);
    closed at teardown."""
    made: list[Bus] = []
    network = MemoryNetwork()
    endpoint = request.getfixturevalue("router") if request.param == "zenoh" else ""
    creds: Path = request.getfixturevalue("creds")

    def make(service: str) -> Bus:
        bus: Bus = (network.bus("rig1", service) if request.param == "memory"
                    else ZenohBus(endpoint, "rig1", service, creds))
        made.append(bus)
        return bus

    yield make
    for bus in reversed(made):
        bus.close()
