"""What every long-running MeshGuard process shares: logging set-up, graceful shutdown, and
waiting for the router.

The shape follows uvicorn's server: start up, loop while ``not stop.is_set()``, shut down.
SIGINT/SIGTERM set the flag; a second SIGINT forces an immediate exit (after ``on_force``);
the original handlers are restored on the way out.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

from meshguard.common.transport.connect import WAIT_S, ConnectInterrupted, RouterUnavailable
from meshguard.common.transport.credentials import open_session_as

ROUTER_WAIT_S = WAIT_S  # how long a service started by hand waits for its router


def setup_logging(service: str, level: str = "INFO") -> logging.Logger:
    logging.basicConfig(
        level=level, stream=sys.stderr,
        format=f"%(asctime)s {service}[{os.getpid()}] %(levelname)s %(message)s")
    return logging.getLogger(f"meshguard.{service}")


@contextmanager
def graceful_stop(on_force: Callable[[], None] | None = None) -> Iterator[threading.Event]:
    """An event set by SIGINT/SIGTERM (only installable from the main thread). A second
    SIGINT calls ``on_force`` (e.g. kill the children) and exits with status 130."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            if on_force is not None:
                on_force()
            os._exit(130)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def wait_for_router(endpoint: str, service: str, credentials: Path, stop: threading.Event, *,
                    log: logging.Logger, timeout_s: float = ROUTER_WAIT_S,
                    rig: str | None = None) -> None:
    """Return once the router at ``endpoint`` lets ``service``'s identity (from the credential
    directory ``credentials``) in, logging "waiting for router at …" if it does not at once;
    :class:`RouterUnavailable` after ``timeout_s``, or when ``stop`` is set
    (:class:`ConnectInterrupted`);
    :class:`~meshguard.common.transport.credentials.CredentialsError` naming the
    file when the identity is missing."""
    with open_session_as(service, endpoint, credentials, timeout_s=timeout_s, stop=stop,
                         log=log, rig=rig):
        pass


def serve(service: str, endpoint: str, credentials: Path,
          body: Callable[[threading.Event], int], *, router_wait_s: float = ROUTER_WAIT_S,
          rig: str | None = None) -> int:
    """Run a service (of ``rig``, whose identity it takes where the credential set binds
    identities to rigs): signal handling, wait for the router, then ``body(stop)``.

    Exit code: ``body``'s; 1 with one error line when no router answers within
    ``router_wait_s``; 0 when stopped while waiting (before ``body`` or in it).
    """
    log = logging.getLogger(f"meshguard.{service}")
    with graceful_stop() as stop:
        try:
            wait_for_router(endpoint, service, credentials, stop, log=log,
                            timeout_s=router_wait_s, rig=rig)
            return body(stop)
        except ConnectInterrupted:
            log.info("stopped before the router answered")
            return 0
        except RouterUnavailable as exc:
            log.error("%s", exc)
            return 1
