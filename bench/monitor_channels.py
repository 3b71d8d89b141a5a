"""The monitor's cost per revolution by what it analyses: the fused signal of the report's
three sensors, or 1, 4 or 16 housing channels (every channel analysed, the first the primary).

Run: .venv/bin/python bench/monitor_channels.py [--revs 100]

The whole wiring of ``meshguard.services.monitor.service.MonitorNode`` on an in-memory bus (block
decoding and assembly, fusion, the primary's analysis and tooth-fault policy, every signal's
indicators on a TSA of ``monitor.tsa_revs`` revolutions judged against the baseline learned in
the run, metrics and -- every ``tfd_every_revs`` -- TFD frames encoded and delivered), timed in
CPU seconds per revolution after the baseline is learned. Synthetic gear signals: the mesh
order and its second harmonic plus 5 % noise per row.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from meshguard.common.config import Config, override
from meshguard.common.transport.bus import MemoryNetwork, MemoryQuery, QueryInbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import SampleBlock, SensorInfo, tangential_channels
from meshguard.services.monitor.service import MonitorNode

SPR = 512
CASES = {"fused (3 tangential rows)": 3, "1 housing channel": 1, "4 housing channels": 4,
         "16 housing channels": 16}


def info(rows: int, fused: bool) -> SensorInfo:
    channels = tangential_channels(3) if fused else {
        "channel_names": tuple(f"a{i + 1}" for i in range(rows)),
        "channel_mountings": ("housing",) * rows, "channel_angles_deg": np.zeros(rows),
        "channel_units": ("g",) * rows, "channel_sensitivities": np.zeros(rows)}
    return SensorInfo(
        rig="rig1", seq=0, source="daq", fs_hz=5120.0, samples_per_rev=SPR, block_samples=64,
        sensor_radius_m=0.1, actuator_radius_m=0.1, pitch_radius_m=0.15,
        pressure_angle_deg=20.0, gravity_m_per_s2=9.81, teeth=16, speed_rpm=600.0,
        next_index=0, **channels)


class Answer(QueryInbox):
    def __init__(self, reply: SensorInfo) -> None:
        super().__init__()
        self.reply = reply

    def callback(self, query: MemoryQuery) -> None:  # type: ignore[override]
        query.reply(keys.topic("rig1", keys.SENSOR_INFO), self.reply.encode())
        query.drop()


def per_revolution_s(rows: int, fused: bool, revs: int, data_dir: Path) -> list[float]:
    network = MemoryNetwork()
    cfg = override(Config(), monitor={"data_dir": str(data_dir)})
    node = MonitorNode(cfg, network.bus("rig1", "monitor"))
    sensor = network.bus("rig1", "daq")
    sensor.queryable(keys.SENSOR_INFO, Answer(info(rows, fused)))
    pub = sensor.publisher(keys.SENSOR_ACCEL, control=False)
    rng = np.random.default_rng(0)
    theta = 2 * np.pi * np.arange(SPR) / SPR
    clean = np.cos(16 * theta) + 0.4 * np.cos(32 * theta)
    warm = cfg.monitor.learn_revs + 1
    times = []
    for rev in range(warm + revs):
        samples = clean + 0.05 * rng.standard_normal((rows, SPR))
        t0 = time.process_time()
        for b in range(0, SPR, 64):
            pub.send(SampleBlock, first_index=rev * SPR + b, fs_hz=5120.0, samples_per_rev=SPR,
                     angle_rad=2 * np.pi * b / SPR, samples=samples[:, b:b + 64])
            node.on_block(node.samples.next_revolutions(timeout=0))
        if rev >= warm:
            times.append(time.process_time() - t0)
    assert node.judge is not None and node.layout_unknown_revs == 0
    node.store.close()
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--revs", type=int, default=100, help="revolutions timed per case (100)")
    args = p.parse_args()
    print(f"monitor CPU per revolution ({SPR} samples, blocks of 64, TSA of 10, images every "
          f"10 revolutions), {args.revs} revolutions per case:")
    print(f"{'signals':28s} {'median ms':>10s} {'mean ms':>9s} {'× real time at 600 rpm':>23s}")
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, rows) in enumerate(CASES.items()):
            t = per_revolution_s(rows, name.startswith("fused"), args.revs,
                                 Path(tmp) / str(i))
            mean = statistics.fmean(t)
            print(f"{name:28s} {statistics.median(t) * 1e3:10.2f} {mean * 1e3:9.2f} "
                  f"{0.1 / mean:23.0f}")


if __name__ == "__main__":
    main()
