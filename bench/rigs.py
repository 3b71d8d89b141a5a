"""How many rigs one machine runs in real time: ``meshguard up --rigs N`` for a while, per N.

For each N it starts ``meshguard up --rigs N`` (plants paced at ``--speed``× real time,
adaptive control, the cracked scenario with a fault onset, no dashboard or exporter), and
while it runs samples every child's CPU time and resident memory from ``/proc`` and listens,
as the viewer, to every rig's ``control/state`` and ``monitor/metrics``. At the end it
reports, per N:

- CPU per service (% of one core, median over the rigs) and the machine's total;
- late commands (the controller's ``late``: a command computed after the samples of the
  revolution it was addressed to were already waiting) and drives the plants got late
  (``sensor/info``'s ``late_drives``, warm-up included), per minute;
- dropped blocks (the controller's ``gaps``: revolutions it could not complete);
- the monitor's lag (revolutions between the plant's last block and the monitor's last
  metrics: a monitor falling behind) at the end;
- memory growth: every child's resident memory, first → last sample (MB, summed);
- the busiest process (the one that saturates first: the highest CPU of one process) and
  the machine's own stalls meanwhile (``time.sleep(1 ms)`` overshoot in a thread here).

A run **holds real time** when no command was late, no block dropped and the monitor's lag
stayed under ``--max-lag`` revolutions. Without ``--all`` the sweep stops at the first N
that does not.

    .venv/bin/python bench/rigs.py [--rigs 1,2,4,8,16] [--duration-s 600] [--warmup-s 30]
        [--speed 1] [--all] [--json FILE]

The figures are this machine's with whatever else runs on it (the header prints the load).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import header, table  # noqa: E402
from stall_probe import ThreadStallProbe  # noqa: E402

from meshguard.common.transport.credentials import open_session_as  # noqa: E402
from meshguard.common.wire import keys  # noqa: E402
from meshguard.common.wire.messages import (  # noqa: E402
    ControllerState,
    MessageError,
    Metrics,
    SampleBlock,
    SensorInfo,
    decode,
    decode_any,
)
from meshguard.services import procs  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 1e6
SAMPLE_S = 5.0


def cpu_and_rss(pid: int) -> tuple[float, float] | None:
    """(CPU seconds so far, resident MB) of ``pid`` from /proc, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        rss_pages = int(Path(f"/proc/{pid}/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK, rss_pages * PAGE_MB


@dataclass
class Listener:
    """The last state of every rig, as the viewer hears it (zenoh callback thread)."""

    controller: dict[str, ControllerState] = field(default_factory=dict)
    metrics_rev: dict[str, int] = field(default_factory=dict)
    block_rev: dict[str, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            msg = decode_any(sample.payload.to_bytes(), key=key)
        except MessageError:
            return
        with self.lock:
            if isinstance(msg, ControllerState):
                self.controller[msg.rig] = msg
            elif isinstance(msg, Metrics):
                self.metrics_rev[msg.rig] = msg.rev
            elif isinstance(msg, SampleBlock):
                spr = msg.samples_per_rev
                self.block_rev[msg.rig] = (msg.first_index + msg.n - 1) // spr


def late_drives(session: zenoh.Session, rigs: list[str]) -> int:
    """Drives the plants of ``rigs`` got after their revolution had begun (sensor/info)."""
    total = 0
    for rig in rigs:
        for reply in session.get(keys.topic(rig, keys.SENSOR_INFO), timeout=5.0):
            if reply.ok is not None:
                with contextlib.suppress(MessageError):
                    total += decode(reply.ok.payload.to_bytes(), SensorInfo).late_drives
    return total


@dataclass
class Result:
    """What one run of N rigs measured (see the module docstring)."""

    rigs: int
    elapsed_s: float
    cpu_pct: dict[str, float]  # service → % of one core, median over the rigs
    cpu_total_pct: float
    late_per_min: float
    late_drives_per_min: float
    gaps: int
    monitor_lag_revs: int
    rss_mb: tuple[float, float]  # every child's resident memory summed, first → last
    heard: int  # rigs whose controller state was heard
    busiest: tuple[str, float]  # "service of rig" with the highest CPU %, and that %
    stalls: str  # the machine's sleep(1 ms) overshoot meanwhile
    holds: bool = False

    def judge(self, max_lag: int) -> None:
        self.holds = (self.late_per_min == 0 and self.gaps == 0 and self.heard == self.rigs
                      and self.monitor_lag_revs <= max_lag)


def run_rigs(n: int, duration_s: float, speed: float, work: Path, warmup_s: float,
             block_samples: int) -> Result:
    """One ``meshguard up --rigs n``: ``warmup_s`` once every service is up (imports, the
    monitor's first windows, the baseline), then ``duration_s`` measured."""
    endpoint = f"tcp/127.0.0.1:{procs.free_port()}"
    creds = work / f"creds-{n}"
    cfg = work / f"rigs-{n}.toml"
    cfg.write_text(f'[monitor]\ndata_dir = "{work / f"data-{n}"}"\n'
                   f'[plant]\nblock_samples = {block_samples}\n')
    up = procs.start(["up", "--router", endpoint, "--config", str(cfg), "--credentials",
                      str(creds), "--rigs", str(n), "--speed", str(speed), "--scenario",
                      "cracked", "--fault-onset-rev", "100", "--control", "adaptive",
                      "--no-dashboard", "--no-exporter"],
                     stdout=subprocess.PIPE, stderr=(work / f"up-{n}.log").open("w"), text=True)
    rigs = [f"rig{i}" for i in range(1, n + 1)]
    listener = Listener()
    router_up = threading.Event()

    def read_stdout() -> None:
        assert up.stdout is not None
        for line in up.stdout:
            if line.startswith("router up:"):
                router_up.set()

    threading.Thread(target=read_stdout, daemon=True).start()
    try:
        stop = threading.Event()
        if not router_up.wait(60):
            raise RuntimeError(f"meshguard up did not start its router (see {work}/up-{n}.log)")
        session = open_session_as("status", endpoint, creds, stop=stop,
                                  log=logging.getLogger("bench"), timeout_s=60)
        for topic in (keys.CONTROL_STATE, keys.MONITOR_METRICS, keys.SENSOR_ACCEL):
            session.declare_subscriber(keys.topic("*", topic), listener.on_sample)
        wanted = {(rig, s) for rig in rigs for s in ("plant", "allocator", "controller",
                                                     "monitor")}
        if procs.wait_alive(session, wanted, timeout_s=120):
            raise RuntimeError(f"{n} rigs did not all come up within 120 s")
        children = {(a.rig, a.service): a.pid for a in procs.alive(session, "*", timeout_s=5)}
        stop.wait(warmup_s)
        with listener.lock:
            late_before = sum(s.late for s in listener.controller.values())
            gaps_before = sum(s.gaps for s in listener.controller.values())
        first: dict[tuple[str, str], tuple[float, float]] = {}
        last: dict[tuple[str, str], tuple[float, float]] = {}
        probe = ThreadStallProbe().start()
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration_s and up.poll() is None:
            for who, pid in children.items():
                reading = cpu_and_rss(pid)
                if reading is not None:
                    first.setdefault(who, reading)
                    last[who] = reading
            time.sleep(min(SAMPLE_S, max(0.0, duration_s - (time.monotonic() - t0))))
        elapsed = time.monotonic() - t0
        stalls = probe.finish().text()
        late_plant = late_drives(session, rigs)
        with listener.lock:
            states = dict(listener.controller)
            lag = [listener.block_rev.get(r, 0) - listener.metrics_rev.get(r, 0) for r in rigs]
        session.close()
    finally:
        up.send_signal(signal.SIGTERM)
        try:
            up.wait(timeout=60)
        except subprocess.TimeoutExpired:
            up.kill()
    cpu: dict[str, list[float]] = defaultdict(list)
    per_process = {who: 100.0 * (last[who][0] - first[who][0]) / elapsed for who in last}
    for who, pct in per_process.items():
        cpu[who[1]].append(pct)
    busiest = max(per_process, key=lambda who: per_process[who], default=("", ""))
    return Result(
        rigs=n, elapsed_s=elapsed,
        cpu_pct={s: statistics.median(v) for s, v in sorted(cpu.items())},
        cpu_total_pct=sum(sum(v) for v in cpu.values()),
        late_per_min=60.0 * (sum(s.late for s in states.values()) - late_before) / elapsed,
        late_drives_per_min=60.0 * late_plant / (elapsed + warmup_s),
        gaps=sum(s.gaps for s in states.values()) - gaps_before,
        monitor_lag_revs=max(lag, default=0),
        rss_mb=(sum(v[1] for v in first.values()), sum(v[1] for v in last.values())),
        heard=len(states), stalls=stalls,
        busiest=(f"{busiest[1]} of {busiest[0]}", per_process.get(busiest, 0.0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rigs", default="1,2,4,8,16", help="values of N (1,2,4,8,16)")
    parser.add_argument("--duration-s", type=float, default=600.0, help="per N (600)")
    parser.add_argument("--speed", type=float, default=1.0, help="× real time (1)")
    parser.add_argument("--warmup-s", type=float, default=30.0,
                        help="not measured, once every service is up (30)")
    parser.add_argument("--block-samples", type=int, default=64,
                        help="samples per sensor block (plant.block_samples, 64); 128 "
                             "halves the messages, measured: -15 %% CPU per service")
    parser.add_argument("--max-lag", type=int, default=20,
                        help="monitor lag (revolutions) still counted as keeping up (20)")
    parser.add_argument("--all", action="store_true", help="go on past the first failure")
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = parser.parse_args()
    print(header(f"meshguard up --rigs N, {args.duration_s:g} s each at {args.speed:g}×, "
                 f"blocks of {args.block_samples}"))
    work = Path(tempfile.mkdtemp(prefix="meshguard-rigs-"))
    results = []
    try:
        for n in (int(v) for v in args.rigs.split(",")):
            result = run_rigs(n, args.duration_s, args.speed, work, args.warmup_s,
                              args.block_samples)
            result.judge(args.max_lag)
            results.append(result)
            print(f"  N = {n}: {json.dumps(dataclasses.asdict(result))}", flush=True)
            if not result.holds and not args.all:
                break
    finally:
        shutil.rmtree(work, ignore_errors=True)
    services = sorted({s for r in results for s in r.cpu_pct})
    rows = [[str(r.rigs), *(f"{r.cpu_pct.get(s, 0):.1f}" for s in services),
             f"{r.cpu_total_pct:.0f}", f"{r.late_per_min:.1f}", f"{r.late_drives_per_min:.1f}",
             str(r.gaps), str(r.monitor_lag_revs), f"{r.rss_mb[0]:.0f} → {r.rss_mb[1]:.0f}",
             "yes" if r.holds else "NO"] for r in results]
    print(table(rows, ["N", *(f"{s} %" for s in services), "total %", "late/min",
                       "late drives/min", "gaps", "monitor lag", "RSS MB", "real time"]))
    for r in results:
        print(f"  N = {r.rigs}: busiest process {r.busiest[0]} at {r.busiest[1]:.0f} % of a "
              f"core; {r.stalls}")
    if args.json:
        Path(args.json).write_text(json.dumps([dataclasses.asdict(r) for r in results],
                                              indent=1))


if __name__ == "__main__":
    main()
