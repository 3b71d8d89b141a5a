"""Replay + order-tracking throughput of the DAQ bridge's DSP: frames/s and × real time.

Run: .venv/bin/python bench/daq_speed.py [--seconds 10]
A synthetic bench at 51.2 kHz: 4 accelerometer channels (mesh order 32 at ~1800 rpm with a
±0.5 % speed wander, noise) and a 1 pulse/rev tacho, written once as a float WAV. Measured in
the same process, medians of repeated runs (one frame = one sample of every channel):
reading the WAV, order tracking by each mode (tacho with its anti-alias FIR, mesh, constant
speed) from samples in memory, the whole replay (read + mesh tracking), and the baseline:
plain ``np.interp`` resampling of each channel at constant speed (linear interpolation, no
anti-alias filter, no angle estimation). Goal: replay + tracking ≥ 50 × real time.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import soundfile

from meshguard.common.dsp.order_tracking import order_track
from meshguard.common.sources.recordings import read_recording

FS = 51_200.0
SPR = 512
TEETH = 32
RPM = 1800.0


def median_seconds(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall-clock and CPU (this process) seconds of ``fn``. On a shared machine the
    CPU time is what one free core would take; the wall time includes waiting for it."""
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def bench_signal(seconds: float) -> np.ndarray:
    """(5, N): 4 accelerometers and a tacho (last row), amplitudes within ±1 for the WAV."""
    rng = np.random.default_rng(0)
    t = np.arange(round(seconds * FS)) / FS
    f0 = RPM / 60
    theta = f0 * t - 0.005 * f0 / (2 * np.pi * 0.7) * np.cos(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * theta
    accel = [0.2 * (np.cos(TEETH * phase + c) + 0.3 * np.cos((TEETH + 1) * phase)
                    + 0.3 * rng.standard_normal(t.size)) for c in range(4)]
    tacho = 0.5 + 0.4 * np.tanh(np.sin(phase) / 0.05)
    return np.stack([*accel, tacho])


def plain_interp(x: np.ndarray) -> np.ndarray:
    """The baseline: constant-speed angle grid, np.interp per channel."""
    n = x.shape[1]
    period = FS * 60 / RPM  # samples per revolution
    revs = int((n - 1) // period)
    positions = np.arange(revs * SPR) * (period / SPR)
    index = np.arange(n)
    return np.stack([np.interp(positions, index, row) for row in x])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="length of the synthetic recording, s (default 10)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per row (default 5)")
    args = parser.parse_args()
    x = bench_signal(args.seconds)
    frames = x.shape[1]
    accel = x[:4]
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "bench.wav"
        soundfile.write(wav, x.T, int(FS), subtype="FLOAT")
        source = f"wav:{wav}"
        common = {"fs_hz": FS, "samples_per_rev": SPR}
        rows: list[tuple[str, Callable[[], object]]] = [
            ("read WAV (5 channels)", lambda: read_recording(source)),
            ("tacho tracking (+ anti-alias FIR)", lambda: order_track(
                x, mode="tacho", tacho_channel=4, min_speed_rpm=1500, max_speed_rpm=2100,
                **common)),
            ("mesh tracking (4 channels)", lambda: order_track(
                accel, mode="mesh", mesh_order=TEETH, nominal_speed_rpm=RPM, **common)),
            ("constant speed (+ anti-alias FIR)", lambda: order_track(
                accel, mode="none", nominal_speed_rpm=RPM, **common)),
            ("replay: read WAV + mesh tracking", lambda: order_track(
                read_recording(source, channels=["ch0", "ch1", "ch2", "ch3"]).samples,
                mode="mesh", mesh_order=TEETH, nominal_speed_rpm=RPM, **common)),
            ("baseline: np.interp, constant speed", lambda: plain_interp(accel)),
        ]
        results = []
        for name, fn in rows:
            wall, cpu = median_seconds(fn, args.repeats)
            results.append((name, frames / cpu, frames / wall))
    base = results[-1][1]
    print(f"{args.seconds:g} s at {FS:g} Hz, 4 accelerometers (+ tacho), {SPR} samples/rev, "
          f"mesh order {TEETH} at {RPM:g} rpm; medians of {args.repeats}; rates per CPU "
          "second (one core), wall clock in the last column")
    print(f"{'step':38s} {'frames/s':>10s} {'× real time':>12s} {'× baseline':>11s} "
          f"{'wall × RT':>10s}")
    for name, rate, wall_rate in results:
        print(f"{name:38s} {rate:10.3g} {rate / FS:12.1f} {rate / base:11.2f} "
              f"{wall_rate / FS:10.1f}")
    replay = next(rate for name, rate, _ in results if name.startswith("replay"))
    print(f"goal ≥ 50 × real time for replay + tracking on one core: "
          f"{'met' if replay / FS >= 50 else 'NOT met'} ({replay / FS:.0f} ×)")


if __name__ == "__main__":
    main()
