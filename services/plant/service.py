"""The simulated sensor node: a gear with three accelerometers and three actuators.

Publishes ``sensor/accel`` blocks (the rows of the accelerometers ``plant.sensors`` names: a
simulated bench may have fewer than three), answers ``sensor/info``, applies ``actuator/drive`` per
revolution (common/control/drive_schedule.py), and declares ``alive/plant``. Pacing: ``speed`` ×
real
time, 0 for unpaced; if the process stalls for more than a revolution the simulated clock
resumes from the wall clock (counted) instead of bursting the backlog out. ``lockstep`` waits
(bounded) for each revolution's drive before simulating it, so closed-loop runs are fast and
deterministic.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from meshguard.common.config import Config
from meshguard.common.control.drive_schedule import DriveSchedule
from meshguard.common.sources.pacing import Pacer
from meshguard.common.sources.plant_config import gear_plant
from meshguard.common.transport.bus import Bus, Inbox, QueryInbox, ZenohBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    SampleBlock,
    SensorInfo,
    tangential_channels,
)

log = logging.getLogger("meshguard.plant")


class LockstepStarved(RuntimeError):
    """Lockstep mode received no drive at all: no allocator/controller is running."""


@dataclass(frozen=True)
class PlantOptions:
    speed: float = 1.0  # × real time; 0 = unpaced
    lockstep: bool = False
    revs: int | None = None  # stop after this many revolutions


class PlantNode:
    """Wires :class:`GearPlant` to the bus. ``run`` returns when done or when ``stop`` is set."""

    def __init__(self, cfg: Config, bus: Bus, opts: PlantOptions) -> None:
        self.cfg, self.bus, self.opts = cfg, bus, opts
        self.plant = gear_plant(cfg)
        self.spr = cfg.gear.samples_per_rev
        self.schedule = DriveSchedule(self.spr)
        self.drives = Inbox("plant")
        self.queries = QueryInbox()
        self.accel = bus.publisher(keys.SENSOR_ACCEL, control=False)
        self.info_seq = 0
        bus.subscribe(keys.ACTUATOR_DRIVE, self.drives)
        bus.queryable(keys.SENSOR_INFO, self.queries)
        bus.declare_alive()
        self.lockstep_timeouts = 0
        self.stalls = 0
        self.rows = list(cfg.plant.sensors)
        self.channels = tangential_channels(rows=self.rows)

    def _answer_queries(self) -> None:
        g, p = self.cfg.gear, self.cfg.plant
        for query in self.queries.drain():
            info = SensorInfo(
                rig=self.bus.rig, seq=self.info_seq, source="plant", fs_hz=g.fs_hz,
                samples_per_rev=self.spr, block_samples=p.block_samples,
                sensor_radius_m=g.sensor_radius_m, actuator_radius_m=g.actuator_radius_m,
                pitch_radius_m=g.pitch_radius_m, pressure_angle_deg=g.pressure_angle_deg,
                gravity_m_per_s2=self.cfg.sensors.gravity_m_per_s2, teeth=g.teeth,
                speed_rpm=g.speed_rpm, next_index=self.plant.next_index,
                late_drives=self.schedule.late, rejected=self.drives.rejects.total,
                lockstep_timeouts=self.lockstep_timeouts, **self.channels)
            self.info_seq += 1
            with query:
                query.reply(query.key_expr, info.encode())

    def _take_drives(self) -> None:
        """Validate queued drives and hand them to the schedule."""
        at_boundary = self.plant.next_index % self.spr == 0
        next_boundary = self.plant.rev if at_boundary else self.plant.rev + 1
        for item in self.drives.drain():
            drive = self.drives.decode(item, ActuatorDrive)
            if drive is None:
                continue
            if drive.forces.shape != (3, self.spr):
                self.drives.rejects.add("shape", f"drive forces {drive.forces.shape}, "
                                                 f"expected (3, {self.spr})")
                continue
            if self.schedule.offer(drive.rev, drive.forces, next_boundary):
                log.debug("late drive for rev %d applies from %d", drive.rev, next_boundary)

    def counters(self) -> dict[str, int]:
        """The plant's own health counters (read on the health thread)."""
        return {"drives": self.schedule.received, "late_drives": self.schedule.late,
                "lockstep_timeouts": self.lockstep_timeouts, "stalls": self.stalls}

    def _wait_for_drive(self, rev: int, stop: threading.Event) -> None:
        first = self.schedule.received == 0
        timeout = (self.cfg.plant.lockstep_start_timeout_s if first
                   else self.cfg.plant.lockstep_timeout_s)
        deadline = time.monotonic() + timeout
        while not stop.is_set():
            self._take_drives()
            self._answer_queries()
            if self.schedule.has_drive_for(rev):
                return
            left = deadline - time.monotonic()
            if left <= 0:
                if first:
                    raise LockstepStarved(
                        f"lockstep: no actuator drive within {timeout:g} s; start the "
                        "allocator and controller (or run without --lockstep)")
                self.lockstep_timeouts += 1
                log.warning("lockstep: no drive for rev %d within %g s; holding", rev, timeout)
                return
            self.bus.wait(stop, left)

    def run(self, stop: threading.Event) -> None:
        fs = self.cfg.gear.fs_hz
        pacer = Pacer(self.opts.speed, resync_source_s=self.spr / fs)
        first_index = self.plant.next_index
        while not stop.is_set():
            if self.opts.revs is not None and self.plant.rev >= self.opts.revs:
                break
            self._take_drives()
            self._answer_queries()
            offset = self.plant.next_index % self.spr
            if offset == 0:
                if self.opts.lockstep:
                    self._wait_for_drive(self.plant.rev, stop)
                    if stop.is_set():
                        break
                self.schedule.start_revolution(self.plant.rev)
            out = self.plant.step(self.schedule.current)
            self.accel.send(SampleBlock, first_index=out.start_index, fs_hz=fs,
                            samples_per_rev=self.spr, angle_rad=float(out.theta[0]),
                            samples=out.sensors[self.rows])
            lag = pacer.stalls
            wait = pacer.delay((self.plant.next_index - first_index) / fs, time.monotonic())
            if pacer.stalls > lag:
                self.stalls = pacer.stalls
                log.warning("plant stalled (> 1 revolution); pacing resumes from now")
            if wait > 0:
                stop.wait(wait)
        log.info("plant stopped at rev %d: %d drives, %d late, %d rejected, %d lockstep "
                 "timeouts, %d stalls", self.plant.rev, self.schedule.received,
                 self.schedule.late, self.drives.rejects.total, self.lockstep_timeouts,
                 self.stalls)


def run(cfg: Config, opts: PlantOptions, stop: threading.Event, credentials: Path) -> int:
    """Run the plant until ``opts.revs`` or ``stop``; returns a process exit code."""
    if opts.speed < 0 or not math.isfinite(opts.speed):
        raise ValueError(f"--speed {opts.speed}: must be ≥ 0 (0 = unpaced)")
    with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "plant", credentials,
                  stop=stop) as bus:
        node = PlantNode(cfg, bus, opts)
        bus.add_counters(node.counters)
        log.info("plant up: rig %s, scenario %s, %g Hz, %d samples/rev, blocks of %d",
                 cfg.rig, cfg.plant.scenario, cfg.gear.fs_hz, node.spr,
                 cfg.plant.block_samples)
        try:
            node.run(stop)
        except LockstepStarved as exc:
            log.error("%s", exc)
            return 1
    return 0
