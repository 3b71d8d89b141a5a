"""``meshguard`` child processes: start, watch, stop — shared by ``meshguard up``, the
benches and the tests (the watch on their liveliness tokens is the transport's,
``meshguard.common.transport.viewer``, named here too).

A child started by :func:`start` runs ``python -m meshguard.services.cli ARGS`` in its own process
group (so a terminal's Ctrl-C reaches only the parent, which stops its children in order) and gets
SIGTERM from the kernel when its parent dies, even by ``kill -9`` (Linux
``prctl(PR_SET_PDEATHSIG)``): nothing outlives the process that started it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import IO, Any

from meshguard.common.transport import viewer

STOP_TIMEOUT_S = 10.0
_PR_SET_PDEATHSIG = 1


def meshguard_argv(*args: str) -> list[str]:
    """The command line of ``meshguard ARGS`` with this interpreter: ``python -P -m meshguard``,
    so that the caller's directory is never on ``sys.path`` (a ``common/`` or ``services/``
    package of the user's cannot shadow MeshGuard's)."""
    return [sys.executable, "-P", "-m", "meshguard", *args]


def _die_with(parent_pid: int) -> Callable[[], None]:
    """A ``preexec_fn``: SIGTERM this child when its parent dies (resolved before the fork;
    in the child only one foreign call is made)."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux: the process group still helps
        return lambda: None

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)
    return preexec


def start(args: Sequence[str], *, stdout: int | IO[Any] | None = None,
          stderr: int | IO[Any] | None = None, env: dict[str, str] | None = None,
          text: bool = False) -> subprocess.Popen[Any]:
    """Start ``meshguard ARGS`` in the caller's working directory, in its own process group,
    dying with this process."""
    return subprocess.Popen(
        meshguard_argv(*args), stdin=subprocess.DEVNULL, stdout=stdout,
        stderr=stderr, text=text, process_group=0, preexec_fn=_die_with(os.getpid()),
        env={**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"})


def stop(procs: Iterable[subprocess.Popen[Any]], *, timeout_s: float = STOP_TIMEOUT_S
         ) -> list[subprocess.Popen[Any]]:
    """SIGTERM every process, wait for all up to ``timeout_s`` in total, SIGKILL the rest.
    Returns the processes that had to be killed."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    killed = []
    for proc in procs:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            killed.append(proc)
            kill(proc)
    return killed


def kill(proc: subprocess.Popen[Any]) -> None:
    """SIGKILL ``proc``'s whole process group and reap it."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(ProcessLookupError):
        proc.kill()
    proc.wait()


def exit_reason(code: int) -> str:
    """A return code as a person reads it: ``exit status 1``, ``killed by SIGKILL``."""
    if code >= 0:
        return f"exit status {code}"
    try:
        return f"killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"killed by signal {-code}"


# -- ports ---------------------------------------------------------------------------------


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on now (the kernel's choice)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_is_free(host: str, port: int) -> bool:
    """Whether a listener could bind ``host:port`` now (SO_REUSEADDR, as servers bind: old
    TIME_WAIT connections do not count, a listener does)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def port_accepts(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections on ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def wait_for_port(host: str, port: int, *, timeout_s: float,
                  alive: Callable[[], bool] = lambda: True,
                  stop: threading.Event | None = None) -> bool:
    """Wait until ``host:port`` accepts connections; False after ``timeout_s``, or as soon as
    ``alive()`` turns False (the child meant to listen died) or ``stop`` is set."""
    stop = stop or threading.Event()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and alive() and not stop.is_set():
        if port_accepts(host, port):
            return True
        stop.wait(0.05)
    return False


# -- liveliness: the transport's watch, named here for the tests and benches that start children
Alive = viewer.Alive
alive = viewer.alive
wait_alive = viewer.wait_alive
