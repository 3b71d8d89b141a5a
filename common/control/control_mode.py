"""The controller's mode selection and divergence arming, as an immutable state in and out.

Once per revolution i the controller service hands :meth:`ControlModePolicy.update` the
error coefficients E_i and the cost of that revolution; it returns the new state, the mode the
command came from and the command C (N, complex per order, eq. 4.4), to apply from revolution
``i + 1 + delay_revs``. Modes:

- ``off`` — zero command: the configured mode is ``off``, or ``i < start_rev`` in the first
  stream (a baseline without control; a restarted sensor node, counting from 0 again, does
  not make the loop run ``off`` again);
- ``fixed`` — the open-loop command of eq. 2.22 (``ΔF = αF cos Nθ``);
- ``adaptive`` — :class:`~meshguard.common.control.harmonic_control.HarmonicController` (eqs
4.3–4.5). The
  divergence detector is armed on the first adaptive revolution, with a cost floor of
  ``cost_floor_ratio`` times that revolution's cost (the cost without control), so that a
  converging loop's ringing never trips it;
- ``identify`` — with a :class:`~meshguard.common.control.path_probe.PathProbe` (an error channel
whose
  secondary path no model gives): before the first adaptive revolution the probe's commands
  measure the path; ``adaptive`` then starts from that estimate. A probe whose revolutions
  were lost starts over;
- ``safe`` — latched once the detector trips (cost rising, or the command at the force
  limit): zero command, adaptation frozen (:meth:`HarmonicController.safe`); and, without
  latching, while two sensor streams are live at once (:meth:`ControlModePolicy.on_conflict`):
  zero command, the adaptation kept for when one stream is left.

Interruptions (:meth:`ControlModePolicy.hold`). A new sensor stream (a restarted sensor node:
its revolutions count from 0 again, and it holds no drive) or the end of a conflict (the drive
was zero) does not cost the adaptation: the converged command and the path estimate belong to
the gear, so the latest command is sent again, addressed in the stream that now runs, and the
adaptation resumes on the second revolution it is in force, ``2 + delay_revs`` revolutions on
(:data:`RESUME_AFTER_REVS`): the revolutions before were measured without it, and in the first
one under it the mesh rings, struck by the drive stepping on at its first sample (the
oscillator of eq. 2.19; measured: 16 times the cost without control, once). Their errors are
not adapted on, and the divergence watch starts afresh (their cost is no evidence of
divergence).

The allocator's watchdog (:meth:`ControlModePolicy.on_watchdog`): when it zeroes the drive,
what the controller believes it applied is no longer what the gear gets, so the adaptation
restarts from a zero command, keeping the path estimate, instead of winding up against a
drive that is not there (a probe under way starts over: its revolutions were not driven).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import ComplexArray
from meshguard.common.control import harmonic_control as hc
from meshguard.common.control.path_probe import PathProbe, ProbeState
from meshguard.common.wire.messages import Mode

ConfiguredMode = Literal["off", "fixed", "adaptive"]
RESUME_AFTER_REVS = 1  # revolutions under the resent command before adapting on it again


@dataclass(frozen=True)
class ControlModeState:
    """What :class:`ControlModePolicy` carries from one revolution to the next."""

    law: hc.HarmonicControllerState
    """The adaptive law's state (command, path estimate Ĝ)."""
    detector: hc.DivergenceDetector | None = None
    """Armed on the first adaptive revolution (None before)."""
    watch: hc.DivergenceState = field(default_factory=hc.DivergenceState)
    diverged: bool = False
    """Latched: the loop diverged and is in the safe state."""
    watchdog: bool = False
    """The allocator's watchdog had zeroed the drive at its last report."""
    restarts: int = 0
    """Adaptations restarted from zero after the watchdog."""
    probe: ProbeState | None = None
    """The path probe under way (None: not started, or done)."""
    identified: bool = False
    """The path estimate came from the probe (always False without one)."""
    probe_retries: int = 0
    """Probes started over (revolutions lost, or no estimate)."""
    resume_rev: int | None = None
    """Held after an interruption: the latest command is sent, unadapted, before this
    revolution (None: not held)."""
    conflict: bool = False
    """Two sensor streams are live at once (zero command, mode ``safe``)."""
    started: bool = False
    """Revolution ``start_rev`` was reached (in any stream): the configured mode is in force."""


@dataclass(frozen=True)
class ControlModePolicy:
    """Mode selection and divergence arming of the harmonic controller.

    Parameters
    ----------
    law : HarmonicController
        The adaptive law (orders, step size, delay, identification).
    mode : {"off", "fixed", "adaptive"}
        The configured mode, in force from ``start_rev`` on.
    start_rev : int
        Revolutions before this one run as ``off`` (a baseline without control).
    fixed_command_n : array_like, complex, shape (n_orders,)
        The ``fixed`` mode's command C = w − jv, N.
    force_limit_n : float
        Command amplitude (N, Σ over orders of |C|) at which the actuators reach their force
        limit (eq. 3.12): the detector counts revolutions at or above it.
    divergence_revs : int
        Consecutive revolutions of rising cost (or at the limit) that mean divergence.
    cost_floor_ratio : float
        The detector's cost floor over the first adaptive revolution's cost.
    probe : PathProbe or None
        Measure the secondary path before adapting (``identify``); None: the path estimate
        given to :meth:`initial_state` is trusted.
    """

    law: hc.HarmonicController
    mode: ConfiguredMode
    start_rev: int
    fixed_command_n: ComplexArray
    force_limit_n: float
    divergence_revs: int = 5
    cost_floor_ratio: float = 2.0
    probe: PathProbe | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("off", "fixed", "adaptive"):
            raise ValueError(f"Parameter mode={self.mode!r} is not off, fixed or adaptive!")
        fixed = np.asarray(self.fixed_command_n, dtype=np.complex128)
        if fixed.shape != (len(self.law.orders),):
            raise ValueError(f"Parameter fixed_command_n has shape {fixed.shape}, not "
                             f"({len(self.law.orders)},)!")
        object.__setattr__(self, "fixed_command_n", fixed)
        if not self.force_limit_n >= 0:
            raise ValueError(f"Parameter force_limit_n={self.force_limit_n!r} is not >= 0!")
        if not self.cost_floor_ratio >= 0:
            raise ValueError(f"Parameter cost_floor_ratio={self.cost_floor_ratio!r} is not "
                             f">= 0!")

    def initial_state(self, g_hat: ArrayLike) -> ControlModeState:
        """Zero command, path estimate ``g_hat`` ((n_orders,) complex, non-zero)."""
        return ControlModeState(law=self.law.initial_state(g_hat))

    def mode_for(self, state: ControlModeState, rev: int) -> Mode:
        """The mode of the command computed after revolution ``rev`` (``adaptive`` may still
        become ``identify`` in :meth:`update`)."""
        if state.diverged or state.conflict:
            return "safe"
        if rev < self.start_rev and not state.started:
            return "off"
        return self.mode

    def _identify(self, probe: PathProbe, state: ControlModeState, rev: int,
                  error_coeffs: ArrayLike) -> tuple[ControlModeState, ComplexArray | None]:
        """One probe revolution: the new state and the probe command after ``rev``, or None
        for the command once the path is identified (the adaptive law takes over)."""
        apply_from = rev + 1 + self.law.delay_revs
        running = state.probe or probe.start(apply_from)
        running = probe.observe(running, rev, error_coeffs)
        if probe.finished(running, rev):
            g_hat = probe.estimate(running)
            if g_hat is not None:
                return replace(state, law=self.law.initial_state(g_hat), probe=None,
                               identified=True), None
            running = probe.start(apply_from)
            state = replace(state, probe_retries=state.probe_retries + 1)
        return replace(state, probe=running), probe.command_for(running, apply_from)

    def update(self, state: ControlModeState, *, rev: int, error_coeffs: ArrayLike,
               cost: float) -> tuple[ControlModeState, Mode, ComplexArray]:
        """One revolution: the new state, the mode and the command C (N) after ``rev``.

        ``error_coeffs`` are E_rev ((n_orders,) complex, m/s²); ``cost`` is that revolution's
        cost (eq. 4.1, m²/s⁴). The revolution on which the detector trips already returns
        ``safe`` and a zero command.
        """
        mode = self.mode_for(state, rev)
        if not state.started and rev >= self.start_rev:
            state = replace(state, started=True)
        if mode == "fixed":
            return state, mode, self.fixed_command_n
        if mode != "adaptive":
            return state, mode, np.zeros(len(self.law.orders), dtype=np.complex128)
        if state.resume_rev is not None:
            if rev < state.resume_rev:  # measured without the command: held, not adapted on
                held: Mode = ("identify" if self.probe is not None and not state.identified
                              else mode)
                return state, held, state.law.command
            state = replace(state, resume_rev=None)
        if self.probe is not None and not state.identified:
            state, probing = self._identify(self.probe, state, rev, error_coeffs)
            if probing is not None:
                return state, "identify", probing
        detector, watch = state.detector, state.watch
        if detector is None:
            detector = hc.DivergenceDetector(rise_revs=self.divergence_revs,
                                             cost_floor=self.cost_floor_ratio * cost)
            watch = detector.reset()
        law = self.law.update(state.law, error_coeffs)
        at_limit = float(np.sum(np.abs(law.command))) >= self.force_limit_n
        watch = detector.update(watch, cost, at_limit=at_limit)
        if watch.diverged:
            law = self.law.safe(law)
            return (replace(state, law=law, detector=detector, watch=watch, diverged=True),
                    "safe", law.command)
        return replace(state, law=law, detector=detector, watch=watch), mode, law.command

    def hold(self, state: ControlModeState, rev: int) -> ControlModeState:
        """The drive was interrupted before revolution ``rev``, the next one to be updated
        (module docstring, Interruptions): from the command after ``rev`` on the latest
        command is sent again, and the adaptation resumes at ``rev + 1 + delay_revs +
        RESUME_AFTER_REVS``. A
        probe under way starts over; a diverged loop stays safe."""
        if state.diverged:
            return state
        watch = state.watch if state.detector is None else state.detector.reset()
        return replace(state, law=self.law.resume(state.law), watch=watch, probe=None,
                       resume_rev=rev + 1 + self.law.delay_revs + RESUME_AFTER_REVS)

    def on_conflict(self, state: ControlModeState, conflict: bool, rev: int
                    ) -> ControlModeState:
        """Whether two sensor streams are live at once, before revolution ``rev`` is updated:
        while they are, the command is zero (``safe``) and the adaptation waits; when one is
        left, it resumes as after any interruption (:meth:`hold`)."""
        if conflict == state.conflict:
            return state
        if conflict:
            return replace(state, conflict=True)
        return self.hold(replace(state, conflict=False), rev)

    def on_watchdog(self, state: ControlModeState, watchdog: bool) -> ControlModeState:
        """The allocator reports whether its watchdog has zeroed the drive. On the report
        that it just did (and unless diverged), the adaptation restarts from a zero command
        with the path estimate kept."""
        if watchdog and not state.watchdog and not state.diverged:
            return replace(state, law=self.law.initial_state(state.law.g_hat), probe=None,
                           watchdog=True, restarts=state.restarts + 1)
        return replace(state, watchdog=watchdog)
