"""Integrator throughput: samples/s and real-time factor at the default accuracy.

Run: .venv/bin/python bench/plant_speed.py
Compares, in the same process, (a) GearPlant.step (the folded RK4 operator plus sensors and
noise, what the plant service runs), (b) the bare block propagation, and (c) a plain
step-by-step RK4 (the baseline). Medians of repeated runs.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np

from meshguard.common.config import Config, override
from meshguard.common.model import stiffness
from meshguard.common.model.rk4 import BlockOperator, MeshParameters, RevolutionMaps
from meshguard.common.model.rk4_reference import rk4_reference
from meshguard.common.sources.plant_config import gear_plant


def median_rate(fn: Callable[[], int], repeats: int) -> float:
    """Median samples/s of ``fn`` (which returns how many samples it produced)."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def main() -> None:
    cfg = override(Config(), sensors={"noise_rms_m_per_s2": 0.01})
    g = cfg.gear
    fs = g.fs_hz
    revs = 200

    def plant_run() -> int:
        plant = gear_plant(cfg)
        zero = np.zeros((3, g.samples_per_rev))
        for _ in range(revs * g.samples_per_rev // cfg.plant.block_samples):
            plant.step(zero)
        return revs * g.samples_per_rev

    p = MeshParameters(g.mass_kg, g.damping_n_s_per_m, g.load_n, 2 * math.pi * g.shaft_hz,
                       g.samples_per_rev, cfg.integrator.substeps_per_sample)
    k = stiffness.healthy(g.k0_n_per_m, g.alpha, g.teeth)
    maps = RevolutionMaps.build(p, k)
    ops = [BlockOperator.build(maps, s, 64) for s in range(0, g.samples_per_rev, 64)]
    offsets = maps.offsets(g.load_n, None)

    def bare_run() -> int:
        s = np.array([g.load_n / g.k0_n_per_m, 0.0])
        for i in range(revs * 8):
            s = ops[i % 8].propagate(s, offsets[64 * (i % 8): 64 * (i % 8 + 1)])[-1]
        return revs * g.samples_per_rev

    def baseline_run() -> int:
        n = 2 * g.samples_per_rev
        rk4_reference(p, k, lambda t, i: g.load_n, np.array([g.load_n / g.k0_n_per_m, 0.0]), n)
        return n

    rows = [("GearPlant.step (sensors + noise)", median_rate(plant_run, 7)),
            ("block operator only", median_rate(bare_run, 7)),
            ("plain RK4, step by step (baseline)", median_rate(baseline_run, 3))]
    base = rows[-1][1]
    print(f"RK4 with {cfg.integrator.substeps_per_sample} steps per sample, fs = {fs:g} Hz, "
          f"blocks of {cfg.plant.block_samples}")
    print(f"{'method':38s} {'samples/s':>12s} {'× real time':>12s} {'× baseline':>11s}")
    for name, rate in rows:
        print(f"{name:38s} {rate:12.3g} {rate / fs:12.1f} {rate / base:11.1f}")
    goal = rows[0][1] >= 1e6
    print(f"goal ≥ 1e6 samples/s (≥ 200 × real time) for the plant: "
          f"{'met' if goal else 'NOT met'}")


if __name__ == "__main__":
    main()
