"""Monitor throughput: the per-revolution work of the monitor service, and its real-time
factor for one rig at 600 RPM (one revolution = 0.1 s).

Run: .venv/bin/python bench/monitor_speed.py
Times, in one process on the cracked scenario: sensor fusion, ``analyse_revolution`` (the
fault location every revolution; the four TFD images and the SWT cross-check every
``monitor.tfd_every_revs``), the condition indicators over a 4-revolution TSA, and the encoding
of the metrics and TFD frames — against a baseline in the same process: two pseudo-WVDs
computed with tftb's Python port at full resolution (what you would do without hop columns).
Medians of repeated runs.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from meshguard.common.config import Config, override
from meshguard.common.dsp import gear_metrics
from meshguard.common.model import sensors
from meshguard.common.monitoring.analysis import analyse_revolution, image_db
from meshguard.common.sources.plant_config import gear_plant
from meshguard.common.wire.messages import Metrics, TfdFrame
from meshguard.services.monitor.service import analysis_options


def median_s(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    cfg = override(Config(), plant={"scenario": "cracked"},
                   sensors={"noise_rms_m_per_s2": 0.07})
    g = cfg.gear
    opts = analysis_options(cfg)
    plant = gear_plant(cfg)
    blocks = [plant.step() for _ in range(4 * g.samples_per_rev // cfg.plant.block_samples)]
    readings = np.concatenate([b.sensors for b in blocks], axis=1)[:, -g.samples_per_rev:]
    history = [np.concatenate([b.accel for b in blocks])[i * 512:(i + 1) * 512]
               for i in range(4)]

    def fuse() -> np.ndarray:  # what MonitorNode.on_revolution does
        return sensors.mesh_acceleration(readings, sensor_radius_m=g.sensor_radius_m,
                                         pitch_radius_m=g.pitch_radius_m,
                                         pressure_angle_deg=g.pressure_angle_deg)

    error = fuse()
    analysis = analyse_revolution(error, **opts)

    def indicators() -> object:
        return gear_metrics.condition_indicators(np.mean(history, axis=0), teeth=g.teeth,
                                                 samples_per_rev=g.samples_per_rev)

    values, _ = gear_metrics.condition_indicators(np.mean(history, axis=0), teeth=g.teeth,
                                                  samples_per_rev=g.samples_per_rev)

    def encode() -> None:
        Metrics(rig="rig1", seq=0, rev=1, values={k: float(v) for k, v in values.items()
                                                  if np.isfinite(v)}).encode()
        for (kernel, signal), tfr in analysis.images.items():
            TfdFrame(rig="rig1", seq=0, rev=1, kernel=kernel, signal=signal, order_max=256.0,
                     image=image_db(tfr, n_orders=64).astype(np.float32)).encode()

    def plain() -> None:
        analyse_revolution(fuse(), **opts, images=False)
        indicators()
        Metrics(rig="rig1", seq=0, rev=1, values={k: float(v) for k, v in values.items()
                                                  if np.isfinite(v)}).encode()

    def imaged() -> None:
        analyse_revolution(fuse(), **opts)
        indicators()
        encode()

    every = cfg.monitor.tfd_every_revs
    rows = [("sensor fusion", median_s(fuse, 300)),
            ("analysis without images (location only)", median_s(
                lambda: analyse_revolution(error, **opts, images=False), 300)),
            ("analysis with the 4 TFD images", median_s(lambda: analyse_revolution(
                error, **opts), 300)),
            ("condition indicators (TSA of 4 revs)", median_s(indicators, 300)),
            ("encode metrics + 4 TFD frames", median_s(encode, 300)),
            ("revolution without images", median_s(plain, 300)),
            ("revolution with images", median_s(imaged, 300))]
    try:
        from tftb.processing import PseudoWignerVilleDistribution
    except ImportError:  # a bench-only dependency (numpy < 2): make bench builds .venv-bench
        baseline = None
    else:
        def tftb_pwvd() -> None:
            for signal in (error, error):  # residual and whole signal, full resolution
                PseudoWignerVilleDistribution(signal.astype(complex), n_fbins=256).run()

        baseline = median_s(tftb_pwvd, 20)
    rev_s = 60.0 / g.speed_rpm
    print(f"monitor work per revolution ({g.samples_per_rev} samples, {g.speed_rpm:g} RPM, "
          f"hop {cfg.monitor.hop_samples}), medians:")
    print(f"{'step':42s} {'ms':>8s}")
    for name, seconds in rows:
        print(f"{name:42s} {seconds * 1e3:8.3f}")
    total = ((every - 1) * rows[-2][1] + rows[-1][1]) / every
    imaged_s = rows[-1][1]
    print(f"mean per revolution with images every {every} revolutions: {total * 1e3:.3f} ms")
    print(f"real-time factor for one rig: {rev_s / total:.0f} ×; with images every revolution "
          f"{rev_s / imaged_s:.0f} × (goal ≥ 200 ×: "
          f"{'met' if rev_s / imaged_s >= 200 else 'NOT met'})")
    # what a revolution with images would cost if its four TFDs and the SWT cross-check took
    # no time at all: the work around them (the location, indicators and frame encoding)
    floor_s = rows[-2][1] + dict(rows)["encode metrics + 4 TFD frames"]
    print(f"floor: without the TFDs a revolution with images still takes {floor_s * 1e3:.3f} ms "
          f"(revolution without images + encoding of the frames) -> at most "
          f"{rev_s / floor_s:.0f} ×; the TFDs add {(imaged_s - floor_s) * 1e3:.3f} ms")
    if baseline is not None:
        print(f"baseline: two full-resolution tftb pseudo-WVDs per revolution take "
              f"{baseline * 1e3:.1f} ms ({baseline / total:.0f} × our whole revolution)")


if __name__ == "__main__":
    main()
