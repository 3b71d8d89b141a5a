"""What authentication, access control and TLS cost on the control path: one-way latency of a
control-QoS put (allocator → sensor node, ``actuator/drive``) through one in-process router,
on loopback, in three configurations measured in the same process, interleaved in rounds so
the machine's drift hits each alike:

- ``open``: no authentication, no access control (the baseline);
- ``acl``: user/password and the policy of ``deploy/router.json5`` over ``tcp/``;
- ``acl+tls``: the same over ``tls/`` with mutual TLS (certificates made by openssl).

    .venv/bin/python bench/acl_latency.py [--messages 2000] [--rounds 3]

Prints medians and 99th percentiles in µs (the tails are this machine's stalls as much as
zenoh's; compare medians).
"""

from __future__ import annotations

import argparse
import shutil
import socket
import statistics
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from meshguard.common.transport import credentials  # noqa: E402
from meshguard.common.transport.zenoh_config import client_config, router_config  # noqa: E402

KEY = "meshguard/bench/actuator/drive"
POLICY = ROOT / "deploy" / "router.json5"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def sessions(kind: str, creds: Path, stack: ExitStack) -> tuple[zenoh.Session, zenoh.Session]:
    """(publisher, subscriber) sessions through a fresh router of ``kind``."""
    scheme = "tls" if kind == "acl+tls" else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    if kind == "open":
        stack.enter_context(zenoh.open(router_config(endpoint)))
        return (stack.enter_context(zenoh.open(client_config(endpoint))),
                stack.enter_context(zenoh.open(client_config(endpoint))))
    stack.enter_context(zenoh.open(credentials.router_config_for(
        creds, config_file=POLICY, listen=[endpoint])))
    return tuple(stack.enter_context(zenoh.open(credentials.client_config_for(
        creds, identity, endpoint))) for identity in ("allocator", "sensor"))  # type: ignore


def measure(kind: str, creds: Path, messages: int) -> list[float]:
    """One-way latencies (µs) of ``messages`` puts, one every 0.5 ms."""
    latencies: list[float] = []
    done = threading.Event()

    def heard(sample: zenoh.Sample) -> None:
        latencies.append((time.perf_counter_ns() - int(sample.payload.to_bytes())) / 1e3)
        if len(latencies) >= messages:
            done.set()

    with ExitStack() as stack:
        publisher_session, subscriber_session = sessions(kind, creds, stack)
        subscriber_session.declare_subscriber(KEY, heard)
        publisher = publisher_session.declare_publisher(
            KEY, congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME, express=True,
            reliability=zenoh.Reliability.RELIABLE)
        deadline = time.monotonic() + 10.0
        while not latencies and time.monotonic() < deadline:  # until the route exists
            publisher.put(str(time.perf_counter_ns()).encode())
            time.sleep(0.01)
        latencies.clear()
        for _ in range(messages):
            publisher.put(str(time.perf_counter_ns()).encode())
            time.sleep(0.0005)
        if not done.wait(10.0):
            raise RuntimeError(f"{kind}: {len(latencies)} of {messages} arrived")
    return latencies


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--messages", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    kinds = ["open", "acl"] + (["acl+tls"] if shutil.which("openssl") else [])
    results: dict[str, list[float]] = {k: [] for k in kinds}
    with tempfile.TemporaryDirectory() as tmp:
        creds = Path(tmp) / "creds"
        credentials.init(creds, tls="acl+tls" in kinds)
        for _ in range(args.rounds):
            for kind in kinds:
                results[kind] += measure(kind, creds, args.messages)
    print(f"one-way latency of a control put through the router, µs "
          f"({args.rounds} × {args.messages} messages each)")
    for kind, values in results.items():
        q = statistics.quantiles(values, n=100)
        print(f"  {kind:8s} median {statistics.median(values):7.1f}   p99 {q[98]:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
