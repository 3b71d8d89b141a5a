"""Round trip of a health query (``meshguard/<rig>/health/<service>``) through a router.

Run: .venv/bin/python bench/health_query.py [--queries 200]
An in-process router with the shipped policy, a service bus (the allocator's identity) that
answers on its health thread while its own thread does nothing, and the viewer asking
``--queries`` times in a row: median, p99 and max of ``get`` until its last reply (ms).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import zenoh

from meshguard.common.transport import credentials
from meshguard.common.transport.bus import Inbox, ZenohBus
from meshguard.common.wire import keys
from meshguard.services.procs import free_port
from meshguard.services.router import DEFAULT_POLICY


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=200)
    args = parser.parse_args()
    creds = Path(tempfile.mkdtemp()) / "credentials"
    credentials.init_for_run(creds)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = credentials.router_config_for(creds, config_file=DEFAULT_POLICY, listen=[endpoint])
    with zenoh.open(router), ZenohBus(endpoint, "rig1", "allocator", creds) as bus, \
            zenoh.open(credentials.client_config_for(creds, "viewer", endpoint)) as viewer:
        bus.subscribe(keys.CONTROL_COMMAND, Inbox("allocator"))
        bus.declare_alive()
        key = keys.health("rig1", "allocator")
        while not [r for r in viewer.get(key, timeout=5.0) if r.ok is not None]:
            pass  # the queryable is known to the router once a get is answered
        times = []
        for _ in range(args.queries):
            start = time.perf_counter()
            replies = [r for r in viewer.get(key, timeout=5.0) if r.ok is not None]
            times.append(time.perf_counter() - start)
            assert len(replies) == 1
    times.sort()
    p99 = times[min(len(times) - 1, int(0.99 * len(times)))]
    print(f"health query round trip over {args.queries}: median "
          f"{statistics.median(times) * 1e3:.2f} ms, p99 {p99 * 1e3:.2f} ms, max "
          f"{times[-1] * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
