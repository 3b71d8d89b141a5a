"""Per-revolution controller work, in process: a synthetic closed loop with no bus.

Run: .venv/bin/python bench/control_micro.py [--revs N] [--quick]

The controller's per-revolution work — sensor fusion, ``revolution_coefficients``,
``HarmonicController.update``, building and encoding the ``ControlCommand`` — timed per
revolution, next to baselines computing the coefficients with a numpy FFT per revolution and
with a pure-Python projection loop; also ``ControllerNode.on_revolution``, the input path
(decode 8 blocks + assemble) and the allocator's work per command. Same process, stages
interleaved in a random order revolution by revolution so that machine noise hits all alike;
the machine's own stalls measured meanwhile by a separate process (``stall_probe``).

Nothing here asserts on wall-clock time: it prints figures.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from latency import summarize
from report import header, table
from stall_probe import ProcessStallProbe

from meshguard.common.config import Config, override
from meshguard.common.control import harmonic_control as hc
from meshguard.common.dsp.revolution import AssemblerState, Revolution, feed
from meshguard.common.model import sensors
from meshguard.common.transport.bus import Inbox, MemoryNetwork, Received
from meshguard.common.wire.messages import ControlCommand, SampleBlock

RIG = "bench"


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


@dataclass
class Loop:
    """One synthetic closed loop's controller state and timings (µs)."""

    name: str
    state: Any = None
    seq: int = 0
    times_us: list[float] = field(default_factory=list)


def micro_benchmark(n_revs: int, py_every: int = 5, warmup: int = 50) -> str:
    """Part 1; returns the printed section."""
    from meshguard.services.allocator.service import AllocatorNode
    from meshguard.services.controller.service import ControllerNode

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
        error = sensors.mesh_acceleration(samples, sensor_radius_m=g.sensor_radius_m,
                                          pitch_radius_m=g.pitch_radius_m,
                                          pressure_angle_deg=g.pressure_angle_deg)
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
    node = ControllerNode(cfg, MemoryNetwork().bus(RIG, "controller"))  # publishes to nobody
    node_loop = Loop("node")
    allocator = AllocatorNode(cfg, MemoryNetwork().bus(RIG, "allocator"))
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
    row("ControllerNode.on_revolution (+ state msg, memory bus)", node_loop)
    row("decode 8 SampleBlocks + assemble (revolution.feed)", asm_loop)
    row("allocator: decode command + on_command (memory bus)", alloc_loop)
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--revs", type=int, help="revolutions timed (10000; 2000 with --quick)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 2000 revolutions")
    args = parser.parse_args(argv)
    n = args.revs or (2000 if args.quick else 10_000)
    print(header("MeshGuard controller micro-bench"), flush=True)
    probe = ProcessStallProbe().start()
    try:
        text = micro_benchmark(n)
    finally:
        stalls = probe.finish()
    print(text)
    print(f"  machine meanwhile (separate process): {stalls.text()}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
