"""The adaptive harmonic controller: sensor/accel → control/command + control/state (§4).

Revolutions are assembled by sample index (common/dsp/revolution.py). The error ε: when the
sensor stream has the report's three tangential sensors (``sensor/info``, asked on every new
stream: common/wire/sensor_layout.py), their readings are fused into the torsional acceleration
(common/model/sensors.py) and referred back to the mesh, ε = x'', with the gear model's secondary
path; otherwise ε is the channel ``controller.error_channel`` (a housing accelerometer, one
sensor on the gear), whose path no model gives: it is measured first (``identify``: a probe
command, common/control/path_probe.py) and tracked by recursive identification after. A stream with
neither gets zero commands (said in the log, counted as ``blind`` revolutions). Once per
revolution i it measures ε's coefficients at the controlled orders over exactly that
revolution, updates the command (common/control/harmonic_control.py, eqs 4.1–4.5) and addresses it
to revolution ``i + 1 + delay_revs``. Modes: ``off`` (zero command), ``fixed`` (ΔF = αF cos Nθ,
eq. 2.22) and ``adaptive``; before ``control_start_rev`` it behaves as ``off``. A diverged loop
falls back to ``safe`` (zero command) and leaves it after ``controller.recover_revs`` clean
revolutions, twice as many after each recovery, at most ``controller.max_recoveries`` times
(common/control/control_mode.py, Recovery).

Time is the sensor node's, per stream (common/wire/stream_clock.py): only the blocks of the
stream that is the clock are assembled (a block that jumps inside its stream is rejected as
``clock_jump``), and commands are addressed in that stream (``stream_epoch``). A new stream (a
restarted sensor node) keeps the adaptation: the latest command is sent again in the new
stream and adaptation resumes once it is in force (``ControlModePolicy.hold``). While two
streams are live at once the command is zero and ``control/state`` says ``sensor_conflict``
(``ControlModePolicy.on_conflict``) until one is left.

It also listens to the allocator's state on ``control/state``: when the allocator's watchdog
has zeroed the drive of the stream that runs (commands came too late), the adaptation restarts
from a zero command instead of winding up against a drive that is not applied.

At start-up, until a sample block arrives (a lockstep plant waits for drives before it
publishes), it sends zero commands for the first ``1 + delay_revs`` revolutions every
``HELLO_PERIOD_S`` so that the loop can start whichever process comes up first.
"""

from __future__ import annotations

import cmath
import dataclasses
import logging
import math
import threading
import time
from pathlib import Path
from typing import cast

import numpy as np

from meshguard.common.config import Config
from meshguard.common.control import harmonic_control as hc
from meshguard.common.control.control_mode import ConfiguredMode, ControlModePolicy
from meshguard.common.control.path_probe import PathProbe
from meshguard.common.dsp.revolution import Revolution
from meshguard.common.model import sensors
from meshguard.common.model.actuators import max_force_ratio
from meshguard.common.transport.bus import Bus, Inbox, SampleInbox, ZenohBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    AllocatorState,
    ControlCommand,
    ControllerState,
    bounded_force,
)
from meshguard.common.wire.sensor_layout import LayoutError, error_rows
from meshguard.common.wire.stream_clock import StreamClock
from meshguard.services.sensor_stream import ask_layout

log = logging.getLogger("meshguard.controller")
HELLO_WAIT_S = 0.5
HELLO_PERIOD_S = 1.0
WAIT_S = 1.0  # longest wait for a block or a state before looking again
IDENTIFY_MIN_EXCITATION = 1e-3  # m/s²: skip RLS updates whose predicted change is below this


class ControllerNode:
    def __init__(self, cfg: Config, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        c, g = cfg.controller, cfg.gear
        self.orders = c.orders
        self.spr = g.samples_per_rev
        law = hc.HarmonicController(
            orders=c.orders, step_size=c.step_size, leakage=c.leakage, delay_revs=c.delay_revs,
            identify=c.identify, min_excitation=IDENTIFY_MIN_EXCITATION if c.identify else 0.0)
        fusion = ControlModePolicy(
            law=law, mode=cast(ConfiguredMode, c.mode), start_rev=c.control_start_rev,
            fixed_command_n=np.array([g.alpha * g.load_n if o == g.teeth else 0.0
                                      for o in c.orders], dtype=complex),
            # the command amplitude whose actuator share reaches the force limit (eq. 3.12)
            force_limit_n=cfg.allocator.max_force_n / max_force_ratio(
                g.actuator_radius_m, g.pitch_radius_m, math.radians(g.pressure_angle_deg)),
            divergence_revs=c.divergence_revs, recover_revs=c.recover_revs,
            max_recoveries=c.max_recoveries)
        model = hc.model_secondary_path(
            c.orders, mass_kg=g.mass_kg, damping_ratio=g.damping_ratio,
            k0_n_per_m=g.k0_n_per_m, shaft_hz=g.shaft_hz, fs=g.fs_hz, measurement="bandlimited")
        self.fusion = (fusion, model * cmath.exp(1j * math.radians(c.path_phase_error_deg)))
        # a channel's path is unknown: probe it, then identify it online (the start value
        # of the estimate is a placeholder the probe replaces)
        self.channel = (dataclasses.replace(
            fusion, law=dataclasses.replace(law, identify=True,
                                            min_excitation=IDENTIFY_MIN_EXCITATION),
            probe=PathProbe(len(c.orders), amplitude_n=c.probe_force_n,
                            hold_revs=c.probe_hold_revs)), np.ones(len(c.orders)))
        self.policy = fusion
        self.control = fusion.initial_state(self.fusion[1])
        self.rows: tuple[int, ...] | None = (0, 1, 2)  # of the error; None: no error signal
        self.track = 0  # of the clock, that self.rows was chosen for (0: none yet)
        self.blind = 0  # revolutions with no error signal (zero commands)
        self.inbox = SampleInbox("controller", self.spr, channels=None,
                                 clock=StreamClock(self.spr))
        self.allocator = Inbox("controller-allocator", maxsize=256)
        self.cmd_pub = bus.publisher(keys.CONTROL_COMMAND, control=True)
        self.state_pub = bus.publisher(keys.CONTROL_STATE, control=True)
        bus.subscribe(keys.SENSOR_ACCEL, self.inbox)
        bus.subscribe(keys.CONTROL_STATE, self.allocator)
        self.late = 0
        bus.add_counters(lambda: {"late_commands": self.late, "blind_revolutions": self.blind,
                                  "watchdog_restarts": self.control.restarts,
                                  "probe_retries": self.control.probe_retries,
                                  "safe_recoveries": self.control.recoveries})
        bus.add_counters(self.inbox.clock_counters)
        bus.declare_alive()

    def on_allocator(self, s: AllocatorState) -> None:
        """The allocator's watchdog state (``ControlModePolicy.on_watchdog``), unless it is
        about another stream's revolutions."""
        if s.stream_epoch and s.stream_epoch != self.inbox.epoch:
            return
        before = self.control.restarts
        self.control = self.policy.on_watchdog(self.control, s.watchdog)
        if self.control.restarts > before:
            log.warning("rev %d: the allocator's watchdog zeroed the drive; restarting the "
                        "adaptation from zero", s.rev)

    def on_new_stream(self, rev: int) -> None:
        """Choose the error's rows for the stream that just started, whose first revolution
        is ``rev`` (and the policy: the gear model's path for the fusion, probe and
        identification for a channel); the adaptation starts afresh when the choice changes,
        and otherwise carries on from where it was (``ControlModePolicy.hold``)."""
        first, self.track = self.track == 0, self.inbox.clock_state.tracks
        layout = ask_layout(self.bus, self.inbox.stream_channels, log)
        try:
            rows = None if layout is None else error_rows(
                layout, self.cfg.controller.error_channel)
        except LayoutError as exc:
            log.error("%s: the actuators get zero commands", exc)
            rows = None
        policy, g_start = self.fusion if rows is not None and len(rows) == 3 else self.channel
        if rows is not None and layout is not None and (rows != self.rows
                                                         or policy is not self.policy):
            if policy is self.fusion[0]:
                log.info("error signal: the fusion of rows %s (gear model's path)", rows)
            else:
                log.info("error signal: channel %s (its path measured by a probe of %g N, "
                         "then identified)", layout.names[rows[0]],
                         self.cfg.controller.probe_force_n)
            self.policy, self.control = policy, policy.initial_state(g_start)
        elif not first:
            self.control = self.policy.hold(self.control, rev)
            log.info("a new sensor stream from rev %d: its latest command is sent again, "
                     "adaptation resumes at rev %s", rev, self.control.resume_rev)
        self.rows = rows

    def error_of(self, r: Revolution) -> np.ndarray:
        """ε over revolution ``r``: x'' (m/s²) from the fusion, or the channel's samples."""
        assert self.rows is not None
        if len(self.rows) == 1:
            return r.samples[self.rows[0]]
        g = self.cfg.gear
        return sensors.mesh_acceleration(  # x'', m/s²
            r.samples[list(self.rows)], sensor_radius_m=g.sensor_radius_m,
            pitch_radius_m=g.pitch_radius_m, pressure_angle_deg=g.pressure_angle_deg)

    def on_conflict(self, rev: int) -> None:
        """Whether two sensor streams are live at once (``ControlModePolicy.on_conflict``)."""
        conflict = self.inbox.clock_state.conflict
        if conflict != self.control.conflict:
            if conflict:
                log.error("rev %d: two sensor streams are live on %s at once: zero commands "
                          "until one is left", rev, keys.SENSOR_ACCEL)
            else:
                log.warning("rev %d: one sensor stream is left; the adaptation resumes", rev)
        self.control = self.policy.on_conflict(self.control, conflict, rev)

    def on_revolution(self, r: Revolution) -> None:
        if self.inbox.clock_state.tracks != self.track:
            self.on_new_stream(r.rev)
        self.on_conflict(r.rev)
        apply_from = r.rev + 1 + self.cfg.controller.delay_revs
        stream = self.inbox.epoch or 0
        if self.rows is None:
            self.blind += 1
            zeros = np.zeros(len(self.orders))
            self.cmd_pub.send(ControlCommand, apply_from_rev=apply_from, orders=self.orders,
                              w_n=zeros, v_n=zeros, mode="off", stream_epoch=stream)
            return
        error = self.error_of(r)
        coeffs = hc.revolution_coefficients(error, self.orders, spr=self.spr,
                                            theta_start=r.angle_rad)
        cost = hc.revolution_cost(error)
        was_diverged = self.control.diverged
        self.control, mode, command = self.policy.update(self.control, rev=r.rev,
                                                         error_coeffs=coeffs, cost=cost)
        if self.control.diverged and not was_diverged:
            needed = self.policy.clean_revs_needed(self.control)
            log.error("rev %d: control diverged (%s); falling back to the safe state, %s",
                      r.rev, self.control.watch.reason, "for good" if needed is None else
                      f"until {needed} clean revolutions")
        elif was_diverged and not self.control.diverged:
            log.warning("rev %d: leaving the safe state, the cause gone (recovery %d of %d)",
                        r.rev, self.control.recoveries, self.policy.max_recoveries)
        command = bounded_force(command)  # whatever the input, the command can be sent
        if self.inbox.backlog_samples() > self.cfg.controller.delay_revs * self.spr:
            # samples of revolution apply_from are already waiting: the command is late
            self.late += 1
        self.cmd_pub.send(ControlCommand, apply_from_rev=apply_from, orders=self.orders,
                          w_n=command.real.copy(), v_n=-command.imag, mode=mode,
                          stream_epoch=stream)
        g_hat = self.control.law.g_hat
        self.state_pub.send(
            ControllerState, rev=r.rev, mode=mode, cost=cost, orders=self.orders,
            error_amplitude=np.abs(coeffs), command_w=command.real.copy(),
            command_v=-command.imag, path_re=g_hat.real.copy(), path_im=g_hat.imag.copy(),
            late=self.late, rejected=self.inbox.rejects.total,
            gaps=self.inbox.lost,
            clipped=bool(self.control.watch.limited_revs > 0),
            watchdog=self.control.watchdog, diverged=self.control.diverged,
            sensor_conflict=self.control.conflict, stream_epoch=stream)

    def hello(self, stop: threading.Event) -> None:
        """Until the first sample block arrives, send zero commands for the first
        ``1 + delay_revs`` revolutions every ``HELLO_PERIOD_S`` (a lockstep plant waits for
        drives before it publishes, and may start after us)."""
        deadline = time.monotonic() + HELLO_WAIT_S
        zeros = np.zeros(len(self.orders))
        while not stop.is_set() and not self.inbox.peek():
            if time.monotonic() >= deadline:
                for rev in range(self.cfg.controller.delay_revs + 1):
                    self.cmd_pub.send(ControlCommand, apply_from_rev=rev, orders=self.orders,
                                      w_n=zeros, v_n=zeros, mode="off")
                log.info("no samples yet: sent zero commands for revolutions 0–%d",
                         self.cfg.controller.delay_revs)
                deadline = time.monotonic() + HELLO_PERIOD_S
            self.bus.wait(stop, max(0.0, deadline - time.monotonic()))

    def run(self, stop: threading.Event) -> None:
        self.hello(stop)
        while not stop.is_set():
            for raw in self.allocator.drain():
                msg = self.allocator.decode_one_of(raw, (AllocatorState, ControllerState))
                if isinstance(msg, AllocatorState):
                    self.on_allocator(msg)
            for rev in self.inbox.next_revolutions(timeout=0):  # one block
                self.on_revolution(rev)
            if not self.inbox.peek():
                self.bus.wait(stop, WAIT_S)
        log.info("controller stopped: %d commands, %d late, %d rejected %s, %d gaps, %d "
                 "restarts after the allocator's watchdog, %d blind revolutions",
                 self.cmd_pub.seq, self.late, self.inbox.rejects.total,
                 dict(self.inbox.rejects.counts), self.inbox.lost, self.control.restarts,
                 self.blind)


def run(cfg: Config, stop: threading.Event, credentials: Path) -> int:
    with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "controller", credentials,
                  stop=stop) as bus:
        node = ControllerNode(cfg, bus)
        c = cfg.controller
        log.info("controller up: rig %s, mode %s from rev %d, orders %s, μ = %g, identify %s",
                 cfg.rig, c.mode, c.control_start_rev, list(c.orders), c.step_size, c.identify)
        node.run(stop)
    return 0
