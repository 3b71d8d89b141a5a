"""The condition monitor: sensor/accel + control/state → monitor/alerts, metrics, tfd.

A sensor stream has 1–16 rows (``SampleInbox(channels=None)``). On each new stream (a new
epoch of the sensor node) the monitor asks ``sensor/info`` for the rows' names and mountings
(``meshguard.services.sensor_stream.ask_layout``, as the controller does; at most
``INFO_TIMEOUT_S``);
until it knows them it skips the stream's revolutions and counts them
(``layout_unknown_revs`` in its metrics), asking again after ``INFO_RETRY_S``, doubling up to
``INFO_RETRY_MAX_S``. An unanswered stream of three rows is taken at once to be the report's
three tangential sensors (the simulated plant's layout, and every earlier sensor node's; a
warning says so), as the controller takes it: both then read the same rows, and at worst three
housing channels are fused into a signal no baseline knows.
``meshguard.common.monitoring.monitor_signals`` then
picks the signals (the fused torsional signal and/or the channels of ``monitor.channels``) and
the primary one.

Per completed revolution: on the primary signal
``meshguard.common.monitoring.analysis.analyse_revolution``
(pseudo-WVD and SWT of the signal and of its residual, fault location) and the tooth-fault
detector of ``meshguard.common.monitoring.tooth_fault_policy``; on every signal the condition
indicators of
``meshguard.common.dsp.gear_metrics`` on the time-synchronous average of the last
``monitor.tsa_revs``
revolutions, judged by ``meshguard.common.monitoring.indicator_baseline.ExcursionJudge`` against
the indicator
baseline (``indicator_excursion`` alerts, raised and cleared per signal and indicator). Which
baselines are used and where they came from is decided by
``meshguard.common.monitoring.monitor_baseline``
(``monitor.baseline_file``, ``--fresh-baseline``, the store's from an earlier run) and logged
at start; a part that is not given is learned in this run (the tooth-fault residual over
``monitor.baseline_revs`` revolutions, the indicators over ``monitor.indicator_learn_revs``)
and kept in the alert store. From ``control/state`` it raises ``control_diverged``,
``actuator_saturation`` and ``watchdog`` alerts; from the sample stream ``sensor_gap``.

A revolution in which the applied command stepped (the controller converging, or chasing
noise) rings the mesh at its natural frequency from 0°. The monitor knows the step from
``control/state`` and predicts that ringing's rms: it raises the tooth-fault threshold by it
(in quadrature), does not learn the baseline from revolutions where it is large, and does not
judge revolutions where it would drown a fault (counted as control transients).

Alerts are stored (SQLite, ``monitor.data_dir``) before they are published, and served to late
subscribers by the ``monitor/alerts/history`` queryable: selector parameters ``from_rev``,
``to_rev`` (inclusive) and ``severity`` (minimum: info, warning, alarm); one reply per alert,
in revolution order.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from meshguard.common.config import Config, ConfigError
from meshguard.common.dsp.gear_metrics import IndicatorState
from meshguard.common.dsp.revolution import Revolution
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.alert_flags import AlertFlags
from meshguard.common.monitoring.analysis import (
    RevolutionAnalysis,
    analyse_revolution,
    defined_values,
    image_db,
)
from meshguard.common.monitoring.monitor_baseline import BaselineChoice, choose_baseline
from meshguard.common.monitoring.monitor_signals import (
    SEPARATOR,
    FusionGeometry,
    SignalPlan,
    audible,
    metric_values,
    plan_signals,
)
from meshguard.common.monitoring.tooth_fault_policy import (
    CommandHistory,
    ToothFaultPolicy,
    ToothVerdict,
)
from meshguard.common.transport.bus import Bus, Inbox, QueryInbox, SampleInbox, ZenohBus, reply_on
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    SEVERITY_RANK,
    Alert,
    AllocatorState,
    ControllerState,
    Metrics,
    TfdFrame,
)
from meshguard.common.wire.sensor_layout import LayoutError, SensorLayout
from meshguard.services.sensor_stream import ask_layout

from .store import AlertStore

log = logging.getLogger("meshguard.monitor")
IMAGE_ORDERS = 64  # rows of a published TFD image
WAIT_S = 1.0  # longest wait for a block, a state or a query before looking again
INFO_TIMEOUT_S = 0.5  # longest wait for a sensor/info answer (the loop waits meanwhile)
INFO_RETRY_S = 1.0  # first wait before asking again about a stream not yet described
INFO_RETRY_MAX_S = 30.0  # ... doubling up to this


def analysis_options(cfg: Config) -> dict[str, Any]:
    """The keyword arguments of ``monitoring.analyse_revolution`` for ``cfg``."""
    g, mon = cfg.gear, cfg.monitor
    return {"samples_per_rev": g.samples_per_rev, "teeth": g.teeth, "fs_hz": g.fs_hz,
            "natural_rad_per_s": math.sqrt(g.k0_n_per_m / g.mass_kg),
            "damping_ratio": g.damping_ratio, "hop_samples": mon.hop_samples,
            "kernel": mon.kernel}


def tooth_fault_policy(cfg: Config) -> ToothFaultPolicy:
    """The tooth-fault policy for ``cfg`` (thresholds at their defaults)."""
    g = cfg.gear
    return ToothFaultPolicy(
        floor_m_per_s2=cfg.monitor.fault_floor_m_per_s2, baseline_revs=cfg.monitor.baseline_revs,
        mass_kg=g.mass_kg, damping_ratio=g.damping_ratio,
        natural_rad_per_s=math.sqrt(g.k0_n_per_m / g.mass_kg), revolution_s=1.0 / g.shaft_hz)


def excursion_policy(cfg: Config) -> ib.ExcursionPolicy:
    """The indicator-excursion policy of ``monitor.excursion_*``."""
    m = cfg.monitor
    return ib.ExcursionPolicy(
        scale_units=m.excursion_scale_units, min_ratio=m.excursion_min_ratio,
        raise_revs=m.excursion_raise_revs, clear_revs=m.excursion_clear_revs,
        clear_scale_units=m.excursion_clear_scale_units)


def load_choice(cfg: Config, store: AlertStore | None, *, fresh: bool) -> BaselineChoice:
    """The baselines this monitor starts with (meshguard.common.monitoring.monitor_baseline;
    ``store`` None: as
    if it were empty); ConfigError (one line) for an unreadable or malformed
    ``monitor.baseline_file``."""
    mon, rig = cfg.monitor, cfg.rig
    file = mon.baseline_file or None
    text = None
    if file is not None and Path(file).exists():
        try:
            text = Path(file).read_text()
        except OSError as exc:
            raise ConfigError(f"monitor.baseline_file = {file!r}: {exc.strerror}") from None
    asked = store is not None and not fresh and file is None
    try:
        stored = store.load_indicator_baseline(rig) if asked and store else None
    except ib.BaselineError as exc:
        log.warning("the indicator baseline in the store is not used: %s", exc)
        stored = None
    try:
        return choose_baseline(
            fresh=fresh, file=file, file_text=text, stored_indicators=stored,
            stored_tooth=store.load_baseline(rig) if asked and store else None,
            store="" if store is None else str(store.path), teeth=cfg.gear.teeth,
            samples_per_rev=cfg.gear.samples_per_rev, tsa_revs=mon.tsa_revs)
    except ib.BaselineError as exc:
        raise ConfigError(str(exc)) from None


def check_baseline_file(cfg: Config) -> None:
    """ConfigError (one line) now, before any connection, if ``monitor.baseline_file``
    exists and cannot be used."""
    load_choice(cfg, None, fresh=False)


class MonitorNode:
    def __init__(self, cfg: Config, bus: Bus, *, fresh_baseline: bool = False) -> None:
        self.cfg, self.bus = cfg, bus
        g = cfg.gear
        self.rig = cfg.rig
        self.spr = g.samples_per_rev
        self.samples = SampleInbox("monitor", self.spr, maxsize=16384, channels=None)
        self.states = Inbox("monitor-state")
        self.queries = QueryInbox()
        self.store = AlertStore(cfg.monitor.store_dir.absolute() / "alerts.sqlite")
        self.choice = load_choice(cfg, self.store, fresh=fresh_baseline)
        bus.subscribe(keys.SENSOR_ACCEL, self.samples)
        bus.subscribe(keys.CONTROL_STATE, self.states)
        bus.queryable(f"{keys.MONITOR_ALERT_HISTORY}/**", self.queries)
        self.alert_pub = bus.publisher(keys.MONITOR_ALERTS, control=True)
        self.metrics_pub = bus.publisher(keys.MONITOR_METRICS, control=False)
        self.tfd_pub = bus.publisher(keys.MONITOR_TFD, control=False)
        bus.declare_alive()
        self.policy = tooth_fault_policy(cfg)
        active = set(self.store.active_kinds(self.rig))
        self.tooth = self.policy.initial_state(self.choice.tooth,
                                               active="tooth_fault" in active)
        self.flags = AlertFlags.restored(active - {"tooth_fault", "indicator_excursion"},
                                         clear_revs=self.policy.clear_revs)
        self.judge = None if self.choice.indicators is None else ib.ExcursionJudge(
            self.choice.indicators, excursion_policy(cfg)).restored(
                self.store.active_excursions(self.rig))
        self.learning: list[np.ndarray] = []  # (signals, spr) per revolution, until learned
        self.running: dict[str, IndicatorState] = {}  # NA4/NB4 history without a baseline
        self.analysis = analysis_options(cfg)
        self.geometry = FusionGeometry(g.sensor_radius_m, g.pitch_radius_m,
                                       g.pressure_angle_deg)
        self.history: collections.deque[np.ndarray] = collections.deque(
            maxlen=max(cfg.monitor.tsa_revs, cfg.monitor.window_samples // self.spr))
        self.plan: SignalPlan | None = None  # of the current stream (None: not known yet)
        self.names: tuple[str, ...] = ()  # the signals of the last stream that had a plan
        self.stream_epoch: int | None = None
        self.asked_at = -math.inf  # monotonic time of the last sensor/info query
        self.retry_s = INFO_RETRY_S
        self.stream_warned = False
        self.layout_unknown_revs = 0
        self.written = False  # the baseline file of choice.write_to
        self.judged = 0  # (signal, indicator) pairs judged in the latest revolution
        self.commands = CommandHistory(cfg.controller.delay_revs)
        log.info("baseline: %s", self.choice.describe())

    # -- alerts -----------------------------------------------------------------------------
    def _alert(self, kind: str, severity: str, rev: int, message: str,
               evidence: dict[str, float], *, cleared: bool = False,
               location: fd.Location | None = None) -> None:
        pub = self.alert_pub
        alert = pub.build(  # the id carries this monitor's epoch: unique across restarts
            Alert, id=f"{self.rig}:{kind}:{rev}:{'clear' if cleared else 'raise'}:"
                      f"{pub.epoch:x}.{pub.seq}", kind=kind,
            severity="info" if cleared else severity, rev=rev, message=message,
            evidence={k: v for k, v in evidence.items() if np.isfinite(v)}, cleared=cleared,
            angle_deg=None if location is None else location.angle_deg,
            angle_span_deg=None if location is None else location.span_deg,
            tooth=None if location is None else fd.tooth_index(location.angle_deg,
                                                               self.cfg.gear.teeth))
        if not self.store.add(alert):
            return  # already stored (and published) before a restart
        self.alert_pub.put(alert)
        log.warning("alert %s %s rev %d: %s", alert.severity, kind, rev, message)

    def _flag(self, kind: str, evidence: bool, rev: int, severity: str, raise_text: str,
              clear_text: str, values: dict[str, float]) -> None:
        self.flags, change = self.flags.update(kind, evidence)
        self._raise_or_clear(kind, change, rev, severity, raise_text, clear_text, values)

    def _raise_or_clear(self, kind: str, change: str | None, rev: int, severity: str,
                        raise_text: str, clear_text: str, values: dict[str, float]) -> None:
        if change is not None:
            self._alert(kind, severity, rev, raise_text if change == "raise" else clear_text,
                        values, cleared=change == "clear")

    # -- control/state ----------------------------------------------------------------------
    def on_controller(self, s: ControllerState) -> None:
        self.commands = self.commands.add(s.rev, s.command_w - 1j * s.command_v)
        self._flag("control_diverged", s.diverged, s.rev, "alarm",
                   "The vibration controller diverged and switched itself off (safe state); "
                   "check the actuators and the secondary-path estimate.",
                   "The vibration controller is running normally again.",
                   {"cost_m2_per_s4": s.cost})

    def on_allocator(self, s: AllocatorState) -> None:
        self._flag("actuator_saturation", s.clipped, s.rev, "warning",
                   f"Actuator forces hit their limits (peak {s.peak_force_n:.0f} N): the "
                   "vibration is not fully cancelled.",
                   "Actuator forces are back within their limits.",
                   {"peak_force_n": s.peak_force_n})
        self._flag("watchdog", s.watchdog, s.rev, "warning",
                   "No control commands: the actuators were ramped to zero (safe state).",
                   "Control commands are back; the actuators are driven again.",
                   {"peak_force_n": s.peak_force_n})

    # -- the sensor stream -------------------------------------------------------------
    def on_block(self, revolutions: list[Revolution]) -> None:
        """The revolutions one block completed (a new stream: find its layout first)."""
        if self.samples.epoch != self.stream_epoch:
            self.stream_epoch = self.samples.epoch
            self.plan, self.asked_at, self.stream_warned = None, -math.inf, False
            self.retry_s = INFO_RETRY_S
            self.history.clear()
        if self.plan is None and self.samples.epoch is not None:
            self._ask_layout()
        for rev in revolutions:
            self.on_revolution(rev)

    def _ask_layout(self) -> None:
        """Ask ``sensor/info`` (meshguard.services.sensor_stream.ask_layout, as the controller
        does);
        unanswered or not analysable, ask again after ``INFO_RETRY_S``, doubling up to
        ``INFO_RETRY_MAX_S``."""
        now = time.monotonic()
        if now - self.asked_at < self.retry_s:
            return
        self.asked_at = now
        layout = ask_layout(self.bus, self.samples.stream_channels, log,
                            timeout_s=INFO_TIMEOUT_S)
        self.retry_s = min(2 * self.retry_s, INFO_RETRY_MAX_S)  # for the next ask, if any
        if layout is None:
            self._warn_once("the new sensor stream's revolutions are skipped (counted) until "
                            "sensor/info describes it")
            return
        try:
            plan = plan_signals(layout, self.cfg.monitor.channels)
        except LayoutError as exc:
            self._warn_once(f"the sensor stream cannot be analysed: {exc}; its revolutions "
                            "are skipped (counted) until a stream that can")
            return
        self._start(plan, layout)

    def _warn_once(self, text: str) -> None:
        if not self.stream_warned:
            self.stream_warned = True
            log.warning("%s", text)

    def _start(self, plan: SignalPlan, layout: SensorLayout) -> None:
        if self.learning and self.names != plan.names:
            self.learning = []  # other signals: learn the indicator baseline on these
        self.running = {k: v for k, v in self.running.items() if k in plan.names}
        self.plan, self.names = plan, plan.names
        log.info("sensor stream %x: %s; analysing %s, primary %s", self.stream_epoch or 0,
                 ", ".join(f"{n} ({m})" for n, m in
                           zip(layout.names, layout.mountings, strict=True)),
                 ", ".join(plan.names), plan.primary)
        if self.choice.tooth_signal not in (None, plan.primary):
            log.warning("the tooth-fault baseline was learned on %s, the primary signal is %s",
                        self.choice.tooth_signal, plan.primary)
        if self.judge is not None:
            missing = [n for n in plan.names if n not in self.judge.baseline.indicators]
            if missing:
                log.warning("the indicator baseline has no %s: their indicators are published, "
                            "not judged", ", ".join(missing))

    # -- revolutions ------------------------------------------------------------------------
    def on_revolution(self, r: Revolution) -> None:
        if self.plan is None:
            self.layout_unknown_revs += 1
            return
        signals = self.plan.extract(r.samples, self.geometry)
        self.history.append(signals)
        self._learn_indicators(signals, r.rev)
        window_revs = self.cfg.monitor.window_samples // self.spr
        if len(self.history) < window_revs:
            return  # the first analysis window is not full yet
        images = r.rev % self.cfg.monitor.tfd_every_revs == 0
        window = np.concatenate([h[0] for h in list(self.history)[-window_revs:]])
        analysis = analyse_revolution(window, images=images, **self.analysis)
        self.tooth, verdict = self.policy.update(
            self.tooth, rev=r.rev, residual_rms_m_per_s2=analysis.residual_rms,
            command_step_n=self.commands.step_n(r.rev))
        learned = verdict.learned
        if learned is not None:
            self.store.save_baseline(self.rig, learned)
            log.info("tooth-fault baseline learned on %s over revs up to %d: residual rms "
                     "%.4g (scaled MAD %.2g)", self.plan.primary, r.rev,
                     learned.median_m_per_s2, learned.scaled_mad_m_per_s2)
            self._write_baseline_file()
        if verdict.change is not None:
            self._tooth_alert(r.rev, verdict, analysis, window)
        indicators = self._judge_indicators(r.rev)
        self.flags, change, lost = self.flags.update_count("sensor_gap", self.samples.lost)
        self._raise_or_clear("sensor_gap", change, r.rev, "warning",
                             f"Sensor samples were lost ({lost} revolution(s) or blocks); "
                             "monitoring and control skip incomplete revolutions.",
                             "The sensor stream is complete again.",
                             {"gaps": float(self.samples.lost)})
        self._publish_metrics(r.rev, analysis, verdict, indicators)
        if images:
            self._publish_images(r.rev, analysis)

    def _learn_indicators(self, signals: np.ndarray, rev: int) -> None:
        """Collect revolutions for an indicator baseline learned in this run; learn it once
        there are ``monitor.learn_revs`` consecutive ones with a steady command (a
        converging controller changes every indicator of the signal it controls)."""
        assert self.plan is not None
        if self.judge is not None:
            return
        if self.commands.relative_step(rev) > self.cfg.monitor.learn_max_step_ratio:
            self.learning = []
            return
        self.learning.append(signals)
        if len(self.learning) < self.cfg.monitor.learn_revs:
            return
        baseline = ib.learn_baseline(np.stack(self.learning, axis=1), channels=self.plan.names,
                                     teeth=self.cfg.gear.teeth,
                                     tsa_revs=self.cfg.monitor.tsa_revs)
        self.learning = []
        self.judge = ib.ExcursionJudge(baseline, excursion_policy(self.cfg)).restored(
            self.store.active_excursions(self.rig))  # an earlier run's raised ones clear
        self.store.save_indicator_baseline(self.rig, baseline)
        log.info("indicator baseline learned over revs up to %d (%d revolutions, TSA of %d) "
                 "for %s", rev, baseline.learned_revs, baseline.tsa_revs,
                 ", ".join(baseline.channels))
        self._write_baseline_file()

    def _write_baseline_file(self) -> None:
        """Write the baseline file of ``choice.write_to`` once both parts are learned."""
        path, judge, tooth = self.choice.write_to, self.judge, self.tooth.baseline
        if path is None or self.written or judge is None or tooth is None:
            return
        assert self.plan is not None
        both = replace(judge.baseline, tooth_fault=ib.ToothFaultSection(self.plan.primary,
                                                                        tooth))
        partial = Path(f"{path}.partial")
        try:
            partial.write_text(both.to_json() + "\n")
            os.replace(partial, path)
        except OSError as exc:
            log.error("the learned baseline could not be written to %s: %s", path, exc)
            return
        self.written = True
        log.info("baseline file written: %s", path)

    def _judge_indicators(self, rev: int) -> dict[str, dict[str, float]]:
        """Every signal's indicators on the TSA of its last ``tsa_revs`` revolutions (none
        before there are that many), judged when there is a baseline."""
        assert self.plan is not None
        k = self.cfg.monitor.tsa_revs
        if len(self.history) < k:
            return {}
        judge = self.judge
        indicators, self.running = ib.signal_indicators(
            np.stack(list(self.history)[-k:], axis=1), names=self.plan.names,
            teeth=self.cfg.gear.teeth, reference=None if judge is None
            else judge.baseline.reference, running=self.running)
        self.judged = 0
        if judge is not None:
            heard = audible(indicators, judge.baseline,
                            floor=self.cfg.monitor.indicator_floor_rms)
            self.judged = sum(len(judge.baseline.indicators.get(signal, {}).keys() & values)
                              for signal, values in heard.items())
            self.judge, events = judge.update(heard, rev=rev)
            for event in events:
                self._excursion_alert(event)
        return indicators

    def _excursion_alert(self, e: ib.ExcursionEvent) -> None:
        raised = e.type == "indicator_excursion"
        ratio = "" if e.baseline_median == 0 else f", ×{e.value / e.baseline_median:.2f}"
        values = {f"{e.indicator}{SEPARATOR}{e.channel}": e.value,
                  "baseline_median": e.baseline_median, "baseline_scale": e.baseline_scale,
                  "scale_units": e.scale_units}
        policy = excursion_policy(self.cfg)
        if raised:
            text = (f"Indicator {e.indicator} of {e.channel} = {e.value:.4g} is off its "
                    f"healthy baseline {e.baseline_median:.4g} ± {e.baseline_scale:.3g} "
                    f"({e.scale_units:+.1f} scales{ratio}) for {policy.raise_revs} "
                    "revolutions: the gear's condition has changed; inspect it.")
        else:
            text = (f"Indicator {e.indicator} of {e.channel} = {e.value:.4g} is back within "
                    f"{policy.clear_scale_units:g} scales of its baseline "
                    f"{e.baseline_median:.4g} ± {e.baseline_scale:.3g}.")
        self._alert("indicator_excursion", "alarm", e.rev, text, values, cleared=not raised)

    def _tooth_alert(self, rev: int, verdict: ToothVerdict, a: RevolutionAnalysis,
                     window: np.ndarray) -> None:
        assert self.tooth.baseline is not None  # only judged revolutions change the alert
        loc = a.location
        swt = a.swt_location or analyse_revolution(window, **self.analysis).swt_location
        values = defined_values({
            "residual_rms_m_per_s2": a.residual_rms, "residual_ratio": verdict.ratio,
            "threshold_ratio": self.policy.threshold_ratio(self.tooth.baseline),
            "peak_to_background": loc.peak_to_background,
            "effort_n": self.commands.effort_n(rev),
            "swt_angle_deg": None if swt is None else swt.angle_deg})
        if verdict.change == "clear":
            self._alert("tooth_fault", "info", rev, "The localised vibration of the tooth "
                        "fault has gone.", values, cleared=True)
            return
        tooth = fd.tooth_index(loc.angle_deg, self.cfg.gear.teeth)
        self._alert("tooth_fault", verdict.severity, rev,
                    f"Tooth {tooth} (around {loc.angle_deg:.0f}° of shaft angle, "
                    f"{loc.span_deg[0]:.0f}°–{loc.span_deg[1]:.0f}°) rings the gear mesh "
                    f"{'far' if verdict.ratio is None else f'{verdict.ratio:.1f}×'} above its "
                    "healthy level: inspect it for a crack.",
                    values, location=loc)

    def _publish_metrics(self, rev: int, a: RevolutionAnalysis, verdict: ToothVerdict,
                         indicators: dict[str, dict[str, float]]) -> None:
        assert self.plan is not None
        self.metrics_pub.send(Metrics, rev=rev, values=defined_values({
            **metric_values(indicators, self.plan.primary),
            "residual_rms_m_per_s2": a.residual_rms,
            "fault_angle_deg": a.location.angle_deg,
            "peak_to_background": a.location.peak_to_background,
            "signal_peak_to_background": a.signal_pbr,
            "swt_angle_deg": None if a.swt_location is None else a.swt_location.angle_deg,
            "residual_ratio": self.policy.healthy_ratio(self.tooth.baseline, a.residual_rms),
            "rejected": float(self.samples.rejects.total + self.states.rejects.total),
            "layout_unknown_revs": float(self.layout_unknown_revs),
            "indicators_judged": float(self.judged),
            "effort_n": self.commands.effort_n(rev),
            "control_transient": float(verdict.transient)}))

    def _publish_images(self, rev: int, a: RevolutionAnalysis) -> None:
        order_max = float(a.orders[-1] + (a.orders[1] - a.orders[0]))
        for (kernel, signal), tfr in a.images.items():
            self.tfd_pub.send(TfdFrame, rev=rev, kernel=kernel, signal=signal,
                              order_max=order_max,
                              image=image_db(tfr, n_orders=IMAGE_ORDERS).astype(np.float32))

    # -- history queries --------------------------------------------------------------------
    def answer_queries(self) -> None:
        for query in self.queries.drain():
            with query:
                try:
                    params = query.parameters
                    severity = params.get("severity") or "info"
                    if severity not in SEVERITY_RANK:
                        raise ValueError(f"severity={severity!r}: one of {list(SEVERITY_RANK)}")
                    alerts = self.store.query(
                        self.rig, from_rev=_int_param(params.get("from_rev")),
                        to_rev=_int_param(params.get("to_rev")), min_severity=severity)
                except ValueError as exc:
                    query.reply_err(str(exc).encode())
                    continue
                for i, alert in enumerate(alerts):  # distinct keys: consolidation keeps all
                    reply_on(query, keys.history_reply(self.rig, i), alert.encode())

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.answer_queries()
            for raw in self.states.drain():
                msg = self.states.decode_one_of(raw, (ControllerState, AllocatorState))
                if isinstance(msg, ControllerState):
                    self.on_controller(msg)
                elif isinstance(msg, AllocatorState):
                    self.on_allocator(msg)
            self.on_block(self.samples.next_revolutions(timeout=0))  # one block
            if not self.samples.peek():
                self.bus.wait(stop, WAIT_S)
        log.info("monitor stopped: %d alerts published, %d rejected %s, %d control "
                 "transients skipped", self.alert_pub.seq, self.samples.rejects.total
                 + self.states.rejects.total, dict(self.samples.rejects.counts
                                                   + self.states.rejects.counts),
                 self.tooth.transients)
        if self.layout_unknown_revs:
            log.info("%d revolutions skipped: the stream's layout was not known",
                     self.layout_unknown_revs)
        self.store.close()


def _int_param(text: str | None) -> int | None:
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{text!r} is not an integer revolution") from None


def run(cfg: Config, stop: threading.Event, credentials: Path, *,
        fresh_baseline: bool = False) -> int:
    with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "monitor", credentials,
                  stop=stop) as bus:
        node = MonitorNode(cfg, bus, fresh_baseline=fresh_baseline)
        log.info("monitor up: rig %s, %s + swt every revolution (hop %d), indicators on TSAs "
                 "of %d revolutions, alerts in %s", cfg.rig, cfg.monitor.kernel,
                 cfg.monitor.hop_samples, cfg.monitor.tsa_revs, node.store.path)
        node.run(stop)
    return 0
