"""The actuator-force allocator: control/command → actuator/drive (eqs 3.1–3.12).

For each valid command it synthesises the secondary force ΔF(θ) over the addressed revolution,
splits it over the three actuators with ``F = −P0 A⁻¹ R`` (P0 = ΔF), applies the force and
slew limits, checks the equilibrium residuals and publishes the drive and an
:class:`~meshguard.common.wire.messages.AllocatorState` on ``control/state``.

It also reads ``sensor/accel`` — the block headers only — as its clock: time is the sensor
node's, per stream (common/wire/stream_clock.py), so the watchdog counts the sensor node's
revolutions, not wall time, and a restarted sensor node is a new clock with a watchdog of its
own (common/control/watchdog.py); a block that jumps inside its stream is rejected as
``clock_jump``. Drives are addressed in the stream the clock is (``stream_epoch``); a command
addressed in another stream is refused (``stream``). When the sensor node has run
``watchdog_revs`` revolutions past the last one a valid command addressed, it ramps the drive
to zero over the next revolution and then sends zero drives every revolution until commands
return. While two sensor streams are live at once (``sensor_conflict``) no one can tell which
is the gear: every command is driven as zero (within the slew limit) until one is left.
"""

from __future__ import annotations

import logging
import math
import threading
from pathlib import Path

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.config import Config
from meshguard.common.control import allocation
from meshguard.common.control.watchdog import CommandWatchdog, WatchdogState
from meshguard.common.model import actuators
from meshguard.common.transport.bus import Bus, Inbox, StreamInbox, ZenohBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    AllocatorState,
    ControlCommand,
    SampleBlock,
)
from meshguard.common.wire.stream_clock import ClockReading, StreamClock

log = logging.getLogger("meshguard.allocator")
WAIT_S = 1.0  # longest wait for a command or a block before looking again


class AllocatorNode:
    def __init__(self, cfg: Config, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        g = cfg.gear
        self.geometry = {"r": g.actuator_radius_m, "r0": g.pitch_radius_m,
                         "phi": math.radians(g.pressure_angle_deg)}
        self.spr = g.samples_per_rev
        self.fs = g.fs_hz
        self.angle_origin = math.radians(g.initial_angle_deg)  # shaft angle of sample 0
        self.commands = Inbox("allocator")
        self.clock = StreamInbox("allocator-clock", self.spr, maxsize=256,
                                 clock=StreamClock(self.spr))
        self.drive_pub = bus.publisher(keys.ACTUATOR_DRIVE, control=True)
        self.state_pub = bus.publisher(keys.CONTROL_STATE, control=True)
        bus.subscribe(keys.CONTROL_COMMAND, self.commands)
        bus.subscribe(keys.SENSOR_ACCEL, self.clock)
        bus.declare_alive()
        self.last_drive = np.zeros((3, self.spr))
        self.watchdog = CommandWatchdog(cfg.allocator.watchdog_revs)
        self.watch = WatchdogState()
        self.stale = 0
        self.conflict = False  # logged when it changes
        bus.add_counters(self.clock.clock_counters)

    # -- commands ------------------------------------------------------------------------
    def on_command(self, cmd: ControlCommand) -> None:
        refusal = self.watchdog.refusal(self.watch, apply_from_rev=cmd.apply_from_rev,
                                        stream_epoch=cmd.stream_epoch)
        if refusal == "stale":
            self.stale += 1
            self.commands.rejects.add("stale", f"command for rev {cmd.apply_from_rev} after a "
                                               f"drive for rev {self.watch.last_drive_rev}")
            return
        if refusal == "stream":
            self.commands.rejects.add("stream", f"command for rev {cmd.apply_from_rev} of "
                                                f"sensor stream {cmd.stream_epoch:x}; the "
                                                f"clock is stream {self.watch.stream:x}")
            return
        if max(cmd.orders) >= self.spr // 2:
            self.commands.rejects.add("value", f"orders {cmd.orders} reach the Nyquist order")
            return
        theta = self.angle_origin + 2 * np.pi * (cmd.apply_from_rev
                                                 + np.arange(self.spr) / self.spr)
        # two live sensor streams: no one knows which is the gear, so the drive goes to zero
        coeffs = np.zeros(len(cmd.orders), complex) if self.conflict else cmd.w_n - 1j * cmd.v_n
        delta_f = allocation.harmonic_waveform(coeffs, cmd.orders, theta)
        demand = allocation.actuator_forces(delta_f, theta, **self.geometry)
        a = self.cfg.allocator
        forces, clipped, info = allocation.apply_limits(
            demand, max_force_n=a.max_force_n, max_slew_n_per_s=a.max_slew_n_per_s,
            fs=self.fs, previous_last=self.last_drive[:, -1])
        residual = actuators.equilibrium_residuals(forces, delta_f, theta, **self.geometry)
        if clipped:
            log.warning("rev %d: drive clipped (peak demand %.1f N, limit %.1f N)",
                        cmd.apply_from_rev, info.peak_demand_n, a.max_force_n)
        if self.watch.safe:
            log.info("commands are back (rev %d): leaving the safe state", cmd.apply_from_rev)
        self.watch = self.watchdog.on_command(self.watch, cmd.apply_from_rev)
        self._publish(cmd.apply_from_rev, forces, cmd.seq, clipped=clipped, watchdog=False,
                      residual=float(np.abs(residual).max()))

    def _publish(self, rev: int, forces: FloatArray, command_seq: int, *, clipped: bool,
                 watchdog: bool, residual: float = 0.0) -> None:
        stream = self.watch.stream or 0
        self.drive_pub.send(ActuatorDrive, rev=rev, forces=forces, command_seq=command_seq,
                            watchdog=watchdog, clipped=clipped, stream_epoch=stream)
        self.last_drive = forces
        self.state_pub.send(AllocatorState, rev=rev, peak_force_n=float(np.abs(forces).max()),
                            max_residual=residual, clipped=clipped, watchdog=watchdog,
                            rejected=self.commands.rejects.total, stale=self.stale,
                            sensor_conflict=self.conflict, stream_epoch=stream)

    # -- clock and watchdog ---------------------------------------------------------------
    def on_block(self, block: SampleBlock, reading: ClockReading) -> None:
        conflict = self.clock.clock_state.conflict
        if conflict != self.conflict:
            self.conflict = conflict
            if conflict:
                log.error("two sensor streams are live on %s at once: zero drive until one "
                          "is left", keys.SENSOR_ACCEL)
            else:
                log.warning("one sensor stream is left (epoch %x): commands are driven again",
                            reading.epoch)
        if reading.kind not in ("on_track", "new_track"):
            return
        if reading.kind == "new_track" and self.watch.stream is not None:
            self.last_drive = np.zeros((3, self.spr))  # a restarted node holds no drive
        self.fs = block.fs_hz  # (its samples_per_rev is ours: the inbox rejects others)
        self.angle_origin = block.angle_rad - 2 * np.pi * block.first_index / self.spr
        self.watch, action = self.watchdog.on_reading(self.watch, reading)
        if action is None:
            return
        if action.kind == "ramp":
            log.warning("watchdog: no fresh command for ≥ %d sensor revolutions (the last "
                        "addressed rev %s); ramping the drive to zero over rev %d",
                        self.watchdog.timeout_revs, self.watch.last_commanded, action.rev)
            forces = allocation.ramp_to_zero(self.last_drive)
        else:
            forces = np.zeros((3, self.spr))
        self._publish(action.rev, forces, -1, clipped=False, watchdog=True)

    def read_clock(self) -> None:
        """Take the blocks waiting for the clock."""
        for raw in self.clock.drain():
            clocked = self.clock.read(raw)
            if clocked is not None:
                self.on_block(*clocked)

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.bus.wait(stop, WAIT_S)
            for raw in self.commands.drain():
                cmd = self.commands.decode(raw, ControlCommand)
                if cmd is None:
                    continue
                if cmd.stream_epoch and cmd.stream_epoch != self.watch.stream:
                    self.read_clock()  # it may name a new stream whose blocks wait there
                self.on_command(cmd)
            self.read_clock()
        log.info("allocator stopped: %d drives, %d rejected %s, %d stale", self.drive_pub.seq,
                 self.commands.rejects.total, dict(self.commands.rejects.counts), self.stale)


def run(cfg: Config, stop: threading.Event, credentials: Path) -> int:
    with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "allocator", credentials,
                  stop=stop) as bus:
        node = AllocatorNode(cfg, bus)
        log.info("allocator up: rig %s, limits %.0f N, %.3g N/s, watchdog %d revs", cfg.rig,
                 cfg.allocator.max_force_n, cfg.allocator.max_slew_n_per_s,
                 cfg.allocator.watchdog_revs)
        node.run(stop)
    return 0
