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

Whose step. The step is the larger of the controller's own (:meth:`CommandHistory.step_n`)
and the one the allocator actually drove (:meth:`DriveHistory.step_n`, from its
``allocator_state``): a command from anyone else, a watchdog ramp or a drive zeroed during a
sensor conflict steps the mesh as much as the controller's own step does.

Suspensions. While the monitor cannot trust what it hears -- two sensor streams are live at
once (``sensor_conflict``), or the actuators saturate (``actuator_saturation``: the drive is not
what was commanded, and a forged or runaway command rings the mesh far beyond any step the
policy allows for) -- the caller names the reason (:data:`Suspension`) and the policy neither
learns from nor judges the revolution, nor the ``settle_revs`` revolutions after the last one
so named (the ringing, and the analysis window that still holds the disturbed revolution);
the verdict says why (:attr:`ToothVerdict.suspended`), a raised alert is neither raised again
nor cleared meanwhile.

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
Suspension = Literal["sensor_conflict", "actuator_saturation"]
SUSPENSIONS: tuple[Suspension, ...] = ("sensor_conflict", "actuator_saturation")
"""Why fault judgement may be suspended (module docstring), in the order they are named."""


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
class DriveRecord:
    """What the allocator drove over one revolution: the peak actuator force (N), whether the
    force or slew limits clipped it and whether its watchdog ramped it (from the drive held
    to zero within the revolution)."""

    peak_force_n: float
    clipped: bool
    ramped: bool = False


@dataclass(frozen=True)
class DriveHistory:
    """The allocator's drives (``allocator_state``) by (sensor stream, revolution): what was
    actually applied, whoever commanded it. Keeps the latest ``memory_revs`` drives.

    ``force_ratio`` is the peak actuator force per N of the mesh force's amplitude,
    ``|f/P0|_max`` of eq. 3.12 (``meshguard.common.model.actuators.max_force_ratio``). For
    drives ``f = P0(θ) g(θ)`` of two commands C and C', ``|max|f| − max|f'|| ≤ max|f − f'| ≤
    |f/P0|_max Σ_n |C_n − C'_n|``, so a change of the peak force bounds the command step from
    below: ``Σ_n |ΔC_n| ≥ |Δ peak| / |f/P0|_max``.
    """

    force_ratio: float
    memory_revs: int = 256
    drives: Mapping[tuple[int, int], DriveRecord] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.force_ratio) and self.force_ratio > 0):
            raise ValueError(f"Parameter force_ratio={self.force_ratio!r} is not a finite "
                             "number > 0!")

    def add(self, stream_epoch: int, rev: int, *, peak_force_n: float, clipped: bool,
            ramped: bool = False) -> DriveHistory:
        """With the drive for revolution ``rev`` of sensor stream ``stream_epoch`` (0: before
        the allocator knew the stream); the oldest beyond ``memory_revs`` forgotten."""
        drives = {**self.drives,
                  (stream_epoch, rev): DriveRecord(peak_force_n, clipped, ramped)}
        for key in list(drives)[:max(0, len(drives) - self.memory_revs)]:
            del drives[key]
        return replace(self, drives=drives)

    def at(self, stream_epoch: int | None, rev: int) -> DriveRecord | None:
        """The drive for ``rev`` of ``stream_epoch`` (or, failing that, the one addressed
        before the allocator knew the stream), if known."""
        own = None if stream_epoch is None else self.drives.get((stream_epoch, rev))
        return own if own is not None else self.drives.get((0, rev))

    def step_n(self, stream_epoch: int | None, rev: int) -> float:
        """``|peak(rev) − peak(rev − 1)| / force_ratio`` (N): the least command step that
        drive change means (class docstring); 0 if either drive is unknown. A revolution the
        watchdog ramped goes from the drive held to zero within it (its peak is the held
        drive's): its step is that whole drive."""
        now, before = self.at(stream_epoch, rev), self.at(stream_epoch, rev - 1)
        if now is not None and now.ramped:
            held = max(now.peak_force_n, 0.0 if before is None else before.peak_force_n)
            return held / self.force_ratio
        if now is None or before is None:
            return 0.0
        return abs(now.peak_force_n - before.peak_force_n) / self.force_ratio

    def clipped(self, stream_epoch: int | None, rev: int) -> bool:
        """Whether the drive for ``rev`` was clipped (False if unknown)."""
        drive = self.at(stream_epoch, rev)
        return drive is not None and drive.clipped


@dataclass(frozen=True)
class ToothFaultState:
    """What :class:`ToothFaultPolicy` carries from one revolution to the next."""

    baseline: fd.Baseline | None
    learner: fd.BaselineLearner
    alert: fd.Hysteresis
    transients: int = 0
    """Revolutions not judged because of a control transient."""
    suspension: Suspension | None = None
    """The latest reason judgement was suspended for (None: never)."""
    suspended_rev: int = 0
    """The latest revolution that reason was named for."""
    suspended_revs: int = 0
    """Revolutions not judged because of a suspension (its settling included)."""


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
    suspended: Suspension | None = None
    """Not learned from nor judged for this reason (or settling after it)."""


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
    settle_revs : int
        Revolutions after the last one of a suspension still not learned from nor judged
        (the analysis window and the ringing of the disturbance).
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
    settle_revs: int = 2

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
        for name, least in (("baseline_revs", 1), ("skip_revs", 0), ("clear_revs", 1),
                            ("settle_revs", 0)):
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

    def suspension(self, state: ToothFaultState, rev: int, reason: Suspension | None
                   ) -> tuple[ToothFaultState, Suspension | None]:
        """The state with ``reason`` named for revolution ``rev`` (None: none), and why
        ``rev`` is suspended: ``reason``, or the last one while it settles (``settle_revs``
        after the revolution it was last named for; a revolution before that one, of a
        restarted stream, is not)."""
        if reason is not None:
            state = replace(state, suspension=reason, suspended_rev=rev)
        since = rev - state.suspended_rev
        settling = state.suspension is not None and 0 <= since <= self.settle_revs
        return state, state.suspension if settling else None

    def update(self, state: ToothFaultState, *, rev: int, residual_rms_m_per_s2: float,
               command_step_n: float = 0.0, suspend: Suspension | None = None
               ) -> tuple[ToothFaultState, ToothVerdict]:
        """Judge revolution ``rev`` from its residual rms (m/s²) and the step (N) of the
        command applied from its start, unless judgement is suspended (``suspend``: why, for
        this revolution; :meth:`suspension`). A non-finite residual is neither learned from
        nor judged."""
        residual = residual_rms_m_per_s2
        ringing = self.ringing_rms(command_step_n)
        state, suspended = self.suspension(state, rev, suspend)
        if suspended is not None:
            return (replace(state, suspended_revs=state.suspended_revs + 1),
                    ToothVerdict(ringing, False, None, False, None, None, "warning",
                                 suspended))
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
