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
- ``safe`` — once the detector trips (cost rising, or the command at the force limit): zero
  command, adaptation frozen (:meth:`HarmonicController.safe`), until the cause is gone
  (Recovery, below); and while two sensor streams are live at once
  (:meth:`ControlModePolicy.on_conflict`): zero command, the adaptation kept for when one
  stream is left.

Recovery from divergence. In ``safe`` every revolution is judged *clean* when nothing that
tripped the detector is seen in it: its cost does not rise over the previous one (by the
detector's ``rise_ratio``, above its floor) and the command that would cancel it,
``C = −E/Ĝ`` per order (the drive is zero, so ``E`` is the disturbance), needs less than
:data:`RECOVERY_FORCE_MARGIN` of the force limit. After ``recover_revs`` consecutive clean
revolutions the loop leaves ``safe``: the adaptation starts again from a zero command with the
path estimate kept, or, with a probe, from a path measured again (a wrong estimate is what
makes a loop's cost rise). Each further divergence doubles the clean revolutions asked for
(``recover_revs · 2^k`` after the k-th recovery); after ``max_recoveries`` recoveries the
safe state latches (until the controller is restarted). ``recover_revs = 0``: it always
latches.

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
RECOVERY_FORCE_MARGIN = 0.8  # a clean revolution's cancelling command: below this × the limit


@dataclass(frozen=True)
class ControlModeState:
    """What :class:`ControlModePolicy` carries from one revolution to the next."""

    law: hc.HarmonicControllerState
    """The adaptive law's state (command, path estimate Ĝ)."""
    detector: hc.DivergenceDetector | None = None
    """Armed on the first adaptive revolution (None before)."""
    watch: hc.DivergenceState = field(default_factory=hc.DivergenceState)
    diverged: bool = False
    """The loop diverged and is in the safe state (until it recovers: module docstring)."""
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
    clean_revs: int = 0
    """Consecutive clean revolutions in the safe state (Recovery)."""
    safe_cost: float | None = None
    """The previous safe revolution's cost (m²/s⁴)."""
    recoveries: int = 0
    """Times the loop left the safe state."""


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
        Measure the secondary path before adapting (``identify``), and again on leaving the
        safe state; None: the path estimate given to :meth:`initial_state` is trusted.
    recover_revs : int
        Clean revolutions in the safe state before it is left (Recovery); 0: it latches.
    max_recoveries : int
        Times the safe state may be left before it latches.
    """

    law: hc.HarmonicController
    mode: ConfiguredMode
    start_rev: int
    fixed_command_n: ComplexArray
    force_limit_n: float
    divergence_revs: int = 5
    cost_floor_ratio: float = 2.0
    probe: PathProbe | None = None
    recover_revs: int = 0
    max_recoveries: int = 3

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
        for name in ("recover_revs", "max_recoveries"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"Parameter {name}={value!r} is not an int >= 0!")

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
        if state.diverged:
            state = self._judge_safe(state, error_coeffs, cost)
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

    def clean_revs_needed(self, state: ControlModeState) -> int | None:
        """Clean revolutions the safe state asks for before it is left (Recovery); None: it
        latches."""
        if not self.recover_revs or state.recoveries >= self.max_recoveries:
            return None
        return self.recover_revs * 2**state.recoveries

    def _judge_safe(self, state: ControlModeState, error_coeffs: ArrayLike, cost: float
                    ) -> ControlModeState:
        """One revolution in the safe state after divergence: counted clean or not, and the
        state it leaves to once enough were clean (module docstring, Recovery)."""
        needed = self.clean_revs_needed(state)
        if needed is None or state.detector is None:
            return state
        detector = state.detector
        rising = (state.safe_cost is not None and cost > detector.cost_floor
                  and cost > detector.rise_ratio * state.safe_cost)
        demand = float(np.sum(np.abs(np.asarray(error_coeffs) / state.law.g_hat)))
        clean = not rising and demand < RECOVERY_FORCE_MARGIN * self.force_limit_n
        state = replace(state, clean_revs=state.clean_revs + 1 if clean else 0, safe_cost=cost)
        if state.clean_revs < needed:
            return state
        return replace(state, law=self.law.initial_state(state.law.g_hat),
                       watch=detector.reset(), diverged=False, probe=None,
                       identified=state.identified and self.probe is None, clean_revs=0,
                       safe_cost=None, recoveries=state.recoveries + 1)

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
