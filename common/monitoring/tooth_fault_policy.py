"""The monitor's tooth-fault judgement, as an immutable state in and out: learning gate,
control-transient allowance, evidence and alarm thresholds, hysteresis.

Per analysed revolution the monitor service hands :meth:`ToothFaultPolicy.update` the
residual's rms (``meshguard.common.monitoring.analysis.analyse_revolution``) and the step of the
control command applied at the start of that revolution (:meth:`CommandHistory.step_n`); it returns
the new state and a :class:`ToothVerdict`.

Control transients. A revolution in which the applied command stepped rings the mesh at its
natural frequency from 0°, like a crack's edge would. The policy predicts that ringing's rms
(``fault_detection.step_ringing_rms``, an upper bound) and

- does not learn the baseline from a revolution whose ringing exceeds ``learn_ringing_share``
  of its own residual rms (or of the floor);
- does not judge a revolution whose ringing exceeds ``skip_ringing_share`` of the healthy
  level (the baseline's median, or the floor before there is one): it would drown a fault
  (counted as a control transient);
- adds the ringing in quadrature to the expected residual of the revolutions it judges.

Baseline. Learned (``fault_detection.BaselineLearner``: the median and the scaled MAD) over
the first ``baseline_revs`` admitted revolutions from ``skip_revs`` on (the plant's start-up
ringing), or given (a baseline file, the alert store). Evidence of a fault: the residual rms
above the expected level by ``evidence_sigma`` scaled MADs, by the factor ``evidence_factor``
and above the floor (``Baseline.exceeds``). The ratio of the residual rms to the healthy level
(never below the floor: a noise-free simulation's baseline is round-off) grades a raised
alert: ``alarm`` from ``alarm_ratio``, ``warning`` below.
:class:`~meshguard.common.monitoring.fault_detection.Hysteresis` raises on the first revolution of
evidence and clears after ``clear_revs`` quiet judged ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import ComplexArray
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring.fault_detection import Change

Severity = Literal["warning", "alarm"]


@dataclass(frozen=True)
class CommandHistory:
    """The controller's commands C (complex per order, N) by the revolution after which each
    was computed; the one computed after revolution i is applied from ``i + 1 + delay_revs``.
    Keeps the latest ``memory_revs`` revolutions (the monitor may lag the loop)."""

    delay_revs: int
    memory_revs: int = 256
    commands: Mapping[int, ComplexArray] = field(default_factory=dict)

    def add(self, rev: int, command_n: ArrayLike) -> CommandHistory:
        """With the command computed after ``rev``; commands older than ``memory_revs``
        before it are forgotten."""
        kept = {r: c for r, c in self.commands.items() if r >= rev - self.memory_revs}
        kept[rev] = np.asarray(command_n, dtype=np.complex128)
        return replace(self, commands=kept)

    def applied(self, rev: int) -> ComplexArray | None:
        """The command in force during revolution ``rev``, if known."""
        return self.commands.get(rev - 1 - self.delay_revs)

    def step_n(self, rev: int) -> float:
        """``Σ_n |C_n(rev) − C_n(rev − 1)|`` (N) of the applied commands: the force step at
        the start of revolution ``rev``; 0 if either command is unknown. The revolutions
        ``0 … delay_revs`` of a stream run on the controller's zero start-up commands, so
        the first computed command is a step from zero."""
        now, before = self.applied(rev), self.applied(rev - 1)
        if before is None and now is not None and rev - 1 <= self.delay_revs:
            before = np.zeros_like(now)
        if now is None or before is None:
            return 0.0
        return float(np.sum(np.abs(now - before)))

    def relative_step(self, rev: int) -> float:
        """``Σ_n |C_n(rev) − C_n(rev − 1)| / Σ_n |C_n(rev)|``: how much the applied command
        changed at the start of ``rev`` (0 when unknown or when both are zero; inf for a
        step to a zero command)."""
        step, now = self.step_n(rev), self.applied(rev)
        if step == 0:
            return 0.0
        total = 0.0 if now is None else float(np.sum(np.abs(now)))
        return step / total if total > 0 else math.inf

    def effort_n(self, rev: int) -> float:
        """The command computed after ``rev``, rms over orders (N); 0 if unknown."""
        c = self.commands.get(rev)
        return 0.0 if c is None else float(np.sqrt(np.sum(np.abs(c) ** 2)))


@dataclass(frozen=True)
class ToothFaultState:
    """What :class:`ToothFaultPolicy` carries from one revolution to the next."""

    baseline: fd.Baseline | None
    learner: fd.BaselineLearner
    alert: fd.Hysteresis
    transients: int = 0
    """Revolutions not judged because of a control transient."""


@dataclass(frozen=True)
class ToothVerdict:
    """The judgement of one revolution."""

    ringing_rms_m_per_s2: float
    """Predicted rms of the command step's ringing."""
    transient: bool
    """Not judged: the ringing would drown a fault."""
    learned: fd.Baseline | None
    """The baseline, when this revolution completed its learning."""
    evidence: bool
    """The revolution was judged and is evidence of a tooth fault."""
    change: Change | None
    """The alert's transition on this revolution."""
    ratio: float | None
    """Residual rms over the healthy level (:meth:`ToothFaultPolicy.healthy_ratio`)."""
    severity: Severity
    """Of a raised alert: ``alarm`` from ``alarm_ratio`` on."""


@dataclass(frozen=True)
class ToothFaultPolicy:
    """Thresholds and gates of tooth-fault detection (see the module docstring).

    Parameters
    ----------
    floor_m_per_s2 : float
        Residual rms below which no fault is raised, whatever the baseline (m/s²).
    baseline_revs : int
        Revolutions the baseline is learned over.
    mass_kg, damping_ratio, natural_rad_per_s, revolution_s : float
        The mesh (m, ζ, ω_n = √(k0/m)) and the revolution period, for the ringing of a
        command step (``fault_detection.step_ringing_rms``).
    evidence_sigma, evidence_factor : float
        Evidence: the residual rms above ``expected + evidence_sigma·scaled_mad`` and above
        ``evidence_factor·expected``.
    alarm_ratio : float
        Residual rms over the healthy level from which a fault is an alarm, not a warning.
    learn_ringing_share, skip_ringing_share : float
        The control-transient gates (module docstring).
    skip_revs : int
        Revolutions at the start of a stream (revolution numbers below it: a sensor node
        counts from 0 when it starts) never learned from nor judged: the plant's start-up
        ringing, which decays by e⁻¹⁹ per revolution, is no tooth fault — with a baseline
        from a file or an earlier run it was judged at once and raised a false alarm.
    clear_revs : int
        Quiet judged revolutions before a raised alert clears.
    """

    floor_m_per_s2: float
    baseline_revs: int
    mass_kg: float
    damping_ratio: float
    natural_rad_per_s: float
    revolution_s: float
    evidence_sigma: float = 6.0
    evidence_factor: float = 1.5
    alarm_ratio: float = 3.0
    learn_ringing_share: float = 1.0
    skip_ringing_share: float = 3.0
    skip_revs: int = 1
    clear_revs: int = 5

    def __post_init__(self) -> None:
        for name in ("floor_m_per_s2", "damping_ratio", "evidence_sigma",
                     "learn_ringing_share", "skip_ringing_share"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"Parameter {name}={value!r} is not a finite number >= 0!")
        for name in ("mass_kg", "natural_rad_per_s", "revolution_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"Parameter {name}={value!r} is not a finite number > 0!")
        for name in ("evidence_factor", "alarm_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 1):
                raise ValueError(f"Parameter {name}={value!r} is not a finite number >= 1!")
        for name, least in (("baseline_revs", 1), ("skip_revs", 0), ("clear_revs", 1)):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= least):
                raise ValueError(f"Parameter {name}={value!r} is not an int >= {least}!")

    def initial_state(self, baseline: fd.Baseline | None = None, *, active: bool = False
                      ) -> ToothFaultState:
        """Start with a known ``baseline`` (or learn one), the alert raised if ``active``
        (restored from the alert store)."""
        return ToothFaultState(baseline=baseline, learner=fd.BaselineLearner(),
                               alert=fd.Hysteresis(self.clear_revs, active=active))

    def healthy_level(self, baseline: fd.Baseline | None) -> float:
        """The baseline's median residual rms, never below the floor (m/s²)."""
        return max(baseline.median_m_per_s2 if baseline else 0.0, self.floor_m_per_s2)

    def healthy_ratio(self, baseline: fd.Baseline | None, residual_rms_m_per_s2: float
                      ) -> float | None:
        """Residual rms over the healthy level; None without a baseline or when the level
        is zero (a zero floor and a silent baseline)."""
        level = self.healthy_level(baseline)
        return None if baseline is None or level == 0 else residual_rms_m_per_s2 / level

    def threshold_ratio(self, baseline: fd.Baseline) -> float | None:
        """The residual rms from which a revolution is evidence (without a control
        transient), over the healthy level; None when that level is zero."""
        median = baseline.median_m_per_s2
        return self.healthy_ratio(baseline, max(
            median + self.evidence_sigma * baseline.scaled_mad_m_per_s2,
            self.evidence_factor * median, self.floor_m_per_s2))

    def ringing_rms(self, command_step_n: float) -> float:
        """Rms over a revolution (m/s²) of the ringing a command step (N) starts."""
        return fd.step_ringing_rms(command_step_n, mass_kg=self.mass_kg,
                                   damping_ratio=self.damping_ratio,
                                   natural_rad_per_s=self.natural_rad_per_s,
                                   revolution_s=self.revolution_s)

    def update(self, state: ToothFaultState, *, rev: int, residual_rms_m_per_s2: float,
               command_step_n: float = 0.0) -> tuple[ToothFaultState, ToothVerdict]:
        """Judge revolution ``rev`` from its residual rms (m/s²) and the step (N) of the
        command applied from its start. A non-finite residual is neither learned from nor
        judged."""
        residual = residual_rms_m_per_s2
        ringing = self.ringing_rms(command_step_n)
        transient = ringing > self.skip_ringing_share * self.healthy_level(state.baseline)
        state = replace(state, transients=state.transients + transient)
        learned = None
        if (state.baseline is None and rev >= self.skip_revs and math.isfinite(residual)
                and ringing <= self.learn_ringing_share * max(residual, self.floor_m_per_s2)):
            learner = state.learner.add(residual)
            if learner.n >= self.baseline_revs:
                learned = learner.baseline()
            state = replace(state, learner=learner, baseline=learned)
        baseline = state.baseline
        if baseline is None or transient or rev < self.skip_revs or not math.isfinite(residual):
            return state, ToothVerdict(ringing, transient, learned, False, None, None,
                                       "warning")
        evidence = baseline.exceeds(residual, sigma=self.evidence_sigma,
                                    factor=self.evidence_factor, floor=self.floor_m_per_s2,
                                    known_rms=ringing)
        alert, change = state.alert.update(evidence)
        alarm = residual >= self.alarm_ratio * self.healthy_level(baseline)
        severity: Severity = "alarm" if alarm else "warning"
        ratio = self.healthy_ratio(baseline, residual)
        return (replace(state, alert=alert),
                ToothVerdict(ringing, transient, learned, evidence, change, ratio, severity))
