"""meshguard.common.transport.connect: endpoint validation and the bounded, interruptible wait for
a router."""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from meshguard.common.transport.bus import client_config
from meshguard.common.transport.connect import (
    ConnectInterrupted,
    EndpointError,
    RouterUnavailable,
    endpoint,
    open_client,
    parse_endpoint,
    positive_seconds,
    zenoh_message,
)
from tests.conftest import free_port

log = logging.getLogger("test-connect")


@pytest.mark.parametrize(("text", "parsed"), [
    ("tcp/127.0.0.1:7447", ("tcp", "127.0.0.1", 7447)),
    ("tls/gear-bench.example.org:1", ("tls", "gear-bench.example.org", 1)),
    ("tcp/[::1]:65535", ("tcp", "::1", 65535)),
    ("tcp/localhost:7447", ("tcp", "localhost", 7447)),
])
def test_valid_endpoints(text: str, parsed: tuple[str, str, int]) -> None:
    assert parse_endpoint(text) == parsed
    assert endpoint(text) == text


@pytest.mark.parametrize(("text", "reason"), [
    ("garbage", "expected PROTOCOL/HOST:PORT"),
    ("udp/127.0.0.1:7447", "expected PROTOCOL/HOST:PORT"),
    ("tcp/127.0.0.1", "missing :PORT"),
    ("tcp/127.0.0.1:", "missing :PORT"),
    ("tcp/:7447", "is not a host name"),
    ("tcp/bad host:7447", "is not a host name"),
    ("tcp/127.0.0.1:0", "not in 1–65535"),
    ("tcp/127.0.0.1:65536", "not in 1–65535"),
    ("tcp/127.0.0.1:-1", "not in 1–65535"),
    ("tcp/127.0.0.1:74x7", "not in 1–65535"),
])
def test_bad_endpoints_say_why(text: str, reason: str) -> None:
    with pytest.raises(EndpointError, match=reason):
        parse_endpoint(text)
    assert issubclass(EndpointError, argparse.ArgumentTypeError)  # argparse prints the reason


@pytest.mark.parametrize("text", ["-1", "0", "nan", "inf", "soon"])
def test_positive_seconds_rejects(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        positive_seconds(text)
    assert positive_seconds("0.5") == 0.5


def test_zenoh_message_drops_rust_paths() -> None:
    text = ("Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout! at "
            "/root/.cargo/git/checkouts/zenoh-9c5/cc83980/zenoh/src/net/runtime/orchestrator.rs"
            ":388.")
    assert zenoh_message(Exception(text)) == ("Unable to connect to any of "
                                              "[Single(tcp/127.0.0.1:1)]. Timeout!")


def conf(ep: str) -> Callable[[int], zenoh.Config]:
    return lambda ms: client_config(ep, connect_timeout_ms=ms)


def test_open_client_gives_up_after_its_timeout(caplog: pytest.LogCaptureFixture) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING), pytest.raises(RouterUnavailable, match=f"no router at "
                                                      f"{ep} after 1.2 s"):
        open_client(conf(ep), ep, timeout_s=1.2, stop=threading.Event(), log=log)
    assert 1.2 <= time.monotonic() - t0 < 10
    assert [r.message for r in caplog.records].count(
        f"waiting for router at {ep} (up to 1.2 s); Ctrl-C to stop") == 1


def test_open_client_stops_when_asked() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    with pytest.raises(ConnectInterrupted):
        open_client(conf(ep), ep, timeout_s=None, stop=stop, log=log)


def test_open_client_connects_and_waits_for_a_late_router() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    opened: list[zenoh.Session] = []
    worker = threading.Thread(target=lambda: opened.append(
        open_client(conf(ep), ep, timeout_s=30, stop=threading.Event(), log=log)))
    worker.start()
    with zenoh.open(zenoh.Config.from_json5(
            f'{{mode: "router", listen: {{endpoints: ["{ep}"]}}, '
            f'scouting: {{multicast: {{enabled: false}}, gossip: {{enabled: false}}}}}}')):
        worker.join(timeout=30)
        assert opened, "no session within 30 s of the router's start"
        opened[0].close()


def test_open_client_rejects_a_malformed_endpoint() -> None:
    with pytest.raises(EndpointError):
        open_client(conf("garbage"), "garbage", timeout_s=1, stop=threading.Event(), log=log)
