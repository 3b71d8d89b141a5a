"""A sensor node on the bus: the one wiring of every
:class:`~meshguard.common.sources.sensor_node.SensorNode` (the simulated plant of ``meshguard
run plant``, the replays and live devices of ``meshguard run daq``).

Publishes the node's blocks on ``sensor/accel`` with the sensor-stream QoS (DROP), answers
``sensor/info`` from the node's :class:`~meshguard.common.sources.sensor_node.NodeInfo` and the
deployment's geometry, declares ``alive/<service>``, validates the ``actuator/drive`` messages
(a drive must be one revolution of the three actuators: (3, samples_per_rev), and for the
stream this node publishes: a drive whose ``stream_epoch`` names another stream, computed for a
previous incarnation of the node, is rejected as ``stream`` and counted,
:func:`~meshguard.common.control.drive_schedule.drives_this_stream`) and offers the valid ones
to the node with the revolution they are addressed to; the node decides what it does with
them. Pacing (:class:`~meshguard.common.sources.pacing.Pacer`): ``speed`` × real time
of the node's source time, 0 for unpaced (a live node: its device's sample clock paces it); a
stall of more than a revolution resumes from the wall clock (counted) instead of bursting the
backlog out. ``lockstep`` waits (bounded) at each revolution boundary for a drive that applies
to that revolution, so closed-loop runs are fast and deterministic; ``revs`` stops after that
many revolutions. The run ends at the end of the source (a replay without ``--loop``), at
``revs``, or on ``stop``; the node is closed on the way out (a live node's outputs to zero).

Health counters beside the bus's: ``drives`` (valid ones received), ``late_drives``,
``lockstep_timeouts``, ``stalls`` and ``watchdog_ramps`` (times the node's own watchdog,
:class:`~meshguard.common.control.drive_schedule.NodeWatchdog`, ramped its drive to zero
because no valid drive came for its revolutions; each is logged once).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from meshguard.common.config import Config
from meshguard.common.control.drive_schedule import drives_this_stream
from meshguard.common.dsp.order_tracking import OrderTrackingError
from meshguard.common.errors import MeshGuardError
from meshguard.common.sources.live_node import DeviceError
from meshguard.common.sources.pacing import Pacer
from meshguard.common.sources.sensor_node import SensorNode
from meshguard.common.transport.bus import Bus, Inbox, QueryInbox, ZenohBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    MAX_CHANNELS,
    ActuatorDrive,
    SampleBlock,
    SensorInfo,
    Source,
)

__all__ = ["LockstepStarved", "NodeOptions", "SensorWiring", "SourceShapeError", "check_rows",
           "serve_node"]

DRIVE_LOG_EVERY = 100  # log the first received drive and every this many after it


class LockstepStarved(RuntimeError):
    """Lockstep mode received no drive at all: no allocator/controller is running."""


class SourceShapeError(MeshGuardError, ValueError):
    """The source cannot be published in this wire format."""


@dataclass(frozen=True)
class NodeOptions:
    """How the node runs: ``speed`` × real time (0 = unpaced), ``lockstep`` with the drives,
    ``revs`` revolutions at most (None: until the source ends or ``stop``)."""

    speed: float = 1.0
    lockstep: bool = False
    revs: int | None = None


def check_rows(node: SensorNode) -> None:
    """Raise :class:`SourceShapeError` (one line) if the wire cannot carry ``node``'s rows."""
    info = node.info()
    if not 1 <= len(info.channels) <= MAX_CHANNELS:
        raise SourceShapeError(
            f"the source has {len(info.channels)} channels; sample blocks carry 1 to "
            f"{MAX_CHANNELS} rows: choose some with --channels")


class SensorWiring:
    """Wires a :class:`SensorNode` to the bus as ``service``; ``run`` returns at the end of
    the source, after ``opts.revs`` or when ``stop`` is set."""

    def __init__(self, cfg: Config, bus: Bus, node: SensorNode, service: Source,
                 opts: NodeOptions) -> None:
        check_rows(node)
        info = node.info()
        self.cfg, self.bus, self.node, self.service, self.opts = cfg, bus, node, service, opts
        self.log = logging.getLogger(f"meshguard.{service}")
        self.spr = info.samples_per_rev
        self.next_index = info.next_index
        self.pacer = Pacer(opts.speed, resync_source_s=60.0 / max(info.speed_rpm, 1e-6))
        self.drives = Inbox(service)
        self.queries = QueryInbox()
        self.accel = bus.publisher(keys.SENSOR_ACCEL, control=False)
        self.info_seq = 0
        self.drives_received = 0
        self.newest_drive_rev: int | None = None  # latest revolution a drive applies from
        self.watchdog_ramps = info.watchdog_ramps
        self.lockstep_timeouts = 0
        bus.subscribe(keys.ACTUATOR_DRIVE, self.drives)
        bus.queryable(keys.SENSOR_INFO, self.queries)
        bus.add_counters(self.counters)
        bus.declare_alive()

    def counters(self) -> dict[str, int]:
        """The sensor node's own health counters (read on the health thread)."""
        info = self.node.info()
        return {"drives": self.drives_received, "late_drives": info.late_drives,
                "lockstep_timeouts": self.lockstep_timeouts, "stalls": self.pacer.stalls,
                "watchdog_ramps": info.watchdog_ramps}

    def _answer_queries(self) -> None:
        g, info = self.cfg.gear, self.node.info()
        for query in self.queries.drain():
            reply = SensorInfo(
                rig=self.bus.rig, seq=self.info_seq, source=self.service,
                fs_hz=info.speed_rpm / 60.0 * self.spr, samples_per_rev=self.spr,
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
                late_drives=info.late_drives, rejected=self.drives.rejects.total,
                lockstep_timeouts=self.lockstep_timeouts)
            self.info_seq += 1
            with query:
                query.reply(query.key_expr, reply.encode())

    def _take_drives(self) -> None:
        """Validate the queued drives and offer the valid ones to the node."""
        for item in self.drives.drain():
            drive = self.drives.decode(item, ActuatorDrive)
            if drive is None:
                continue
            if drive.forces.shape != (3, self.spr):
                self.drives.rejects.add("shape", f"drive forces {drive.forces.shape}, "
                                                 f"expected (3, {self.spr})")
                continue
            if not drives_this_stream(drive.stream_epoch, self.accel.epoch):
                self.drives.rejects.add("stream", f"drive for rev {drive.rev} of sensor stream "
                                                  f"{drive.stream_epoch:x}; this node's stream "
                                                  f"is {self.accel.epoch:x}")
                continue
            self.drives_received += 1
            applies_from = self.node.offer(drive.rev, drive.forces)
            if applies_from is not None:
                self.newest_drive_rev = applies_from if self.newest_drive_rev is None \
                    else max(applies_from, self.newest_drive_rev)
                if applies_from != drive.rev:
                    self.log.debug("late drive for rev %d applies from %d", drive.rev,
                                   applies_from)
            if self.drives_received == 1 or self.drives_received % DRIVE_LOG_EVERY == 0:
                self.log.info("drive for rev %d received and %s (%d so far)", drive.rev,
                              self.node.drive_outcome(), self.drives_received)

    def _wait_for_drive(self, rev: int, stop: threading.Event) -> None:
        """Lockstep: wait (bounded) until a drive applies to ``rev``; the first wait is the
        longer start-up one and raises :class:`LockstepStarved` when it times out."""
        first = self.newest_drive_rev is None
        p = self.cfg.plant
        timeout = p.lockstep_start_timeout_s if first else p.lockstep_timeout_s
        deadline = time.monotonic() + timeout
        while not stop.is_set():
            self._take_drives()
            self._answer_queries()
            if self.newest_drive_rev is not None and self.newest_drive_rev >= rev:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                if first:
                    raise LockstepStarved(
                        f"lockstep: no actuator drive within {timeout:g} s; start the "
                        "allocator and controller (or run without --lockstep)")
                self.lockstep_timeouts += 1
                self.log.warning("lockstep: no drive for rev %d within %g s; going on",
                                 rev, timeout)
                return
            self.bus.wait(stop, left)

    def _note_watchdog(self, rev: int) -> None:
        """Log each ramp of the node's own watchdog (once, when revolution ``rev`` began)."""
        ramps = self.node.info().watchdog_ramps
        if ramps > self.watchdog_ramps:
            self.log.warning("watchdog: no valid drive came for the revolutions before rev "
                             "%d; the node ramps its drive to zero by itself (%d so far)",
                             rev, ramps)
            self.watchdog_ramps = ramps

    def run(self, stop: threading.Event) -> None:
        source_s = 0.0
        revs = self.opts.revs
        while not stop.is_set():
            if revs is not None and self.next_index >= revs * self.spr:
                break
            self._take_drives()
            self._answer_queries()
            if self.opts.lockstep and self.next_index % self.spr == 0:
                self._wait_for_drive(self.next_index // self.spr, stop)
                if stop.is_set():
                    break
            block = self.node.step()
            if block is None:
                break
            if block.first_index % self.spr == 0:
                self._note_watchdog(block.first_index // self.spr)
            width = block.samples.shape[1]
            self.accel.send(SampleBlock, first_index=block.first_index,
                            fs_hz=block.speed_rpm / 60.0 * self.spr, samples_per_rev=self.spr,
                            angle_rad=block.angle_rad, samples=block.samples)
            self.next_index = block.first_index + width
            source_s += width * 60.0 / (self.spr * block.speed_rpm)
            stalls = self.pacer.stalls
            wait = self.pacer.delay(source_s, time.monotonic())
            if self.pacer.stalls > stalls:
                self.log.warning("%s stalled (> 1 revolution); pacing resumes from now",
                                 self.service)
            if wait > 0:
                stop.wait(wait)
        self._answer_queries()
        info = self.node.info()
        self.log.info("%s stopped at sample %d (rev %d): %d blocks, %d drives received and %s, "
                      "%d late, %d rejected, %d lockstep timeouts, %d stalls, %d watchdog ramps",
                      self.service, info.next_index, info.next_index // self.spr,
                      self.accel.seq, self.drives_received, self.node.drive_outcome(),
                      info.late_drives, self.drives.rejects.total, self.lockstep_timeouts,
                      self.pacer.stalls, info.watchdog_ramps)


def serve_node(cfg: Config, node: SensorNode, service: Source, opts: NodeOptions,
               stop: threading.Event, credentials: Path) -> int:
    """Publish ``node`` as ``service`` until it ends, ``opts.revs`` or ``stop``, then close
    it; returns a process exit code: 1, with one error line, when a live device or its order
    tracking fails or lockstep never sees a drive."""
    log = logging.getLogger(f"meshguard.{service}")
    try:
        with ZenohBus(cfg.bus.router_endpoint, cfg.rig, service, credentials,
                      stop=stop) as bus:
            wiring = SensorWiring(cfg, bus, node, service, opts)
            info = node.info()
            log.info("%s up: rig %s, %s, %d channels, %d samples/rev, blocks of %d, %.1f rpm; "
                     "drives %s", service, cfg.rig, info.source, len(info.channels),
                     info.samples_per_rev, info.block_samples, info.speed_rpm,
                     node.drive_outcome())
            wiring.run(stop)
    except (DeviceError, OrderTrackingError) as exc:
        log.error("%s: %s", node.info().source, exc)
        return 1
    except LockstepStarved as exc:
        log.error("%s", exc)
        return 1
    finally:
        node.close()
    return 0
