"""The condition monitor's judgement of one rig, as an immutable state in and out:
:class:`MonitorPipeline` (parameters) and :class:`MonitorState`. No bus, no clock, no store:
the monitor service (``services/monitor/service.py``) feeds it what arrives, with the time
where a decision needs one, and publishes and stores what comes out (:class:`Output`).

The stream. A sensor stream has 1–16 rows. :meth:`MonitorPipeline.on_stream` is told each
block's stream epoch: a new epoch (a sensor node started or restarted, perhaps with other
channels) starts the stream afresh -- its layout unknown, the analysis window empty -- and
the answer says whether to ask ``sensor/info`` now. Until :meth:`~MonitorPipeline.on_layout`
gets a layout it can analyse, the stream's revolutions are skipped and counted
(``layout_unknown_revs`` in the metrics), and the question is asked again after
:attr:`LayoutRetry.first_s`, doubling up to :attr:`LayoutRetry.max_s` (the times are the
caller's monotonic clock, in s); the first failure of a stream is said once (a warning
:class:`Note`). ``meshguard.common.monitoring.monitor_signals.plan_signals`` picks the signals
(the fused torsional signal and/or the channels of ``monitor.channels``) and the primary one.
A stream of other signals restarts the indicator learning; a restarted stream of the same
signals goes on with it.

Per completed revolution (:meth:`~MonitorPipeline.on_revolution`): on the primary signal
``meshguard.common.monitoring.analysis.analyse_revolution`` (pseudo-WVD and SWT of the signal
and of its residual, eqs 5.1–5.8; fault location) over the last ``window_revs`` revolutions,
and the tooth-fault detector of ``meshguard.common.monitoring.tooth_fault_policy``; on every
signal the condition indicators of the time-synchronous average of the last ``tsa_revs``
revolutions, judged by ``meshguard.common.monitoring.indicator_baseline.ExcursionJudge``
against the indicator baseline (``indicator_excursion`` alerts, raised and cleared per signal
and indicator, for the signals loud enough to mean something:
``monitor_signals.audible``). From ``control/state`` (:meth:`~MonitorPipeline.on_controller`,
:meth:`~MonitorPipeline.on_allocator`) come ``control_diverged``, ``actuator_saturation`` and
``watchdog`` alerts; from the stream's count of lost samples ``sensor_gap``; from the caller's
stream clock (common/wire/stream_clock.py: two sensor streams live at once on the rig's
``sensor/accel``) ``sensor_conflict``, raised on the first revolution of a conflict and cleared
after ``tooth.clear_revs`` revolutions without one: one alarm, however the conflict flickers.

Learning gates. A baseline not given (``monitor_baseline.BaselineChoice``) is learned in this
run: the tooth-fault residual by the policy's own gates, the indicators from ``learn_revs``
consecutive revolutions whose applied command changed by at most ``learn_max_step_ratio``
(Σ|ΔC| / Σ|C|: a converging controller changes every indicator of the signal it controls).
Each is handed out once (:attr:`Output.tooth_baseline`, :attr:`Output.indicator_baseline`) to
be stored, and once both are known the baseline file of ``BaselineChoice.write_to``
(:attr:`Output.baseline_file`). A judge learned in this run starts with the excursions an
earlier run left raised (from the store), so they clear.

A revolution in which the applied command stepped rings the mesh at its natural frequency from
0°: the tooth-fault policy raises its threshold by the predicted ringing, does not learn from
revolutions where it is large, and does not judge revolutions where it would drown a fault
(``control_transient`` in the metrics). The step is the larger of the controller's own and the
one the allocator's drives (``allocator_state`` of the stream being analysed:
``tooth_fault_policy.DriveHistory``) say was applied, whoever sent the command.

Suspensions. Tooth faults are not judged (nor learned) while the ``sensor_conflict`` alarm is
raised, nor over a revolution whose drive the allocator clipped (``actuator_saturation``), nor
for ``tooth.settle_revs`` revolutions after either (``ToothFaultPolicy.suspension``); the
metrics say so per reason: ``suspended_sensor_conflict`` and ``suspended_actuator_saturation``
(1 for a revolution not judged for that reason, else 0). The alerts' wording is
``meshguard.common.monitoring.alert_wording``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal, TypeVar

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.dsp.gear_metrics import IndicatorState
from meshguard.common.dsp.revolution import Revolution
from meshguard.common.monitoring import alert_wording as wording
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.alert_flags import AlertFlags
from meshguard.common.monitoring.alert_wording import AlertDecision
from meshguard.common.monitoring.analysis import (
    Kernel,
    RevolutionAnalysis,
    analyse_revolution,
    defined_values,
    image_db,
)
from meshguard.common.monitoring.monitor_baseline import BaselineChoice
from meshguard.common.monitoring.monitor_signals import (
    FusionGeometry,
    SignalPlan,
    audible,
    metric_values,
    plan_signals,
)
from meshguard.common.monitoring.tooth_fault_policy import (
    SUSPENSIONS,
    CommandHistory,
    DriveHistory,
    Suspension,
    ToothFaultPolicy,
    ToothFaultState,
    ToothVerdict,
)
from meshguard.common.wire.messages import AllocatorState, ControllerState
from meshguard.common.wire.sensor_layout import LayoutError, SensorLayout

FLAG_KINDS = frozenset({"control_diverged", "actuator_saturation", "watchdog", "sensor_gap",
                        "sensor_conflict"})
"""The alert kinds of :class:`~meshguard.common.monitoring.alert_flags.AlertFlags`."""
_T = TypeVar("_T")


@dataclass(frozen=True)
class AnalysisSettings:
    """The parameters of :func:`~meshguard.common.monitoring.analysis.analyse_revolution`:
    samples per revolution, teeth (the mesh order), sample rate (Hz), the mesh's
    ω_n = √(k0/m) (rad/s) and ζ, the TFD hop (samples) and kernel."""

    samples_per_rev: int
    teeth: int
    fs_hz: float
    natural_rad_per_s: float
    damping_ratio: float
    hop_samples: int
    kernel: Kernel

    def analyse(self, window: FloatArray, *, images: bool) -> RevolutionAnalysis:
        return analyse_revolution(
            window, samples_per_rev=self.samples_per_rev, teeth=self.teeth, fs_hz=self.fs_hz,
            natural_rad_per_s=self.natural_rad_per_s, damping_ratio=self.damping_ratio,
            hop_samples=self.hop_samples, kernel=self.kernel, images=images)


@dataclass(frozen=True)
class LayoutRetry:
    """When to ask ``sensor/info`` again about a stream it has not described: ``first_s``
    after the first question, doubling up to ``max_s`` (s)."""

    first_s: float = 1.0
    max_s: float = 30.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_s) and 0 <= self.first_s <= self.max_s):
            raise ValueError(f"Parameters first_s={self.first_s!r}, max_s={self.max_s!r} are "
                             "not 0 <= first_s <= max_s < inf!")

    def wait_s(self, asked: int) -> float:
        """The wait (s) after the ``asked``-th question (1, 2, …) before the next:
        ``min(first_s · 2^(asked − 1), max_s)``."""
        return min(self.first_s * 2.0 ** min(max(asked - 1, 0), 64), self.max_s)


@dataclass(frozen=True)
class StreamState:
    """The sensor stream being analysed: its epoch (None: no block yet), its signals (None:
    not described yet), how often and when ``sensor/info`` was last asked about it (s, the
    caller's monotonic clock), whether its failure was said."""

    epoch: int | None = None
    plan: SignalPlan | None = None
    asked: int = 0
    asked_at_s: float = -math.inf
    warned: bool = False


@dataclass(frozen=True)
class MonitorState:
    """What :class:`MonitorPipeline` carries from one input to the next."""

    tooth: ToothFaultState
    flags: AlertFlags
    judge: ib.ExcursionJudge | None
    """The indicator judge (None: its baseline is not learned yet)."""
    commands: CommandHistory
    drives: DriveHistory
    """What the allocator drove (its ``allocator_state``)."""
    choice: BaselineChoice
    restored_excursions: frozenset[tuple[str, str]] = frozenset()
    """(signal, indicator) raised by an earlier run, for a judge learned in this run."""
    stream: StreamState = StreamState()
    history: tuple[FloatArray, ...] = ()
    """The stream's latest revolutions of every signal, ``(signals, spr)`` each."""
    learning: tuple[FloatArray, ...] = ()
    """Revolutions collected for the indicator baseline."""
    running: Mapping[str, IndicatorState] = field(default_factory=dict)
    """NA4/NB4 histories of the signals without a baseline reference."""
    names: tuple[str, ...] = ()
    """The signals of the last stream that was described."""
    layout_unknown_revs: int = 0
    judged: int = 0
    """(signal, indicator) pairs judged in the latest revolution."""
    last_rev: int = 0
    """The latest revolution analysed or skipped."""
    written: bool = False
    """The baseline file of ``choice.write_to`` was handed out."""


Level = Literal["info", "warning", "error"]


@dataclass(frozen=True)
class Note:
    """A line for the service's log."""

    level: Level
    text: str


@dataclass(frozen=True)
class RevolutionMetrics:
    """``monitor/metrics`` of revolution ``rev`` (defined values only)."""

    rev: int
    values: Mapping[str, float]


@dataclass(frozen=True)
class Frame:
    """One ``monitor/tfd`` image: dB re its maximum, ``(image_orders, angles)`` float32, rows
    up to shaft order ``order_max``."""

    rev: int
    kernel: str
    signal: str
    order_max: float
    image: FloatArray


@dataclass(frozen=True)
class BaselineFile:
    """Both baselines, to be written to ``path`` (the baseline file format)."""

    path: str
    baseline: ib.Baseline


@dataclass(frozen=True)
class Output:
    """What one input gave, in the order to act on it: log lines, baselines to store, the
    baseline file to write, alerts to publish and store, metrics and images to publish."""

    notes: tuple[Note, ...] = ()
    indicator_baseline: ib.Baseline | None = None
    tooth_baseline: fd.Baseline | None = None
    baseline_file: BaselineFile | None = None
    alerts: tuple[AlertDecision, ...] = ()
    metrics: RevolutionMetrics | None = None
    frames: tuple[Frame, ...] = ()

    def then(self, later: Output) -> Output:
        """This output followed by ``later``'s (a part given by both: ``later``'s)."""
        def last(a: _T | None, b: _T | None) -> _T | None:
            return a if b is None else b
        return Output(notes=self.notes + later.notes,
                      indicator_baseline=last(self.indicator_baseline, later.indicator_baseline),
                      tooth_baseline=last(self.tooth_baseline, later.tooth_baseline),
                      baseline_file=last(self.baseline_file, later.baseline_file),
                      alerts=self.alerts + later.alerts,
                      metrics=last(self.metrics, later.metrics),
                      frames=self.frames + later.frames)


Step = tuple[MonitorState, Output]


@dataclass(frozen=True)
class MonitorPipeline:
    """The monitor's parameters (module docstring).

    Parameters
    ----------
    analysis : AnalysisSettings
        The per-revolution analysis.
    tooth : ToothFaultPolicy
        Tooth-fault thresholds and gates; its ``clear_revs`` also clears the flag alerts.
    excursion : ExcursionPolicy
        When an indicator is out, and for how long before an alert.
    geometry : FusionGeometry
        Where the tangential sensors sit, for the fused signal.
    channels : tuple of str
        ``monitor.channels`` (empty: fused if the stream has it, else every channel).
    tsa_revs : int
        Revolutions in the time-synchronous average of the indicators (K).
    window_revs : int
        Revolutions in the analysis window (the first is analysed when it is full).
    tfd_every_revs : int
        Images of every n-th revolution.
    learn_revs : int
        Consecutive steady revolutions an indicator baseline is learned from.
    learn_max_step_ratio : float
        The largest relative command step (Σ|ΔC| / Σ|C|) of a steady revolution.
    indicator_floor_rms : float
        TSA rms (the signal's unit) below which a signal's indicators are not judged.
    delay_revs : int
        The controller's delay: its command computed after revolution i applies from
        ``i + 1 + delay_revs``.
    force_ratio : float
        Peak actuator force per N of the mesh force's amplitude, ``|f/P0|_max`` (eq. 3.12),
        for the command steps the drives mean (``DriveHistory``).
    layout_retry : LayoutRetry
        When to ask ``sensor/info`` again.
    image_orders : int
        Rows of a published image.
    """

    analysis: AnalysisSettings
    tooth: ToothFaultPolicy
    excursion: ib.ExcursionPolicy
    geometry: FusionGeometry
    channels: tuple[str, ...]
    tsa_revs: int
    window_revs: int
    tfd_every_revs: int
    learn_revs: int
    learn_max_step_ratio: float
    indicator_floor_rms: float
    delay_revs: int
    force_ratio: float
    layout_retry: LayoutRetry = LayoutRetry()
    image_orders: int = 64

    def __post_init__(self) -> None:
        for name in ("tsa_revs", "window_revs", "tfd_every_revs", "learn_revs", "image_orders"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"Parameter {name}={value!r} is not an int >= 1!")

    @property
    def history_revs(self) -> int:
        """Revolutions of history kept: enough for the window and the TSA."""
        return max(self.tsa_revs, self.window_revs)

    def start(self, choice: BaselineChoice, *, active_kinds: Iterable[str] = (),
              active_excursions: Iterable[tuple[str, str]] = ()) -> MonitorState:
        """The state of a monitor starting with the baselines of ``choice`` and the alerts an
        earlier run left raised (the store's ``active_kinds``; (signal, indicator) of its
        raised ``indicator_excursion``s): they are neither raised twice nor left uncleared."""
        active = set(active_kinds)
        excursions = frozenset(active_excursions)
        return MonitorState(
            tooth=self.tooth.initial_state(choice.tooth, active="tooth_fault" in active),
            flags=AlertFlags.restored(active & FLAG_KINDS, clear_revs=self.tooth.clear_revs),
            judge=None if choice.indicators is None else ib.ExcursionJudge(
                choice.indicators, self.excursion).restored(excursions),
            commands=CommandHistory(self.delay_revs), drives=DriveHistory(self.force_ratio),
            choice=choice,
            restored_excursions=excursions)

    # -- control/state ------------------------------------------------------------------------
    def on_controller(self, state: MonitorState, s: ControllerState) -> Step:
        """The controller's state after revolution ``s.rev``: its command (for the learning
        gate and the transient allowance) and its ``diverged`` flag."""
        commands = state.commands.add(s.rev, s.command_w - 1j * s.command_v)
        flags, change = state.flags.update("control_diverged", s.diverged)
        alerts = () if change is None else (
            wording.control_diverged(change, s.rev, cost_m2_per_s4=s.cost),)
        return replace(state, commands=commands, flags=flags), Output(alerts=alerts)

    def on_allocator(self, state: MonitorState, s: AllocatorState) -> Step:
        """The allocator's drive for revolution ``s.rev`` of its stream (for the command step
        and the saturation that suspend tooth-fault judgement) and its ``clipped`` and
        ``watchdog`` flags."""
        state = replace(state, drives=state.drives.add(
            s.stream_epoch, s.rev, peak_force_n=s.peak_force_n, clipped=s.clipped,
            ramped=s.watchdog))
        flags, clipped = state.flags.update("actuator_saturation", s.clipped)
        flags, watchdog = flags.update("watchdog", s.watchdog)
        alerts = []
        if clipped is not None:
            alerts.append(wording.actuator_saturation(clipped, s.rev, peak_force_n=s.peak_force_n))
        if watchdog is not None:
            alerts.append(wording.watchdog(watchdog, s.rev, peak_force_n=s.peak_force_n))
        return replace(state, flags=flags), Output(alerts=tuple(alerts))

    # -- the stream ---------------------------------------------------------------------------
    def on_stream(self, state: MonitorState, epoch: int | None, *, now_s: float
                  ) -> tuple[MonitorState, bool]:
        """A block of stream ``epoch`` arrived at ``now_s`` (s, monotonic): the state (a new
        epoch: a new stream) and whether to ask ``sensor/info`` about it now."""
        stream = state.stream
        if epoch != stream.epoch:
            stream = StreamState(epoch=epoch)
            state = replace(state, history=())
        ask = stream.plan is None and epoch is not None and (
            stream.asked == 0
            or now_s - stream.asked_at_s >= self.layout_retry.wait_s(stream.asked))
        if ask:
            stream = replace(stream, asked=stream.asked + 1, asked_at_s=now_s)
        return replace(state, stream=stream), ask

    def on_layout(self, state: MonitorState, layout: SensorLayout | None) -> Step:
        """The answer to the question :meth:`on_stream` asked for (None: none came)."""
        if layout is None:
            return self._warn_once(state, "the new sensor stream's revolutions are skipped "
                                          "(counted) until sensor/info describes it")
        try:
            plan = plan_signals(layout, self.channels)
        except LayoutError as exc:
            return self._warn_once(state, f"the sensor stream cannot be analysed: {exc}; its "
                                          "revolutions are skipped (counted) until a stream "
                                          "that can")
        notes = [Note("info", f"sensor stream {state.stream.epoch or 0:x}: "
                      + ", ".join(f"{n} ({m})" for n, m in
                                  zip(layout.names, layout.mountings, strict=True))
                      + f"; analysing {', '.join(plan.names)}, primary {plan.primary}")]
        tooth_signal = state.choice.tooth_signal
        if tooth_signal not in (None, plan.primary):
            notes.append(Note("warning", f"the tooth-fault baseline was learned on "
                                         f"{tooth_signal}, the primary signal is {plan.primary}"))
        if state.judge is not None:
            missing = [n for n in plan.names if n not in state.judge.baseline.indicators]
            if missing:
                notes.append(Note("warning", f"the indicator baseline has no "
                                             f"{', '.join(missing)}: their indicators are "
                                             "published, not judged"))
        return replace(
            state, stream=replace(state.stream, plan=plan), names=plan.names,
            learning=state.learning if state.names == plan.names else (),
            running={k: v for k, v in state.running.items() if k in plan.names},
        ), Output(notes=tuple(notes))

    def _warn_once(self, state: MonitorState, text: str) -> Step:
        if state.stream.warned:
            return state, Output()
        return (replace(state, stream=replace(state.stream, warned=True)),
                Output(notes=(Note("warning", text),)))

    # -- revolutions --------------------------------------------------------------------------
    def on_revolution(self, state: MonitorState, r: Revolution, *, lost: int, rejected: int,
                      conflict: bool = False) -> Step:
        """Judge revolution ``r`` of the stream; ``lost``: revolutions or blocks the stream
        has lost so far, ``rejected``: messages the service has rejected so far,
        ``conflict``: whether the stream clock sees two sensor streams live at once."""
        flags, change = state.flags.update("sensor_conflict", conflict)
        state = replace(state, flags=flags)
        state, out = self._on_revolution(state, r, lost=lost, rejected=rejected)
        if change is None:
            return state, out
        return state, Output(alerts=(wording.sensor_conflict(change, r.rev),)).then(out)

    def _suspension(self, state: MonitorState, rev: int) -> Suspension | None:
        """Why tooth faults are not judged over ``rev`` now (module docstring), if at all."""
        if state.flags.active("sensor_conflict"):
            return "sensor_conflict"
        if state.drives.clipped(state.stream.epoch, rev):
            return "actuator_saturation"
        return None

    def _on_revolution(self, state: MonitorState, r: Revolution, *, lost: int, rejected: int
                       ) -> Step:
        plan = state.stream.plan
        if plan is None:
            return replace(state, layout_unknown_revs=state.layout_unknown_revs + 1,
                           last_rev=r.rev), Output()
        signals = plan.extract(r.samples, self.geometry)
        state = replace(state, history=(*state.history, signals)[-self.history_revs:],
                        last_rev=r.rev)
        state, out = self._learn_indicators(state, plan, signals, r.rev)
        if len(state.history) < self.window_revs:
            return state, out  # the first analysis window is not full yet
        images = r.rev % self.tfd_every_revs == 0
        window = np.concatenate([h[0] for h in state.history[-self.window_revs:]])
        analysis = self.analysis.analyse(window, images=images)
        tooth, verdict = self.tooth.update(
            state.tooth, rev=r.rev, residual_rms_m_per_s2=analysis.residual_rms,
            command_step_n=max(state.commands.step_n(r.rev),
                               state.drives.step_n(state.stream.epoch, r.rev)),
            suspend=self._suspension(state, r.rev))
        state = replace(state, tooth=tooth)
        if verdict.learned is not None:
            state, learned = self._tooth_learned(state, plan, verdict.learned, r.rev)
            out = out.then(learned)
        if verdict.change is not None:
            out = out.then(Output(alerts=(self._tooth_alert(state, r.rev, verdict, analysis,
                                                            window),)))
        state, indicators, excursions = self._judge_indicators(state, plan, r.rev)
        flags, change, grown = state.flags.update_count("sensor_gap", lost)
        state = replace(state, flags=flags)
        gap = () if change is None else (
            wording.sensor_gap(change, r.rev, lost_now=grown, lost_total=lost),)
        return state, out.then(Output(
            alerts=excursions + gap,
            metrics=self._metrics(state, plan, r.rev, analysis, verdict, indicators, rejected),
            frames=self._frames(r.rev, analysis) if images else ()))

    def _learn_indicators(self, state: MonitorState, plan: SignalPlan, signals: FloatArray,
                          rev: int) -> Step:
        """Collect revolutions for an indicator baseline learned in this run; learn it from
        ``learn_revs`` consecutive ones with a steady command."""
        if state.judge is not None:
            return state, Output()
        if state.commands.relative_step(rev) > self.learn_max_step_ratio:
            return replace(state, learning=()), Output()
        learning = (*state.learning, signals)
        if len(learning) < self.learn_revs:
            return replace(state, learning=learning), Output()
        baseline = ib.learn_baseline(np.stack(learning, axis=1), channels=plan.names,
                                     teeth=self.analysis.teeth, tsa_revs=self.tsa_revs)
        state = replace(state, learning=(), judge=ib.ExcursionJudge(
            baseline, self.excursion).restored(state.restored_excursions))
        note = Note("info", f"indicator baseline learned over revs up to {rev} "
                            f"({baseline.learned_revs} revolutions, TSA of "
                            f"{baseline.tsa_revs}) for {', '.join(baseline.channels)}")
        state, file = self._baseline_file(state, plan)
        return state, Output(notes=(note,), indicator_baseline=baseline).then(file)

    def _tooth_learned(self, state: MonitorState, plan: SignalPlan, learned: fd.Baseline,
                       rev: int) -> Step:
        note = Note("info", f"tooth-fault baseline learned on {plan.primary} over revs up to "
                            f"{rev}: residual rms {learned.median_m_per_s2:.4g} (scaled MAD "
                            f"{learned.scaled_mad_m_per_s2:.2g})")
        state, file = self._baseline_file(state, plan)
        return state, Output(notes=(note,), tooth_baseline=learned).then(file)

    def _baseline_file(self, state: MonitorState, plan: SignalPlan) -> Step:
        """The baseline file of ``choice.write_to``, once, when both parts are known."""
        path, judge, tooth = state.choice.write_to, state.judge, state.tooth.baseline
        if path is None or state.written or judge is None or tooth is None:
            return state, Output()
        both = replace(judge.baseline, tooth_fault=ib.ToothFaultSection(plan.primary, tooth))
        return replace(state, written=True), Output(baseline_file=BaselineFile(path, both))

    def _tooth_alert(self, state: MonitorState, rev: int, verdict: ToothVerdict,
                     a: RevolutionAnalysis, window: FloatArray) -> AlertDecision:
        baseline = state.tooth.baseline
        assert baseline is not None and verdict.change is not None  # only judged ones change
        swt = a.swt_location or self.analysis.analyse(window, images=True).swt_location
        return wording.tooth_fault(
            verdict.change, rev, severity=verdict.severity, ratio=verdict.ratio,
            location=a.location, teeth=self.analysis.teeth, evidence={
                "residual_rms_m_per_s2": a.residual_rms, "residual_ratio": verdict.ratio,
                "threshold_ratio": self.tooth.threshold_ratio(baseline),
                "peak_to_background": a.location.peak_to_background,
                "effort_n": state.commands.effort_n(rev),
                "swt_angle_deg": None if swt is None else swt.angle_deg})

    def _judge_indicators(self, state: MonitorState, plan: SignalPlan, rev: int
                          ) -> tuple[MonitorState, dict[str, dict[str, float]],
                                     tuple[AlertDecision, ...]]:
        """Every signal's indicators on the TSA of its last ``tsa_revs`` revolutions (none
        before there are that many), judged when there is a baseline."""
        k = self.tsa_revs
        if len(state.history) < k:
            return replace(state, judged=0), {}, ()
        judge = state.judge
        indicators, running = ib.signal_indicators(
            np.stack(state.history[-k:], axis=1), names=plan.names, teeth=self.analysis.teeth,
            reference=None if judge is None else judge.baseline.reference,
            running=state.running)
        if judge is None:
            return replace(state, running=running, judged=0), indicators, ()
        heard = audible(indicators, judge.baseline, floor=self.indicator_floor_rms)
        judged = sum(len(judge.baseline.indicators.get(signal, {}).keys() & values)
                     for signal, values in heard.items())
        judge, events = judge.update(heard, rev=rev)
        return (replace(state, running=running, judge=judge, judged=judged), indicators,
                tuple(wording.indicator_excursion(e, self.excursion) for e in events))

    def _metrics(self, state: MonitorState, plan: SignalPlan, rev: int, a: RevolutionAnalysis,
                 verdict: ToothVerdict, indicators: Mapping[str, Mapping[str, float]],
                 rejected: int) -> RevolutionMetrics:
        return RevolutionMetrics(rev, defined_values({
            **metric_values(indicators, plan.primary),
            "residual_rms_m_per_s2": a.residual_rms,
            "fault_angle_deg": a.location.angle_deg,
            "peak_to_background": a.location.peak_to_background,
            "signal_peak_to_background": a.signal_pbr,
            "swt_angle_deg": None if a.swt_location is None else a.swt_location.angle_deg,
            "residual_ratio": self.tooth.healthy_ratio(state.tooth.baseline, a.residual_rms),
            "rejected": float(rejected),
            "layout_unknown_revs": float(state.layout_unknown_revs),
            "indicators_judged": float(state.judged),
            "effort_n": state.commands.effort_n(rev),
            "control_transient": float(verdict.transient),
            **{f"suspended_{reason}": float(verdict.suspended == reason)
               for reason in SUSPENSIONS}}))

    def _frames(self, rev: int, a: RevolutionAnalysis) -> tuple[Frame, ...]:
        order_max = float(a.orders[-1] + (a.orders[1] - a.orders[0]))
        return tuple(Frame(rev, kernel, signal, order_max,
                           image_db(tfr, n_orders=self.image_orders).astype(np.float32))
                     for (kernel, signal), tfr in a.images.items())
