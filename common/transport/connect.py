"""Reaching the router: endpoint validation and a client session open that can be waited on.

Errors a user can meet here, all one line, none with zenoh's Rust source paths::

    EndpointError (ValueError, argparse.ArgumentTypeError)  bad ``tcp/HOST:PORT`` text
    RouterUnavailable (ConnectionError)                      no router within the timeout
    ConnectInterrupted (RouterUnavailable)                   stopped (Ctrl-C) while waiting

``zenoh.open`` with ``connect.timeout_ms = -1`` waits inside Rust, where Python's signal
handlers never run, so Ctrl-C and SIGTERM are ignored until a router appears.
:func:`open_client` opens with short connect timeouts in a loop instead, checks the stop event
between attempts and gives up after ``timeout_s``. A session it returns reconnects by itself
after losing the router (the retry settings of the config, ZENOH_NOTES.md).
"""

from __future__ import annotations

import argparse
import logging
import re
import threading
import time
from collections.abc import Callable

import zenoh

from meshguard.common.errors import MeshGuardError

PROTOCOLS = ("tcp", "tls")
ATTEMPT_MS = 500  # one zenoh.open attempt: how long Ctrl-C may go unnoticed
WAIT_S = 10.0  # how long a client waits for its router unless told otherwise
_HOST = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?)$")
_RUST_PATH = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


class EndpointError(MeshGuardError, ValueError, argparse.ArgumentTypeError):
    """A malformed endpoint; usable as the error of an argparse ``type=`` callable."""


class RouterUnavailable(MeshGuardError, ConnectionError):
    """No router answered at the endpoint within the timeout."""

    exit_status = 1


class ConnectInterrupted(RouterUnavailable):
    """The stop event was set while waiting for the router."""


def parse_endpoint(text: str) -> tuple[str, str, int]:
    """``"tcp/127.0.0.1:7447"`` → ``("tcp", "127.0.0.1", 7447)``; IPv6 hosts in brackets.

    Raises :class:`EndpointError` with the reason (protocol, host, port 1–65535).
    """
    proto, sep, rest = text.partition("/")
    if not sep or proto not in PROTOCOLS:
        raise EndpointError(f"endpoint {text!r}: expected PROTOCOL/HOST:PORT with PROTOCOL "
                            f"one of {', '.join(PROTOCOLS)} (e.g. tcp/127.0.0.1:7447)")
    host, colon, port = rest.rpartition(":")
    if not colon or not port:
        raise EndpointError(f"endpoint {text!r}: missing :PORT (e.g. {proto}/{rest}:7447)")
    if not _HOST.match(host):
        raise EndpointError(f"endpoint {text!r}: {host!r} is not a host name or address")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise EndpointError(f"endpoint {text!r}: port {port!r} is not in 1–65535")
    return proto, host.strip("[]"), int(port)


def endpoint(text: str) -> str:
    """``text`` if it is a valid endpoint (an argparse ``type=`` for ``--router``/``--listen``)."""
    parse_endpoint(text)
    return text


def positive_seconds(text: str) -> float:
    """A finite duration > 0 s (an argparse ``type=`` for ``--timeout``)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number of seconds > 0")
    return value


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text without the Rust source locations it carries."""
    return _RUST_PATH.sub("", str(exc)).strip()


def open_client(conf_factory: Callable[[int], zenoh.Config], endpoint: str, *,
                timeout_s: float | None, stop: threading.Event,
                log: logging.Logger) -> zenoh.Session:
    """A client session to the router at ``endpoint``, waiting up to ``timeout_s`` (None:
    forever) for it.

    ``conf_factory(connect_timeout_ms)`` builds the client config for one attempt (e.g.
    ``lambda ms: bus.client_config(endpoint, connect_timeout_ms=ms)``). Logs "waiting for
    router at …" once if the first attempt fails (a warning: command-line tools without
    logging set-up print it too). Raises :class:`ConnectInterrupted` when
    ``stop`` is set, :class:`RouterUnavailable` after ``timeout_s``, :class:`EndpointError`
    for a malformed ``endpoint``.
    """
    parse_endpoint(endpoint)
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    waiting = False
    while True:
        if stop.is_set():
            raise ConnectInterrupted(f"stopped while waiting for the router at {endpoint}")
        left_ms = ATTEMPT_MS if deadline is None else int((deadline - time.monotonic()) * 1e3)
        attempt_ms = max(1, min(ATTEMPT_MS, left_ms))
        t0 = time.monotonic()
        try:
            return zenoh.open(conf_factory(attempt_ms))
        except zenoh.ZError as exc:
            reason = zenoh_message(exc)
        if not waiting:  # said even when the first attempt used up the timeout (a busy host)
            waiting = True
            limit = "" if timeout_s is None else f" (up to {timeout_s:g} s)"
            log.warning("waiting for router at %s%s; Ctrl-C to stop", endpoint, limit)
            log.debug("zenoh: %s", reason)
        if deadline is not None and time.monotonic() >= deadline:
            other = "" if reason.startswith("Unable to connect") else f"; zenoh: {reason}"
            raise RouterUnavailable(f"no router at {endpoint} after {timeout_s:g} s{other} "
                                    f"(start one with `meshguard router --listen {endpoint}` "
                                    f"or `meshguard up`)")
        stop.wait(max(0.0, attempt_ms / 1e3 - (time.monotonic() - t0)))  # failed fast: pace
