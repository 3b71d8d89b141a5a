"""The DAQ bridge: a recording replayed, or a live device, as the rig's sensor node
(``meshguard run daq``).

Behind the sensor-node interface (common/sources/sensor_node.py ``ReplayNode``, or
common/sources/live_node.py ``LiveNode`` for ``nidaqmx:``/``sounddevice:``, opened with the daq
options of services/daq_options.py): publishes ``sensor/accel`` blocks with the sensor-stream
QoS (DROP, like the plant), answers ``sensor/info``, declares ``alive/daq``; a replay is paced
at ``--speed`` × real time by the plant's :class:`meshguard.common.sources.pacing.Pacer` (0:
unpaced), a live
node by its device's sample clock. The drives it receives are validated, logged and counted,
and passed to the node: a replay applies nothing (it has no actuators), a live node with
outputs drives them. At the end of the replay it stops cleanly (exit 0) unless ``--loop``;
a live device that fails, or a live stream whose order tracking is lost, stops it with one
error line (exit 1). The node is closed on the way out (a live node's outputs to zero).

A sample block carries one row per channel (1 … 16, ``messages.MAX_CHANNELS``), and
``sensor/info`` describes each row (name, mounting, angle, unit, sensitivity); a source with
more channels is refused with one line (choose some with ``--channels``).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np

from meshguard.common.config import Config
from meshguard.common.dsp.order_tracking import OrderTrackingError
from meshguard.common.errors import MeshGuardError
from meshguard.common.sources.live_node import DeviceError
from meshguard.common.sources.pacing import Pacer
from meshguard.common.sources.sensor_node import SensorNode
from meshguard.common.transport.bus import Bus, Inbox, QueryInbox, ZenohBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import MAX_CHANNELS, ActuatorDrive, SampleBlock, SensorInfo

log = logging.getLogger("meshguard.daq")


class SourceShapeError(MeshGuardError, ValueError):
    """The source cannot be published in this wire format."""


def check_rows(node: SensorNode) -> None:
    """Raise :class:`SourceShapeError` (one line) if the wire cannot carry ``node``'s rows."""
    info = node.info()
    if not 1 <= len(info.channels) <= MAX_CHANNELS:
        raise SourceShapeError(
            f"the source has {len(info.channels)} channels; sample blocks carry 1 to "
            f"{MAX_CHANNELS} rows: choose some with --channels")


class DaqBridge:
    """Wires a :class:`SensorNode` to the bus; ``run`` returns at the end or on ``stop``."""

    def __init__(self, cfg: Config, bus: Bus, node: SensorNode, *, speed: float) -> None:
        check_rows(node)
        info = node.info()
        self.cfg, self.bus, self.node = cfg, bus, node
        self.spr = info.samples_per_rev
        self.pacer = Pacer(speed, resync_source_s=60.0 / max(info.speed_rpm, 1e-6))
        self.drives = Inbox("daq")
        self.queries = QueryInbox()
        self.accel = bus.publisher(keys.SENSOR_ACCEL, control=False)
        self.info_seq = 0
        self.drives_received = 0
        bus.subscribe(keys.ACTUATOR_DRIVE, self.drives)
        bus.queryable(keys.SENSOR_INFO, self.queries)
        bus.add_counters(lambda: {"drives": self.drives_received, "stalls": self.pacer.stalls})
        bus.declare_alive()

    def _answer_queries(self) -> None:
        g, info = self.cfg.gear, self.node.info()
        for query in self.queries.drain():
            reply = SensorInfo(
                rig=self.bus.rig, seq=self.info_seq, source="daq",
                fs_hz=self.spr * info.speed_rpm / 60.0, samples_per_rev=self.spr,
                block_samples=info.block_samples, sensor_radius_m=g.sensor_radius_m,
                actuator_radius_m=g.actuator_radius_m, pitch_radius_m=g.pitch_radius_m,
                pressure_angle_deg=g.pressure_angle_deg,
                gravity_m_per_s2=self.cfg.sensors.gravity_m_per_s2, teeth=g.teeth,
                speed_rpm=info.speed_rpm, next_index=info.next_index,
                channel_names=tuple(c.name for c in info.channels),
                channel_mountings=tuple(c.mounting for c in info.channels),
                channel_angles_deg=np.array([c.angle_deg for c in info.channels]),
                channel_units=tuple(c.unit or "arbitrary" for c in info.channels),
                channel_sensitivities=np.array([c.sensitivity for c in info.channels]),
                rejected=self.drives.rejects.total)
            self.info_seq += 1
            with query:
                query.reply(query.key_expr, reply.encode())

    def _take_drive(self) -> np.ndarray | None:
        """The last valid drive received since the previous block (logged), or None."""
        latest = None
        for item in self.drives.drain():
            drive = self.drives.decode(item, ActuatorDrive)
            if drive is None:
                continue
            self.drives_received += 1
            if self.drives_received == 1 or self.drives_received % 100 == 0:
                log.info("drive for rev %d received and %s (%d so far)", drive.rev,
                         self.node.drive_outcome(), self.drives_received)
            latest = drive.forces
        return latest

    def run(self, stop: threading.Event) -> None:
        source_s = 0.0
        while not stop.is_set():
            self._answer_queries()
            block = self.node.step(self._take_drive())
            if block is None:
                break
            self.accel.send(SampleBlock, first_index=block.first_index,
                            fs_hz=self.spr * block.speed_rpm / 60.0, samples_per_rev=self.spr,
                            angle_rad=block.angle_rad, samples=block.samples)
            source_s += block.samples.shape[1] * 60.0 / (self.spr * block.speed_rpm)
            wait = self.pacer.delay(source_s, time.monotonic())
            if wait > 0:
                stop.wait(wait)
        self._answer_queries()
        info = self.node.info()
        log.info("daq stopped at sample %d: %d blocks, %d drives received and applied, %d "
                 "drives received and ignored, %d rejected, %d stalls", info.next_index,
                 self.accel.seq, info.drives_applied, info.drives_ignored,
                 self.drives.rejects.total, self.pacer.stalls)


def run(cfg: Config, node: SensorNode, speed: float, stop: threading.Event,
        credentials: Path) -> int:
    """Publish ``node`` until it ends or ``stop``, then close it; returns a process exit
    code (1, with one error line, when a live device or its order tracking fails)."""
    try:
        with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "daq", credentials, stop=stop) as bus:
            bridge = DaqBridge(cfg, bus, node, speed=speed)
            info = node.info()
            log.info("daq up: rig %s, %s, %d channels, %d samples/rev, blocks of %d, %.1f rpm; "
                     "drives %s", cfg.rig, info.source, len(info.channels),
                     info.samples_per_rev, info.block_samples, info.speed_rpm,
                     node.drive_outcome())
            bridge.run(stop)
    except (DeviceError, OrderTrackingError) as exc:
        log.error("%s: %s", node.info().source, exc)
        return 1
    finally:
        node.close()
    return 0
