"""Closed-loop timing over a real zenoh router: sample-block-to-drive latency, late commands,
and the machine's own stalls beside them.

Run: .venv/bin/python bench/control_loop.py [--revs N] [--rpm 600 6000] [--quick]
(the in-process per-revolution work is ``bench/control_micro.py``)

Real processes on loopback (``meshguard.services.procs``): ``meshguard router``, then ``run
allocator``,
``run controller --mode adaptive`` and ``run plant --speed 1`` (paced), all with one TOML
``--config``. This process subscribes to ``sensor/accel``, ``control/command``,
``actuator/drive`` and ``control/state``; its callbacks only stamp the arrival and keep the
payload, decoded after the run (``loop_observer``), so that observing costs the 2-core
machine little. Per revolution i, ``latency.latency_series`` gives the time from the plant's
``t_ns`` of the last block of i to the arrival here of the drive computed from i
(``rev = i + 1 + delay_revs``; its ``command_seq`` checked against the command's), split at
the command's and the allocator state's ``t_ns``. Late commands come from the plant
(``sensor/info`` ``late_drives`` at the start and the end of the measured window) and from the
controller (``ControllerState.late``); the machine's stalls from ``time.sleep(1 ms)``
overshoot in a thread meanwhile (``stall_probe``). ``--blas-threads 1`` repeats the runs with
OPENBLAS/OMP/MKL_NUM_THREADS=1 in the services' environment.

Nothing here asserts on wall-clock time: it prints figures and whether the goals are met.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh
from latency import latency_series, pacing
from loop_observer import Observer, query_info
from loop_report import BusResult, bus_section, dump
from report import header
from stall_probe import StallStats, ThreadStallProbe

from meshguard.common.config import load as load_config
from meshguard.common.transport import credentials
from meshguard.services import procs

RIG = "bench"
NAN = float("nan")


class Children:
    """The services of one run, each logging to ``logdir/<name>.log``."""

    def __init__(self, logdir: Path, blas_threads: str) -> None:
        self.logdir = logdir
        self.env = dict(os.environ)
        if blas_threads != "default":  # an idle OpenBLAS worker spins between small matmuls
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                self.env[var] = blas_threads
        self.procs: dict[str, subprocess.Popen[Any]] = {}
        self.killed: set[str] = set()

    def start(self, name: str, *args: str) -> None:
        with open(self.logdir / f"{name}.log", "wb") as log:
            self.procs[name] = procs.start(args, stdout=log, stderr=subprocess.STDOUT,
                                           env=self.env)

    def check(self) -> None:
        """Raise if a service has exited."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise RuntimeError(f"{name} exited early ({procs.exit_reason(proc.returncode)})"
                                   f"; log {self.logdir / name}.log:\n" + self.tail(name))

    def tail(self, name: str, n: int = 15) -> str:
        with contextlib.suppress(OSError):
            return "\n".join((self.logdir / f"{name}.log").read_text(
                errors="replace").splitlines()[-n:])
        return "(no log)"

    def stop(self) -> None:
        """The services (SIGTERM, 10 s, SIGKILL), then the router."""
        for group in ([n for n in self.procs if n != "router"], ["router"]):
            killed = procs.stop(self.procs[n] for n in group if n in self.procs)
            self.killed |= {n for n in group if n in self.procs and self.procs[n] in killed}

    def shutdown(self) -> list[tuple[str, int | None, bool]]:
        return [(n, p.returncode, n in self.killed) for n, p in self.procs.items()]

    def cpu_s(self) -> dict[str, float | None]:
        """User + system CPU seconds of each service and of this process (Linux /proc)."""
        return {"bench": cpu_seconds(), **{n: cpu_seconds(p.pid) for n, p in self.procs.items()}}

    def warnings(self, limit: int = 3) -> list[str]:
        """Per service: the count of warning/error lines and the first distinct few."""
        out = []
        for name in self.procs:
            lines = self.tail(name, n=10**9).splitlines()
            bad = [ln for ln in lines if " WARNING " in ln or " ERROR " in ln or "Traceback" in ln]
            seen: list[str] = []
            for msg in (ln.split("] ", 1)[-1][:140] for ln in bad):
                if len(seen) < limit and all(not s.startswith(msg[:40]) for s in seen):
                    seen.append(msg)
            if bad:
                out.append(f"{name}: {len(bad)} warning/error lines, e.g. " + " | ".join(seen))
        return out


def cpu_seconds(pid: int | None = None) -> float | None:
    try:
        stat = Path(f"/proc/{pid or 'self'}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_until(cond: Callable[[], bool], children: Children, timeout_s: float, what: str,
               note: Callable[[], None] = lambda: None) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        children.check()
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what} within {timeout_s:.0f} s")
        note()
        time.sleep(0.1)  # polling this process's own observer, which the callbacks fill


def bus_run(rpm: float, revs: int, workdir: Path, progress: Callable[[str], None],
            blas_threads: str = "default") -> BusResult:
    """One closed-loop run at ``rpm``: ``revs`` revolutions measured after a warm-up."""
    port = procs.free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg_path = workdir / f"bench_{rpm:g}rpm.toml"
    cfg_path.write_text(f'rig = "{RIG}"\n\n[gear]\nspeed_rpm = {float(rpm)!r}\n'
                        f'samples_per_rev = 512\n\n[bus]\nrouter_endpoint = "{endpoint}"\n'
                        f'\n[controller]\nmode = "adaptive"\n')
    cfg = load_config(cfg_path)
    g = cfg.gear
    spr, block, delay = g.samples_per_rev, cfg.plant.block_samples, cfg.controller.delay_revs
    warmup = max(20, math.ceil(2.0 * g.shaft_hz))
    margin = max(200, math.ceil(10.0 * g.shaft_hz))
    logdir = workdir / f"{rpm:g}rpm-blas-{blas_threads}"
    logdir.mkdir(exist_ok=True)
    creds = logdir / "credentials"  # a fresh set for each run, as `meshguard up` makes
    credentials.init(creds, force=True)
    common = ("--config", str(cfg_path), "--router", endpoint, "--credentials", str(creds))
    children = Children(logdir, blas_threads)
    obs = Observer(spr, block)
    t_start, load0 = time.monotonic(), os.getloadavg()[0]
    info_start = info_end = None
    stalls = StallStats((NAN, NAN, NAN), 0, 0)
    probe: ThreadStallProbe | None = None
    end_rev = warmup + revs + delay  # the drive computed from the last measured revolution
    try:
        children.start("router", "router", "--listen", endpoint, "--credentials", str(creds))
        if not procs.wait_for_port("127.0.0.1", port, timeout_s=20.0,
                                   alive=lambda: children.procs["router"].poll() is None):
            children.check()
            raise RuntimeError(f"the router did not come up on {endpoint}")
        with zenoh.open(credentials.client_config_for(creds, "viewer", endpoint)) as session:
            subs = obs.subscribe(session, RIG)
            children.start("allocator", "run", "allocator", *common)
            children.start("controller", "run", "controller", *common, "--mode", "adaptive")
            missing = procs.wait_alive(session, {(RIG, "allocator"), (RIG, "controller")},
                                       timeout_s=60.0, check=children.check)
            if missing:
                raise RuntimeError(f"not alive after 60 s: {sorted(missing)}")
            probe = ThreadStallProbe().start()
            children.start("plant", "run", "plant", *common, "--speed", "1",
                           "--revs", str(warmup + revs + 3 + margin))
            wait_until(lambda: obs.latest_rev("accel") >= warmup, children, 60.0,
                       f"plant not through warm-up ({warmup} revs)")
            info_start = query_info(session, RIG)
            cpu0, t0 = children.cpu_s(), time.monotonic()
            last_note = [t0]

            def note() -> None:
                if time.monotonic() - last_note[0] > 30.0:
                    last_note[0] = time.monotonic()
                    progress(f"  {rpm:g} RPM: plant at rev {obs.latest_rev('accel')} of "
                             f"{warmup + revs} ({time.monotonic() - t_start:.0f} s)")
            wait_until(lambda: obs.latest_rev("drive") >= end_rev
                       or obs.latest_rev("accel") >= end_rev + 3, children,
                       1.5 * (revs + 10) / g.shaft_hz + 60.0, f"no drive for rev {end_rev}",
                       note)
            cpu1, t1 = children.cpu_s(), time.monotonic()
            info_end = query_info(session, RIG)
            time.sleep(0.3)  # the last states and drives in flight
            stalls, probe = probe.finish(), None
            for sub in subs:
                sub.undeclare()
    finally:
        if probe is not None:
            probe.finish()
        children.stop()
    obs.finish()

    window = range(warmup, warmup + revs)
    states = obs.states
    s_first = states.get(warmup - 1) or states.get(warmup)
    s_last = states.get(warmup + revs - 1) or (states[max(states)] if states else None)
    final = states[max(states)] if states else None
    lo, hi = warmup, end_rev + 1
    cpu = {n: 100.0 * (c1 - c0) / (t1 - t0) for n, c0 in cpu0.items()
           if c0 is not None and (c1 := cpu1.get(n)) is not None and t1 > t0}
    return BusResult(
        rpm=rpm, blas_threads=blas_threads, fs_hz=g.fs_hz, blocks_per_s=g.fs_hz / block,
        budget_ms=(spr + block) / g.fs_hz * 1e3, warmup=warmup, revs=revs,
        series=latency_series(obs.stamps(), window, drive_offset=1 + delay),
        plant_late_window=(info_end.late_drives - info_start.late_drives
                           if info_end and info_start else None),
        plant_late_total=info_end.late_drives if info_end else None,
        plant_rejected=info_end.rejected if info_end else None,
        plant_revs_run=info_end.next_index // spr if info_end else None,
        ctl_late_window=s_last.late - s_first.late if s_first and s_last else None,
        ctl_late_total=final.late if final else None,
        ctl_gaps_window=s_last.gaps - s_first.gaps if s_first and s_last else None,
        ctl_gaps_total=final.gaps if final else None,
        ctl_mode=final.mode if final else "?", ctl_diverged=bool(final and final.diverged),
        cost_first_last=(s_first.cost if s_first else NAN, s_last.cost if s_last else NAN),
        obs_gaps_window=sum(lo <= r < hi for r in obs.gap_revs),
        watchdog_window=sum(lo <= r < hi for r in obs.watchdog_revs),
        observer=obs, stalls=stalls, cpu_percent=cpu, load_avg=(load0, os.getloadavg()[0]),
        drive_rev_offset=1 + delay,
        pacing=pacing(obs.last_block, window, period_ms=1e3 * spr / g.fs_hz),
        shutdown=children.shutdown(), warnings=children.warnings(),
        wall_s=time.monotonic() - t_start)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--revs", type=int, help="revolutions measured at every speed "
                        "(default: 10000 at 6000 RPM, 2000 at 600 RPM)")
    parser.add_argument("--rpm", type=float, nargs="+", default=[600.0, 6000.0],
                        help="shaft speeds (600 6000)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 300 revs each")
    parser.add_argument("--dump", metavar="DIR", help="save each run's per-revolution "
                        "times as DIR/control_loop_<rpm>_<blas>.npz")
    parser.add_argument("--blas-threads", nargs="+", default=["default"], metavar="N",
                        help="run once per value: 'default' leaves the services' environment "
                             "alone, a number sets OPENBLAS/OMP/MKL_NUM_THREADS for them")
    args = parser.parse_args(argv)

    def revs_for(rpm: float) -> int:
        if args.revs is not None:
            return int(args.revs)
        return 300 if args.quick else 10_000 if rpm > 600 else 2000

    def progress(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def on_sigterm(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    print(header("MeshGuard control-loop bench"), flush=True)
    try:
        results = []
        sys.setswitchinterval(0.0005)  # bound GIL hand-over delays for the receive stamps
        with tempfile.TemporaryDirectory(prefix="meshguard-bench-") as tmp:
            for rpm in args.rpm:
                for blas in args.blas_threads:
                    n = revs_for(rpm)
                    progress(f"{rpm:g} RPM, BLAS threads {blas}, {n} revolutions paced "
                             f"(~{n / (rpm / 60):.0f} s) …")
                    results.append(bus_run(rpm, n, Path(tmp), progress, blas))
                    if args.dump:
                        dump(results[-1], Path(args.dump))
                    progress(f"  {results[-1].label} done in {results[-1].wall_s:.0f} s")
        print(bus_section(results), flush=True)
    except KeyboardInterrupt:
        print("interrupted: all processes stopped", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
