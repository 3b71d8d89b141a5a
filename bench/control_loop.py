"""Closed-loop timing: per-revolution controller work, sample-block-to-drive latency over a
real zenoh router, late commands, and the machine's own stalls beside them.

Run: .venv/bin/python bench/control_loop.py [--revs N] [--rpm 600 6000] [--quick]

1. In-process, synthetic closed loop (no bus): the controller's per-revolution work — sensor
   fusion, ``revolution_coefficients``, ``HarmonicController.update``, building and encoding
   the ``ControlCommand`` — timed per revolution, next to baselines computing the coefficients
   with a numpy FFT per revolution and with a pure-Python projection loop (same process,
   interleaved revolution by revolution so that machine noise hits all alike).
2. Real processes on loopback: ``meshguard router``, then ``run allocator``, ``run controller
   --mode adaptive`` and ``run plant --speed 1`` (paced), all with one TOML ``--config``. This
   process subscribes to ``sensor/accel``, ``control/command``, ``actuator/drive`` and
   ``control/state``; its callbacks only stamp the arrival (``time.time_ns``) and keep the
   payload, decoded with ``common.messages`` after the run (headers kept) so that observing
   costs the 2-core machine little. Per revolution i it measures the time from the plant's
   ``t_ns`` of the last block of i to the arrival here of the drive computed from i
   (``rev = i + 1 + delay_revs``; its ``command_seq`` is checked against the command's), split
   at the command's and the allocator state's ``t_ns``. ``--blas-threads 1`` repeats the runs
   with OPENBLAS/OMP/MKL_NUM_THREADS=1 in the services' environment (an idle OpenBLAS worker
   thread spins between the plant's small matmuls).
3. Late commands from the plant (``sensor/info`` ``late_drives``, queried at the start and the
   end of the measured window) and from the controller (``ControllerState.late``).
4. ``time.sleep(0.001)`` overshoot measured meanwhile (a thread of this process during the bus
   runs; a separate process during part 1, where a thread would compete for the GIL with the
   timed loop).

Nothing here asserts on wall-clock time: it prints figures and whether the goals are met.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import multiprocessing as mp
import os
import platform
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common import harmonic_control as hc
from common import keys, sensors
from common.bus import Inbox, NumberedPublisher, Received, client_config
from common.config import Config, override
from common.config import load as load_config
from common.messages import (
    ActuatorDrive,
    AllocatorState,
    ControlCommand,
    ControllerState,
    MessageError,
    SampleBlock,
    SensorInfo,
    decode,
    decode_any,
)
from common.revolution import AssemblerState, Revolution, feed

ROOT = Path(__file__).resolve().parent.parent
RIG = "bench"
P99_GOAL_MS = 5.0
LATE_GOAL_FRACTION = 1e-3  # above 600 RPM
GOAL_REVS = 10_000
STOP_TIMEOUT_S = 10.0
NAN = float("nan")


# ---------------------------------------------------------------------------------------------
# Pure helpers: percentile tables


def summarize(values: Iterable[float]) -> tuple[float, float, float]:
    """(median, p99, max) of ``values``; NaNs when empty."""
    a = np.asarray(list(values) if not isinstance(values, (np.ndarray, array)) else values,
                   dtype=np.float64)
    if a.size == 0:
        return NAN, NAN, NAN
    return float(np.median(a)), float(np.percentile(a, 99)), float(a.max())


def fmt_stats(stats: tuple[float, float, float], digits: int = 2) -> str:
    """``median / p99 / max`` with ``digits`` decimals."""
    return " / ".join("–" if math.isnan(v) else f"{v:.{digits}f}" for v in stats)


def table(rows: Sequence[Sequence[str]], header: Sequence[str], indent: str = "  ") -> str:
    """A left-aligned first column and right-aligned others."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = []
    for r in [header, *rows]:
        cells = [str(r[0]).ljust(widths[0])] + [str(c).rjust(w)
                                                for c, w in zip(r[1:], widths[1:], strict=True)]
        lines.append(indent + "  ".join(cells).rstrip())
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Machine stalls: time.sleep(1 ms) overshoot


def sleep_overshoot_loop(keep_going: Callable[[], bool], out: array) -> None:
    """Append the overshoot (s) of successive ``time.sleep(0.001)`` calls to ``out``."""
    clock = time.perf_counter
    while keep_going():
        t0 = clock()
        time.sleep(0.001)
        out.append(clock() - t0 - 0.001)


@dataclass
class StallStats:
    ms: tuple[float, float, float]  # median, p99, max overshoot
    count: int
    over_5ms: int

    def text(self) -> str:
        return (f"sleep(1 ms) overshoot median {self.ms[0]:.2f} / p99 {self.ms[1]:.2f} / max "
                f"{self.ms[2]:.1f} ms ({self.count} sleeps, {self.over_5ms} over 5 ms)")


def stall_stats(overshoot_s: array) -> StallStats:
    ms = np.frombuffer(overshoot_s, dtype=np.float64) * 1e3 if len(overshoot_s) else np.zeros(0)
    return StallStats(summarize(ms), int(ms.size), int(np.sum(ms > 5.0)))


class ThreadStallProbe:
    """The sleep-overshoot loop in a background thread of this process."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._out = array("d")
        self._thread = threading.Thread(
            target=sleep_overshoot_loop, args=(lambda: not self._stop.is_set(), self._out),
            name="stall-probe", daemon=True)

    def start(self) -> ThreadStallProbe:
        self._thread.start()
        return self

    def finish(self) -> StallStats:
        self._stop.set()
        self._thread.join()
        return stall_stats(self._out)


def _probe_process(stop: Any, conn: Any) -> None:
    out = array("d")
    conn.send("ready")
    sleep_overshoot_loop(lambda: not stop.is_set(), out)
    conn.send(out.tobytes())


class ProcessStallProbe:
    """The sleep-overshoot loop in a separate (spawned) process: no GIL shared with us."""

    def __init__(self) -> None:
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_probe_process, args=(self._stop, child), daemon=True)

    def start(self) -> ProcessStallProbe:
        self._proc.start()
        if not self._conn.poll(30.0):
            raise RuntimeError("stall probe process did not start")
        self._conn.recv()
        return self

    def finish(self) -> StallStats:
        self._stop.set()
        data = self._conn.recv() if self._conn.poll(10.0) else b""
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        out = array("d")
        out.frombytes(data)
        return stall_stats(out)


# ---------------------------------------------------------------------------------------------
# 1. Per-revolution controller work, in process


def coefficients_rfft(error: np.ndarray, orders: np.ndarray, spr: int,
                      theta_start: float) -> np.ndarray:
    """Baseline: a full real FFT of the revolution, bins ``orders`` picked and referred."""
    spectrum = np.fft.rfft(error)
    return (2.0 / spr) * spectrum[orders] * np.exp(-1j * orders * theta_start)


def coefficients_python(error: np.ndarray, orders: Sequence[int], spr: int,
                        theta_start: float) -> np.ndarray:
    """Baseline: the projection ``(2/spr) Σ ε_k e^{−jnθ_k}`` as a pure-Python loop."""
    e = error.tolist()
    out = []
    for n in orders:
        re = im = 0.0
        step = 2.0 * math.pi * n / spr
        phase0 = n * theta_start
        for k, x in enumerate(e):
            a = phase0 + step * k
            re += x * math.cos(a)
            im += x * math.sin(a)
        out.append(complex(2.0 * re / spr, -2.0 * im / spr))
    return np.array(out)


class _NullPut:
    """Stands in for a zenoh publisher: keeps the byte count."""

    def __init__(self) -> None:
        self.bytes = 0

    def put(self, payload: bytes) -> None:
        self.bytes += len(payload)


class _NullBus:
    """Enough of :class:`common.bus.Bus` for ``ControllerNode``: publishers encode, nothing
    is sent."""

    rig = RIG

    def publisher(self, topic: str, *, control: bool) -> NumberedPublisher:
        return NumberedPublisher(_NullPut(), self.rig)  # type: ignore[arg-type]

    def subscribe(self, topic: str, inbox: Inbox, *, rig: str | None = None) -> None:
        pass

    def declare_alive(self) -> None:
        pass


@dataclass
class Loop:
    """One synthetic closed loop's controller state and timings (µs)."""

    name: str
    state: Any = None
    seq: int = 0
    times_us: list[float] = field(default_factory=list)


def micro_benchmark(n_revs: int, py_every: int = 5, warmup: int = 50) -> str:
    """Part 1; returns the printed section."""
    from services.allocator.service import AllocatorNode
    from services.controller.service import ControllerNode

    cfg = override(Config(), rig=RIG)
    g, c = cfg.gear, cfg.controller
    spr, orders = g.samples_per_rev, c.orders
    orders_arr = np.asarray(orders)
    grav = cfg.sensors.gravity_m_per_s2
    gain = sensors.torsional_gain(g.sensor_radius_m, g.pitch_radius_m, g.pressure_angle_deg)
    path = hc.model_secondary_path(orders, mass_kg=g.mass_kg, damping_ratio=g.damping_ratio,
                                   k0_n_per_m=g.k0_n_per_m, shaft_hz=g.shaft_hz, fs=g.fs_hz,
                                   measurement="bandlimited")
    law = hc.HarmonicController(orders=orders, step_size=c.step_size, leakage=c.leakage,
                                delay_revs=c.delay_revs)
    # the synthetic plant: per order E = D + G·C_applied, plus white noise on each sensor
    disturbance = np.array([0.5 * np.exp(0.3j), 0.2 * np.exp(-1.1j), 0.1 * np.exp(2.0j)])
    disturbance = np.resize(disturbance, len(orders))
    k = np.arange(spr)
    theta0 = 2 * np.pi * k / spr
    basis = np.exp(1j * np.outer(orders_arr, theta0))
    trig = sensors.sensor_trig(theta0)
    centre_x = 0.05 * np.sin(theta0)
    centre_y = 0.05 * np.cos(theta0)
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 0.05, (64, 3, spr))

    def readings(applied: np.ndarray, rev: int) -> np.ndarray:
        x = np.real((disturbance + path * applied) @ basis)
        out = sensors.readings(trig, gain * x, centre_x, centre_y, grav)
        return out + noise[rev % len(noise)]

    def pipeline(loop: Loop, samples: np.ndarray, angle: float, rev: int,
                 coefficients: Callable[[np.ndarray, float], np.ndarray]) -> bytes:
        """What ControllerNode.on_revolution does for the command, with a chosen projection."""
        theta = angle + 2 * np.pi * np.arange(spr) / spr
        torsional, _, _ = sensors.fuse(sensors.sensor_trig(theta), samples, grav)
        error = torsional / gain
        coeffs = coefficients(error, angle)
        hc.revolution_cost(error)
        loop.state = law.update(loop.state, coeffs)
        cmd = loop.state.command
        payload = ControlCommand(rig=RIG, seq=loop.seq, apply_from_rev=rev + 1 + c.delay_revs,
                                 orders=orders, w_n=cmd.real.copy(), v_n=-cmd.imag,
                                 mode="adaptive").encode()
        loop.seq += 1
        return payload

    def lib(e: np.ndarray, a: float) -> np.ndarray:
        return hc.revolution_coefficients(e, orders, spr=spr, theta_start=a)

    def fft(e: np.ndarray, a: float) -> np.ndarray:
        return coefficients_rfft(e, orders_arr, spr, a)

    def py(e: np.ndarray, a: float) -> np.ndarray:
        return coefficients_python(e, orders, spr, a)

    loops = {name: Loop(name, law.initial_state(path)) for name in ("lib", "fft", "py")}
    node = ControllerNode(cfg, _NullBus())  # type: ignore[arg-type]
    node_loop = Loop("node")
    allocator = AllocatorNode(cfg, _NullBus())  # type: ignore[arg-type]
    alloc_loop = Loop("allocator")
    alloc_inbox = Inbox("bench-allocator")
    asm_loop = Loop("assemble")
    inbox = Inbox("bench")
    assembler = AssemblerState(spr)
    block = cfg.plant.block_samples
    coef_loops = {name: Loop(name) for name in ("lib", "fft", "py")}
    deviation = {"fft": 0.0, "py": 0.0}
    perf = time.perf_counter_ns
    order = random.Random(2)

    def allocate(item: Received) -> None:
        """The allocator's work per command: validate, synthesise, allocate, limit, publish."""
        cmd = alloc_inbox.decode(item, ControlCommand)
        if cmd is not None:
            allocator.on_command(cmd)

    def assemble(blocks: list[Received]) -> None:
        """The controller's input path for one revolution: validate each block, assemble."""
        for item in blocks:
            b = inbox.decode(item, SampleBlock)
            if b is not None:
                feed(assembler, b.first_index, b.angle_rad, b.samples)

    for rev in range(n_revs + warmup):
        record = rev >= warmup
        angle = 2 * np.pi * rev
        inputs = {name: readings(loop.state.applied, rev) for name, loop in loops.items()}
        node_samples = readings(node.control.law.applied, rev)
        blocks = [Received("k", SampleBlock(
            rig=RIG, seq=rev * (spr // block) + j, first_index=rev * spr + j * block,
            fs_hz=g.fs_hz, samples_per_rev=spr, angle_rad=angle + 2 * np.pi * j * block / spr,
            samples=node_samples[:, j * block:(j + 1) * block]).encode())
            for j in range(spr // block)]
        ref_error = sensors.fuse(trig, inputs["lib"], grav)[0] / gain
        latest = loops["lib"].state.command
        command = Received("k", ControlCommand(
            rig=RIG, seq=rev, apply_from_rev=rev + 1 + c.delay_revs, orders=orders,
            w_n=latest.real.copy(), v_n=-latest.imag, mode="adaptive").encode())
        run_py = rev % py_every == 0

        work: list[tuple[Loop, Callable[..., object], tuple[Any, ...]]] = []
        for name, coef in (("lib", lib), ("fft", fft), ("py", py)):
            if name == "py" and not run_py:
                continue
            work.append((loops[name], pipeline, (loops[name], inputs[name], angle, rev, coef)))
            work.append((coef_loops[name], coef, (ref_error, angle)))
        work.append((node_loop, node.on_revolution, (Revolution(rev, node_samples, angle),)))
        work.append((asm_loop, assemble, (blocks,)))
        work.append((alloc_loop, allocate, (command,)))
        order.shuffle(work)  # a random order each revolution: no stage always follows another
        for loop, fn, fargs in work:
            t0 = perf()
            fn(*fargs)
            dt = perf() - t0
            if record:
                loop.times_us.append(dt / 1e3)
        if run_py and record:
            e_lib = lib(ref_error, angle)
            deviation["fft"] = max(deviation["fft"],
                                   float(np.max(np.abs(fft(ref_error, angle) - e_lib))))
            deviation["py"] = max(deviation["py"],
                                  float(np.max(np.abs(py(ref_error, angle) - e_lib))))

    med = {key: summarize(v.times_us)[0] for key, v in
           [*(("pipe-" + k, loop) for k, loop in loops.items()),
            *(("coef-" + k, loop) for k, loop in coef_loops.items())]}
    rows = []

    def row(label: str, loop: Loop, ratio_to: str | None = None) -> None:
        s = summarize(loop.times_us)
        ratio = "" if ratio_to is None else f"{s[0] / med[ratio_to]:.1f}×"
        rows.append((label, str(len(loop.times_us)), f"{s[0]:.1f}", f"{s[1]:.1f}",
                     f"{s[2]:.1f}", ratio))

    row("fusion + revolution_coefficients + update + encode", loops["lib"], "pipe-lib")
    row("  same with numpy rfft per revolution (baseline)", loops["fft"], "pipe-lib")
    row("  same with pure-Python projection (baseline)", loops["py"], "pipe-lib")
    row("ControllerNode.on_revolution (+ state msg, null bus)", node_loop)
    row("decode 8 SampleBlocks + assemble (revolution.feed)", asm_loop)
    row("allocator: decode command + on_command (null bus)", alloc_loop)
    row("coefficients only: revolution_coefficients", coef_loops["lib"], "coef-lib")
    row("coefficients only: numpy rfft (baseline)", coef_loops["fft"], "coef-lib")
    row("coefficients only: pure-Python loop (baseline)", coef_loops["py"], "coef-lib")
    lines = [
        f"1. Per-revolution controller work, in process, synthetic closed loop "
        f"({n_revs} revolutions after {warmup} warm-up;",
        f"   spr {spr}, orders {list(orders)}, μ {c.step_size}, delay_revs {c.delay_revs}; "
        f"pure-Python rows every {py_every}th revolution; stages interleaved in random order)",
        table(rows, ("stage", "revs", "median µs", "p99 µs", "max µs", "× ours")),
        f"  ratio baseline/ours (medians), whole update: numpy rfft "
        f"{med['pipe-fft'] / med['pipe-lib']:.2f}×, pure-Python "
        f"{med['pipe-py'] / med['pipe-lib']:.0f}×; coefficients alone: rfft "
        f"{med['coef-fft'] / med['coef-lib']:.2f}×, pure-Python "
        f"{med['coef-py'] / med['coef-lib']:.0f}×",
        f"  results agree: max |E_rfft − E_ours| = {deviation['fft']:.1e}, "
        f"|E_python − E_ours| = {deviation['py']:.1e} m/s²; controller node ends in mode "
        f"{node.policy.mode_for(node.control, n_revs)!r}, |C| = "
        f"{', '.join(f'{abs(v):.0f}' for v in node.control.law.command)} N",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# 2–4. Real processes over a real router


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path
    code: int | None = None
    killed: bool = False


def child_env(blas_threads: str) -> dict[str, str]:
    """This process's environment for a child; ``blas_threads`` other than "default" caps
    the BLAS/OpenMP thread pools (an idle OpenBLAS worker spins between small matmuls)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if blas_threads != "default":
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = blas_threads
    return env


def start_child(name: str, args: Sequence[str], logdir: Path, env: dict[str, str]) -> Child:
    log = logdir / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                                stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                env=env)
    return Child(name, proc, log)


def stop_children(children: Sequence[Child]) -> None:
    """SIGTERM each (in order), wait, kill on timeout."""
    for child in children:
        if child.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                child.killed = True
                child.proc.kill()
                child.proc.wait()
        child.code = child.proc.returncode


def log_summary(child: Child, limit: int = 3) -> str:
    """Warning/error counts of a child's log and its first few distinct messages."""
    try:
        lines = child.log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    bad = [ln for ln in lines if " WARNING " in ln or " ERROR " in ln or "Traceback" in ln]
    if not bad:
        return ""
    seen: list[str] = []
    for ln in bad:
        msg = ln.split("] ", 1)[-1][:140]
        key = msg[:40]
        if all(not s.startswith(key) for s in seen):
            seen.append(msg)
        if len(seen) >= limit:
            break
    return f"{child.name}: {len(bad)} warning/error lines, e.g. " + " | ".join(seen)


class Observer:
    """Subscriptions of the bench session. During the run the callbacks only stamp the
    arrival time and keep the raw payload (so that this process loads the machine as little
    as possible); :meth:`finish` decodes everything with ``common.messages`` and files it by
    revolution."""

    KINDS = ("accel", "command", "drive", "state")

    def __init__(self, spr: int, block: int) -> None:
        self.spr, self.block = spr, block
        self.raw: dict[str, list[tuple[int, bytes]]] = {k: [] for k in self.KINDS}
        self.first_block: dict[int, int] = {}  # rev → plant t_ns of its first block
        self.last_block: dict[int, tuple[int, int]] = {}  # rev → (t_ns, received ns)
        self.commands: dict[int, tuple[int, int, int]] = {}  # apply_from_rev → t_ns, recv, seq
        self.drives: dict[int, tuple[int, int]] = {}  # rev → (received ns, command_seq)
        self.states: dict[int, ControllerState] = {}  # rev → controller state
        self.duplicate_drives = 0
        self.watchdog_drives = 0
        self.clipped_drives = 0
        self.rejected = 0
        self.accel_gaps = 0
        self.gap_revs: list[int] = []  # rev of the block after each gap, once per lost block
        self.watchdog_revs: list[int] = []
        self.alloc_done: dict[int, int] = {}  # rev → t_ns of the AllocatorState (after the put)
        self._accel_seq: int | None = None

    def callback(self, kind: str) -> Callable[[zenoh.Sample], None]:
        append, clock = self.raw[kind].append, time.time_ns

        def on_sample(sample: zenoh.Sample) -> None:
            append((clock(), sample.payload.to_bytes()))
        return on_sample

    def latest_rev(self, kind: str) -> int:
        """Revolution of the newest sensor block or drive received so far (−1 for none)."""
        items = self.raw[kind]
        if not items:
            return -1
        payload = items[-1][1]
        with contextlib.suppress(MessageError):
            if kind == "accel":
                return decode(payload, SampleBlock).rev
            return decode(payload, ActuatorDrive).rev
        return -1

    def finish(self) -> None:
        """Decode and file everything received (call after the subscriptions are gone)."""
        for kind in self.KINDS:
            items, self.raw[kind] = self.raw[kind], []
            for recv, payload in items:
                try:
                    self._file(kind, recv, payload)
                except MessageError:
                    self.rejected += 1

    def _file(self, kind: str, recv: int, payload: bytes) -> None:
        if kind == "accel":
            b = decode(payload, SampleBlock)
            rev, offset = divmod(b.first_index, self.spr)
            if self._accel_seq is not None and b.seq > self._accel_seq + 1:
                self.accel_gaps += b.seq - self._accel_seq - 1
                self.gap_revs.extend([rev] * (b.seq - self._accel_seq - 1))
            self._accel_seq = b.seq
            if offset == 0:
                self.first_block[rev] = b.t_ns
            if offset + b.n == self.spr:
                self.last_block[rev] = (b.t_ns, recv)
        elif kind == "command":
            cmd = decode(payload, ControlCommand)
            self.commands.setdefault(cmd.apply_from_rev, (cmd.t_ns, recv, cmd.seq))
        elif kind == "drive":
            d = decode(payload, ActuatorDrive)
            if d.watchdog or d.command_seq < 0:
                self.watchdog_drives += 1
                self.watchdog_revs.append(d.rev)
                return
            self.clipped_drives += d.clipped
            if d.rev in self.drives:
                self.duplicate_drives += 1
            else:
                self.drives[d.rev] = (recv, d.command_seq)
        elif kind == "state":
            msg = decode_any(payload)
            if isinstance(msg, ControllerState):
                self.states[msg.rev] = msg
            elif isinstance(msg, AllocatorState) and not msg.watchdog:
                self.alloc_done.setdefault(msg.rev, msg.t_ns)


def query_info(session: zenoh.Session, timeout: float = 3.0) -> SensorInfo | None:
    for reply in session.get(keys.topic(RIG, keys.SENSOR_INFO), timeout=timeout):
        if reply.ok is not None:
            with contextlib.suppress(MessageError):
                return decode(reply.ok.payload.to_bytes(), SensorInfo)
    return None


def wait_alive(session: zenoh.Session, services: set[str], children: Sequence[Child],
               timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        found = {keys.parse_alive(str(r.ok.key_expr))[1]
                 for r in session.liveliness().get(keys.alive(RIG, "*"), timeout=1.0)
                 if r.ok is not None}
        if services <= found:
            return
        check_children(children)
        if time.monotonic() > deadline:
            raise RuntimeError(f"services {sorted(services - found)} not alive after "
                               f"{timeout:g} s")
        time.sleep(0.1)


def check_children(children: Sequence[Child], allow_done: str | None = None) -> None:
    for child in children:
        code = child.proc.poll()
        if code is not None and not (child.name == allow_done and code == 0):
            raise RuntimeError(f"{child.name} exited early with status {code}; log "
                               f"{child.log}:\n" + tail(child.log))


def tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def cpu_seconds(pid: int | None = None) -> float | None:
    """User + system CPU time of a process (Linux /proc), None if unavailable."""
    try:
        stat = Path(f"/proc/{pid or 'self'}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_snapshot(children: Sequence[Child]) -> dict[str, float | None]:
    return {"bench": cpu_seconds(), **{c.name: cpu_seconds(c.proc.pid) for c in children}}


@dataclass
class BusResult:
    rpm: float
    blas_threads: str
    fs_hz: float
    blocks_per_s: float
    budget_ms: float
    warmup: int
    revs: int
    ms: dict[str, np.ndarray]  # the latency series of the window, by name
    missing: int
    seq_mismatch: int
    plant_late_window: int | None
    plant_late_total: int | None
    plant_rejected: int | None
    plant_revs_run: int | None
    ctl_late_window: int | None
    ctl_late_total: int | None
    ctl_gaps_window: int | None
    ctl_gaps_total: int | None
    ctl_mode: str
    ctl_diverged: bool
    cost_first_last: tuple[float, float]
    obs_gaps_window: int
    watchdog_window: int
    observer: Observer
    stalls: StallStats
    cpu_percent: dict[str, float]
    load_avg: tuple[float, float]  # 1-min load average at the start and the end
    drive_rev_offset: int
    pacing: tuple[int, int, float]  # revs published < ½ period after the last, > 2 periods, max ms
    shutdown: list[tuple[str, int | None, bool]]
    warnings: list[str]
    wall_s: float

    @property
    def drive_offset(self) -> int:
        """Drive revolution minus the revolution its command was computed from."""
        return self.drive_rev_offset

    @property
    def label(self) -> str:
        blas = "" if self.blas_threads == "default" else f", BLAS {self.blas_threads} thr"
        return f"{self.rpm:g} RPM{blas}"

    @property
    def latency(self) -> np.ndarray:
        return self.ms["block→drive"]

    @property
    def late_total_window(self) -> int:
        """Late (plant's count) plus drives that never came, in the window."""
        return (self.plant_late_window or 0) + self.missing


def bus_run(rpm: float, revs: int, workdir: Path, progress: Callable[[str], None],
            blas_threads: str = "default") -> BusResult:
    """Parts 2–4 at one speed."""
    port = free_port()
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
    common = ["--config", str(cfg_path), "--router", endpoint]
    logdir = workdir / f"{rpm:g}rpm-blas-{blas_threads}"
    logdir.mkdir(exist_ok=True)
    env = child_env(blas_threads)
    children: list[Child] = []
    stalls = StallStats((NAN, NAN, NAN), 0, 0)
    obs = Observer(spr, block)
    t_start = time.monotonic()
    load0 = os.getloadavg()[0]
    info_start = info_end = None
    cpu0: dict[str, float | None] = {}
    cpu1: dict[str, float | None] = {}
    t_cpu = [0.0, 0.0]
    probe: ThreadStallProbe | None = None
    try:
        router = start_child("router", ["router", "--listen", endpoint], logdir, env)
        children.append(router)
        if not wait_for_port(port, 20.0):
            check_children(children)
            raise RuntimeError(f"the router did not come up on {endpoint}")
        with zenoh.open(client_config(endpoint)) as session:
            subs = [session.declare_subscriber(keys.topic(RIG, topic), obs.callback(kind))
                    for topic, kind in ((keys.SENSOR_ACCEL, "accel"),
                                        (keys.CONTROL_COMMAND, "command"),
                                        (keys.ACTUATOR_DRIVE, "drive"),
                                        (keys.CONTROL_STATE, "state"))]
            children.append(start_child("allocator", ["run", "allocator", *common], logdir,
                                        env))
            children.append(start_child("controller", ["run", "controller", *common,
                                                       "--mode", "adaptive"], logdir, env))
            wait_alive(session, {"allocator", "controller"}, children, 60.0)
            probe = ThreadStallProbe().start()
            children.insert(1, start_child("plant", [
                "run", "plant", *common, "--speed", "1",
                "--revs", str(warmup + revs + 3 + margin)], logdir, env))
            deadline = time.monotonic() + 60.0
            while obs.latest_rev("accel") < warmup:
                check_children(children)
                if time.monotonic() > deadline:
                    raise RuntimeError(f"plant reached rev {obs.latest_rev('accel')} of "
                                       f"warm-up {warmup} in 60 s")
                time.sleep(0.05)
            info_start = query_info(session)
            cpu0, t_cpu[0] = cpu_snapshot(children), time.monotonic()
            end_rev = warmup + revs - 1 + 1 + delay  # drive computed from the last rev
            deadline = time.monotonic() + 1.5 * (revs + 10) / g.shaft_hz + 60.0
            last_note = time.monotonic()
            while (obs.latest_rev("drive") < end_rev
                   and (plant_rev := obs.latest_rev("accel")) < end_rev + 3):
                check_children(children)
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no drive for rev {end_rev} by the deadline "
                                       f"(plant at rev {plant_rev})")
                if time.monotonic() - last_note > 30.0:
                    last_note = time.monotonic()
                    progress(f"  {rpm:g} RPM: plant at rev {plant_rev} of "
                             f"{warmup + revs} ({time.monotonic() - t_start:.0f} s)")
                time.sleep(0.1)
            cpu1, t_cpu[1] = cpu_snapshot(children), time.monotonic()
            info_end = query_info(session)
            time.sleep(0.3)  # the last states and drives in flight
            stalls = probe.finish()
            probe = None
            for sub in subs:
                sub.undeclare()
    finally:
        if probe is not None:
            probe.finish()
        stop_children(children)
    obs.finish()

    window = range(warmup, warmup + revs)
    names = ("block→drive", "block→command", "command→alloc", "alloc→observer",
             "command→drive", "block transit", "slack")
    series: dict[str, list[float]] = {name: [] for name in names}
    missing = mismatch = 0
    for i in window:
        r = i + 1 + delay
        drive, last = obs.drives.get(r), obs.last_block.get(i)
        if last is not None:
            series["block transit"].append((last[1] - last[0]) / 1e6)
        if drive is None or last is None:
            missing += drive is None
            continue
        series["block→drive"].append((drive[0] - last[0]) / 1e6)
        cmd = obs.commands.get(r)
        if cmd is not None:
            series["block→command"].append((cmd[0] - last[0]) / 1e6)
            series["command→drive"].append((drive[0] - cmd[0]) / 1e6)
            mismatch += cmd[2] != drive[1]
            if r in obs.alloc_done:
                series["command→alloc"].append((obs.alloc_done[r] - cmd[0]) / 1e6)
                series["alloc→observer"].append((drive[0] - obs.alloc_done[r]) / 1e6)
        if r in obs.first_block:
            series["slack"].append((obs.first_block[r] - drive[0]) / 1e6)
    s_first = obs.states.get(warmup - 1) or obs.states.get(warmup)
    s_last = obs.states.get(warmup + revs - 1) or (obs.states[max(obs.states)]
                                                  if obs.states else None)
    final = obs.states[max(obs.states)] if obs.states else None
    lo, hi = warmup, warmup + revs + 1 + delay
    dt = t_cpu[1] - t_cpu[0]
    cpu = {name: 100.0 * (cpu1[name] - v) / dt for name, v in cpu0.items()  # type: ignore[operator]
           if v is not None and cpu1.get(name) is not None and dt > 0}
    return BusResult(
        rpm=rpm, blas_threads=blas_threads, fs_hz=g.fs_hz, blocks_per_s=g.fs_hz / block,
        budget_ms=(spr + block) / g.fs_hz * 1e3, warmup=warmup, revs=revs,
        ms={k: np.array(v) for k, v in series.items()}, missing=missing, seq_mismatch=mismatch,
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
        drive_rev_offset=1 + delay, pacing=pacing(obs, window, 1e3 * spr / g.fs_hz),
        shutdown=[(c.name, c.code, c.killed) for c in children],
        warnings=[s for c in children if (s := log_summary(c))],
        wall_s=time.monotonic() - t_start)


def pacing(obs: Observer, window: range, period_ms: float) -> tuple[int, int, float]:
    """How evenly the plant published: revolutions whose last block came less than half a
    period after the previous one's (catching up after a stall), more than two periods after
    it (a stall), and the longest interval (ms)."""
    t = np.array([obs.last_block[i][0] for i in window if i in obs.last_block
                  and i - 1 in obs.last_block], dtype=np.float64)
    prev = np.array([obs.last_block[i - 1][0] for i in window if i in obs.last_block
                     and i - 1 in obs.last_block], dtype=np.float64)
    if t.size == 0:
        return 0, 0, NAN
    dt = (t - prev) / 1e6
    return int(np.sum(dt < period_ms / 2)), int(np.sum(dt > 2 * period_ms)), float(dt.max())


def dump(r: BusResult, directory: Path) -> Path:
    """Per-revolution arrays of one run (ns, wall clock; −1 where nothing arrived)."""
    o = r.observer
    revs = np.arange(r.warmup, r.warmup + r.revs)
    target = revs + (r.drive_offset)
    path = directory / f"control_loop_{r.rpm:g}_{r.blas_threads}.npz"
    directory.mkdir(parents=True, exist_ok=True)
    np.savez(path, rev=revs, drive_rev=target,
             last_block_t_ns=np.array([o.last_block.get(i, (-1, -1))[0] for i in revs]),
             last_block_recv_ns=np.array([o.last_block.get(i, (-1, -1))[1] for i in revs]),
             command_t_ns=np.array([o.commands.get(t, (-1, -1, -1))[0] for t in target]),
             alloc_t_ns=np.array([o.alloc_done.get(t, -1) for t in target]),
             drive_recv_ns=np.array([o.drives.get(t, (-1, -1))[0] for t in target]),
             first_block_t_ns=np.array([o.first_block.get(t, -1) for t in target]),
             watchdog_revs=np.array(o.watchdog_revs), gap_revs=np.array(o.gap_revs),
             controller_late=np.array([o.states[i].late if i in o.states else -1
                                       for i in revs]))
    return path


def late_goal(r: BusResult) -> tuple[str, str]:
    """(rule, verdict) for the late-command goal at this speed."""
    late = r.late_total_window
    if r.plant_late_window is None:
        return "late commands", "NOT met (no sensor/info reply from the plant)"
    if r.rpm <= 600:
        rule = f"zero late in {GOAL_REVS} revolutions"
        if late:
            return rule, f"NOT met ({late} late or missing in {r.revs} revs)"
        if r.revs < GOAL_REVS:
            return rule, (f"0 late in {r.revs} revs — fewer than {GOAL_REVS}, so consistent "
                          f"with the goal but NOT demonstrated")
        return rule, f"met (0 late in {r.revs} revs)"
    rule = f"late ≤ {LATE_GOAL_FRACTION:.1%} of revolutions"
    frac = late / max(r.revs, 1)
    verdict = "met" if frac <= LATE_GOAL_FRACTION else "NOT met"
    note = "" if r.revs >= GOAL_REVS else f"; only {r.revs} < {GOAL_REVS} revs"
    return rule, f"{verdict} ({late} late or missing in {r.revs} revs = {frac:.3%}{note})"


def bus_section(results: Sequence[BusResult]) -> str:
    def opt(v: int | None) -> str:
        return "?" if v is None else str(v)

    cols = [r.label for r in results]
    rows: list[list[str]] = []

    def add(label: str, fn: Callable[[BusResult], str]) -> None:
        rows.append([label, *(fn(r) for r in results)])

    def ms(name: str) -> Callable[[BusResult], str]:
        return lambda r: fmt_stats(summarize(r.ms[name]))

    def shutdown(r: BusResult) -> str:
        bad = [f"{n}={c}{' killed' if k else ''}" for n, c, k in r.shutdown if c or k]
        return "all exited 0" if not bad else ", ".join(bad)

    add("sample rate, sensor blocks/s", lambda r: f"{r.fs_hz:g} Hz, {r.blocks_per_s:g}/s")
    add("revolutions measured (after warm-up)", lambda r: f"{r.revs} (+{r.warmup})"
        + ("" if r.revs >= GOAL_REVS else f" < {GOAL_REVS}!"))
    add("plant revolutions run in all", lambda r: opt(r.plant_revs_run))
    add("budget: last block of i → start of i+2", lambda r: f"{r.budget_ms:.2f} ms")
    add("BLOCK → DRIVE RECEIVED ms (med/p99/max)", ms("block→drive"))
    add("  block t_ns → command t_ns (controller)", ms("block→command"))
    add("  command t_ns → allocator state t_ns", ms("command→alloc"))
    add("  allocator state t_ns → drive received", ms("alloc→observer"))
    add("  sensor block plant → observer", ms("block transit"))
    add("plant pacing: catch-up revs / stalled revs / max",
        lambda r: f"{r.pacing[0]} / {r.pacing[1]} / {r.pacing[2]:.0f} ms")
    add("drive after plant began its rev: count, min slack",
        lambda r: f"{int(np.sum(r.ms['slack'] < 0))}, {np.min(r.ms['slack']):.2f} ms"
        if r.ms["slack"].size else "–")
    add("drives matched / missing / seq mismatch",
        lambda r: f"{r.latency.size} / {r.missing} / {r.seq_mismatch}")
    add("LATE DRIVES AT PLANT: window / total", lambda r: f"{opt(r.plant_late_window)} / "
        f"{opt(r.plant_late_total)}")
    add("controller late: window / total", lambda r: f"{opt(r.ctl_late_window)} / "
        f"{opt(r.ctl_late_total)}")
    add("lost sensor blocks: observer (window/all)",
        lambda r: f"{r.obs_gaps_window} / {r.observer.accel_gaps}")
    add("  ControllerState.gaps (window/all)",
        lambda r: f"{opt(r.ctl_gaps_window)} / {opt(r.ctl_gaps_total)}")
    add("watchdog drives (window/all); clipped", lambda r: f"{r.watchdog_window} / "
        f"{r.observer.watchdog_drives}; {r.observer.clipped_drives}")
    add("plant rejects; observer rejects", lambda r: f"{opt(r.plant_rejected)}; "
        f"{r.observer.rejected}")
    add("controller mode at end; cost start → end",
        lambda r: f"{r.ctl_mode}{' DIVERGED' if r.ctl_diverged else ''}; "
        f"{r.cost_first_last[0]:.2g} → {r.cost_first_last[1]:.2g}")
    add("MACHINE: sleep(1 ms) overshoot ms", lambda r: fmt_stats(r.stalls.ms))
    add("  sleeps over 5 ms / all sleeps", lambda r: f"{r.stalls.over_5ms} / {r.stalls.count}")
    for name in ("router", "plant", "allocator", "controller", "bench"):
        add(f"  CPU % of a core, {name}" + (" (observer)" if name == "bench" else ""),
            lambda r, name=name: f"{r.cpu_percent[name]:.0f}" if name in r.cpu_percent
            else "?")
    add("  1-min load average, start → end",
        lambda r: f"{r.load_avg[0]:.2f} → {r.load_avg[1]:.2f}")
    add("shutdown (SIGTERM, wait 10 s, kill)", shutdown)
    add("wall time", lambda r: f"{r.wall_s:.0f} s")
    lines = ["2–4. Closed loop on loopback: meshguard router + run plant --speed 1 + allocator "
             "+ controller --mode adaptive,",
             "     each its own process, one --config TOML; this process observes. "
             "Wall clock, ms: median / p99 / max.",
             table(rows, ("", *cols))]
    lines.append("  Goals")
    for r in results:
        p99 = summarize(r.latency)[1]
        ok = not math.isnan(p99) and p99 <= P99_GOAL_MS
        lines.append(f"    {r.label}: p99 block→drive ≤ {P99_GOAL_MS:g} ms: "
                     f"{'met' if ok else 'NOT met'} ({p99:.2f} ms over {r.latency.size} "
                     f"revs)")
        rule, verdict = late_goal(r)
        lines.append(f"    {r.label}: {rule}: {verdict}")
    notes = [f"    {r.label}, {w}" for r in results for w in r.warnings]
    if notes:
        lines.append("  Service logs")
        lines.extend(notes)
    return "\n".join(lines)


def git_state() -> str:
    """HEAD and the files that differ from it (others may be editing while this runs)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                              capture_output=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, text=True, capture_output=True,
                               timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown (no git)"
    files = [line[3:] for line in dirty if line.strip()]
    return f"HEAD {head}" + (f", modified: {' '.join(files)}" if files else ", clean")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--revs", type=int, help="revolutions measured at every speed "
                        "(default: 10000 at 6000 RPM, 2000 at 600 RPM)")
    parser.add_argument("--rpm", type=float, nargs="+", default=[600.0, 6000.0],
                        help="shaft speeds (600 6000)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 300 revs each")
    parser.add_argument("--micro-revs", type=int, help="revolutions of part 1 (10000; "
                        "2000 with --quick)")
    parser.add_argument("--skip-micro", action="store_true", help="bus runs only")
    parser.add_argument("--dump", metavar="DIR", help="save each bus run's per-revolution "
                        "times as DIR/control_loop_<rpm>_<blas>.npz")
    parser.add_argument("--blas-threads", nargs="+", default=["default"], metavar="N",
                        help="run the bus part once per value: 'default' leaves the services' "
                             "environment alone, a number sets OPENBLAS/OMP/MKL_NUM_THREADS "
                             "for them (default: default)")
    args = parser.parse_args(argv)

    def revs_for(rpm: float) -> int:
        if args.revs is not None:
            return args.revs
        if args.quick:
            return 300
        return 10_000 if rpm > 600 else 2000

    def progress(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def on_sigterm(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    print(f"MeshGuard control-loop bench — {time.strftime('%Y-%m-%d %H:%M:%S')}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, zenoh "
          f"{zenoh.__version__ if hasattr(zenoh, '__version__') else '1.10'}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("command: " + " ".join([Path(sys.executable).name, *sys.argv]))
    print(f"code: {git_state()}", flush=True)
    try:
        if not args.skip_micro:
            n_micro = args.micro_revs or (2000 if args.quick else 10_000)
            progress(f"part 1: {n_micro} revolutions in process …")
            probe = ProcessStallProbe().start()
            try:
                text = micro_benchmark(n_micro)
            finally:
                stalls = probe.finish()
            print(text)
            print(f"  machine meanwhile (separate process): {stalls.text()}\n", flush=True)
        results = []
        sys.setswitchinterval(0.0005)  # bound GIL hand-over delays for the receive stamps
        with tempfile.TemporaryDirectory(prefix="meshguard-bench-") as tmp:
            for rpm in args.rpm:
                for blas in args.blas_threads:
                    n = revs_for(rpm)
                    progress(f"parts 2–4: {rpm:g} RPM, BLAS threads {blas}, {n} revolutions "
                             f"paced (~{n / (rpm / 60):.0f} s) …")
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
