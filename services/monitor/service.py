"""The condition monitor: sensor/accel + control/state → monitor/alerts, metrics, tfd.

Every verdict is ``meshguard.common.monitoring.pipeline.MonitorPipeline``'s (pure; its
docstring says what is judged, how, and how a stream's layout is found); the module-level
factories here build it from the config, and :class:`MonitorNode` wires it: it hands the
pipeline each block's stream epoch with the time, asks ``sensor/info`` when the pipeline says
so (``meshguard.services.sensor_stream.ask_layout``, as the controller does, at most
``INFO_TIMEOUT_S``; the pipeline asks again after ``INFO_RETRY_S``, doubling up to
``INFO_RETRY_MAX_S``), hands it the revolutions (``SampleInbox(channels=None)``: 1–16 rows)
and ``control/state``, and publishes, stores and logs what comes out.

Time is the sensor node's, per stream (common/wire/stream_clock.py), as the controller and the
allocator keep it: only the blocks of the stream that is the clock are assembled, so a second
stream on the same indices or a block whose index jumped is counted (``other_stream_blocks``,
``rejected/clock_jump``) and never restarts the stream; a new epoch that takes over the clock
(a restarted sensor node) is a new stream, as before. An unanswered stream of
three rows is taken at once to be the report's three tangential sensors (the simulated
plant's layout, and every earlier sensor node's; a warning says so), as the controller takes
it: both then read the same rows, and at worst three housing channels are fused into a signal
no baseline knows.

Which baselines are used and where they came from is decided by
``meshguard.common.monitoring.monitor_baseline`` (``monitor.baseline_file``,
``--fresh-baseline``, the store's from an earlier run) and logged at start; a part that is not
given is learned in this run and kept in the alert store.

Alerts are published first and then stored (SQLite in ``monitor.store_dir``, through
``meshguard.services.monitor.store.StoreKeeper``): a store that fails -- full, read-only,
corrupt, locked -- costs no live alert; it is reported by a ``store_failed`` warning (cleared
when it works again) and in the health counters (``store_*``). The stored and the pending
alerts are served to late subscribers by the ``monitor/alerts/history`` queryable: selector
parameters ``from_rev``, ``to_rev`` (inclusive) and ``severity`` (minimum: info, warning,
alarm); one reply per alert, in revolution order.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

from meshguard.common.config import Config, ConfigError
from meshguard.common.dsp.revolution import Revolution
from meshguard.common.model.actuators import max_force_ratio
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.alert_wording import AlertDecision, store_failed
from meshguard.common.monitoring.monitor_baseline import BaselineChoice, choose_baseline
from meshguard.common.monitoring.monitor_signals import FusionGeometry
from meshguard.common.monitoring.pipeline import (
    AnalysisSettings,
    BaselineFile,
    LayoutRetry,
    MonitorPipeline,
    Step,
)
from meshguard.common.monitoring.store_guard import StoreGuard
from meshguard.common.monitoring.tooth_fault_policy import ToothFaultPolicy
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
from meshguard.common.wire.stream_clock import StreamClock
from meshguard.services.sensor_stream import ask_layout

from .store import EarlierRun, IndicatorBaselineRecord, StoreKeeper, ToothBaselineRecord

log = logging.getLogger("meshguard.monitor")
IMAGE_ORDERS = 64  # rows of a published TFD image
WAIT_S = 1.0  # longest wait for a block, a state or a query before looking again
INFO_TIMEOUT_S = 0.5  # longest wait for a sensor/info answer (the loop waits meanwhile)
INFO_RETRY_S = 1.0  # first wait before asking again about a stream not yet described
INFO_RETRY_MAX_S = 30.0  # ... doubling up to this
LOG_LEVELS = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


def analysis_options(cfg: Config) -> dict[str, Any]:
    """The keyword arguments of ``monitoring.analyse_revolution`` for ``cfg``."""
    g, mon = cfg.gear, cfg.monitor
    return {"samples_per_rev": g.samples_per_rev, "teeth": g.teeth, "fs_hz": g.fs_hz,
            "natural_rad_per_s": math.sqrt(g.k0_n_per_m / g.mass_kg),
            "damping_ratio": g.damping_ratio, "hop_samples": mon.hop_samples,
            "kernel": mon.kernel}


def tooth_fault_policy(cfg: Config) -> ToothFaultPolicy:
    """The tooth-fault policy for ``cfg`` (thresholds at their defaults; a suspension settles
    over the analysis window and one revolution more, for the ringing, which decays by
    e⁻¹⁹ per revolution)."""
    g = cfg.gear
    return ToothFaultPolicy(
        floor_m_per_s2=cfg.monitor.fault_floor_m_per_s2, baseline_revs=cfg.monitor.baseline_revs,
        mass_kg=g.mass_kg, damping_ratio=g.damping_ratio,
        natural_rad_per_s=math.sqrt(g.k0_n_per_m / g.mass_kg), revolution_s=1.0 / g.shaft_hz,
        settle_revs=cfg.monitor.window_samples // g.samples_per_rev + 1)


def excursion_policy(cfg: Config) -> ib.ExcursionPolicy:
    """The indicator-excursion policy of ``monitor.excursion_*``."""
    m = cfg.monitor
    return ib.ExcursionPolicy(
        scale_units=m.excursion_scale_units, min_ratio=m.excursion_min_ratio,
        raise_revs=m.excursion_raise_revs, clear_revs=m.excursion_clear_revs,
        clear_scale_units=m.excursion_clear_scale_units)


def monitor_pipeline(cfg: Config) -> MonitorPipeline:
    """The monitor's judgement for ``cfg`` (``sensor/info`` asked again after
    ``INFO_RETRY_S``, doubling up to ``INFO_RETRY_MAX_S``)."""
    g, m = cfg.gear, cfg.monitor
    return MonitorPipeline(
        analysis=AnalysisSettings(**analysis_options(cfg)), tooth=tooth_fault_policy(cfg),
        excursion=excursion_policy(cfg),
        geometry=FusionGeometry(g.sensor_radius_m, g.pitch_radius_m, g.pressure_angle_deg),
        channels=m.channels, tsa_revs=m.tsa_revs, window_revs=m.window_samples // g.samples_per_rev,
        tfd_every_revs=m.tfd_every_revs, learn_revs=m.learn_revs,
        learn_max_step_ratio=m.learn_max_step_ratio, indicator_floor_rms=m.indicator_floor_rms,
        delay_revs=cfg.controller.delay_revs,
        force_ratio=max_force_ratio(g.actuator_radius_m, g.pitch_radius_m,
                                    math.radians(g.pressure_angle_deg)),
        layout_retry=LayoutRetry(INFO_RETRY_S, INFO_RETRY_MAX_S), image_orders=IMAGE_ORDERS)


def load_choice(cfg: Config, earlier: EarlierRun | None, *, fresh: bool, store: str = ""
                ) -> BaselineChoice:
    """The baselines this monitor starts with (meshguard.common.monitoring.monitor_baseline),
    given what the store ``store`` holds of the earlier runs (None: as if it were empty);
    ConfigError (one line) for an unreadable or malformed ``monitor.baseline_file``."""
    mon = cfg.monitor
    file = mon.baseline_file or None
    text = None
    if file is not None and Path(file).exists():
        try:
            text = Path(file).read_text()
        except OSError as exc:
            raise ConfigError(f"monitor.baseline_file = {file!r}: {exc.strerror}") from None
    asked = earlier if earlier is not None and not fresh and file is None else EarlierRun()
    stored = None
    if asked.indicators_json is not None:
        try:
            stored = ib.Baseline.from_json(asked.indicators_json)
        except ib.BaselineError as exc:
            log.warning("the indicator baseline in the store is not used: %s", exc)
    try:
        return choose_baseline(
            fresh=fresh, file=file, file_text=text, stored_indicators=stored,
            stored_tooth=asked.tooth, store=store, teeth=cfg.gear.teeth,
            samples_per_rev=cfg.gear.samples_per_rev, tsa_revs=mon.tsa_revs)
    except ib.BaselineError as exc:
        raise ConfigError(str(exc)) from None


def check_baseline_file(cfg: Config) -> None:
    """ConfigError (one line) now, before any connection, if ``monitor.baseline_file``
    exists and cannot be used."""
    load_choice(cfg, None, fresh=False)


class MonitorNode:
    """One rig's monitor: its inboxes and publishers on the bus, its alert store, and the
    pipeline with its state. Every verdict is the pipeline's; the node publishes, stores and
    logs what comes out."""

    def __init__(self, cfg: Config, bus: Bus, *, fresh_baseline: bool = False) -> None:
        self.bus = bus
        spr = cfg.gear.samples_per_rev
        self.samples = SampleInbox("monitor", spr, maxsize=16384, channels=None,
                                   clock=StreamClock(spr))
        self.states = Inbox("monitor-state")
        self.queries = QueryInbox()
        self.store = StoreKeeper(cfg.monitor.store_dir.absolute() / "alerts.sqlite", bus.rig,
                                 bus.epoch, StoreGuard())
        self.choice = load_choice(cfg, self.store.earlier, fresh=fresh_baseline,
                                  store=str(self.store.path))
        bus.subscribe(keys.SENSOR_ACCEL, self.samples)
        bus.subscribe(keys.CONTROL_STATE, self.states)
        bus.queryable(f"{keys.MONITOR_ALERT_HISTORY}/**", self.queries)
        self.alert_pub = bus.publisher(keys.MONITOR_ALERTS, control=True)
        self.metrics_pub = bus.publisher(keys.MONITOR_METRICS, control=False)
        self.tfd_pub = bus.publisher(keys.MONITOR_TFD, control=False)
        bus.declare_alive()
        self.pipeline = monitor_pipeline(cfg)
        self.state = self.pipeline.start(
            self.choice, active_kinds=self.store.earlier.active_kinds,
            active_excursions=self.store.earlier.active_excursions)
        bus.add_counters(self.store.counters)
        bus.add_counters(self.samples.clock_counters)
        log.info("baseline: %s", self.choice.describe())
        self._store_health()  # what opening the store found

    @property
    def judge(self) -> ib.ExcursionJudge | None:
        """The indicator judge (None: its baseline is not learned yet)."""
        return self.state.judge

    @property
    def layout_unknown_revs(self) -> int:
        """Revolutions skipped because their stream's layout was not known."""
        return self.state.layout_unknown_revs

    # -- input -----------------------------------------------------------------------------
    def on_block(self, revolutions: list[Revolution]) -> None:
        """The revolutions one block completed; a stream the pipeline wants described is
        asked about first (``sensor/info``)."""
        self.state, ask = self.pipeline.on_stream(self.state, self.samples.epoch,
                                                  now_s=time.monotonic())
        if ask:
            layout = ask_layout(self.bus, self.samples.stream_channels, log,
                                timeout_s=INFO_TIMEOUT_S)
            self._act(self.pipeline.on_layout(self.state, layout))
        for r in revolutions:
            self._act(self.pipeline.on_revolution(
                self.state, r, lost=self.samples.lost,
                rejected=self.samples.rejects.total + self.states.rejects.total,
                conflict=self.samples.clock_state.conflict))

    def on_states(self) -> None:
        """Every ``control/state`` message waiting."""
        for raw in self.states.drain():
            msg = self.states.decode_one_of(raw, (ControllerState, AllocatorState))
            if isinstance(msg, ControllerState):
                self._act(self.pipeline.on_controller(self.state, msg))
            elif isinstance(msg, AllocatorState):
                self._act(self.pipeline.on_allocator(self.state, msg))

    # -- output ----------------------------------------------------------------------------
    def _act(self, step: Step) -> None:
        """Take the pipeline's new state and do what its output says."""
        self.state, out = step
        rig = self.bus.rig
        for note in out.notes:
            log.log(LOG_LEVELS[note.level], "%s", note.text)
        if out.indicator_baseline is not None:
            self.store.add(IndicatorBaselineRecord(rig, out.indicator_baseline))
        if out.tooth_baseline is not None:
            self.store.add(ToothBaselineRecord(rig, out.tooth_baseline))
        if out.baseline_file is not None:
            write_baseline_file(out.baseline_file)
        for decision in out.alerts:
            self._alert(decision)
        if out.metrics is not None:
            self.metrics_pub.send(Metrics, rev=out.metrics.rev, values=dict(out.metrics.values))
        for f in out.frames:
            self.tfd_pub.send(TfdFrame, rev=f.rev, kernel=f.kernel, signal=f.signal,
                              order_max=f.order_max, image=f.image)
        self._store_health()

    def _alert(self, d: AlertDecision) -> None:
        pub = self.alert_pub
        alert = pub.build(  # the id carries this monitor's epoch: unique across restarts
            Alert, id=f"{pub.rig}:{d.kind}:{d.rev}:{'clear' if d.cleared else 'raise'}:"
                      f"{pub.epoch:x}.{pub.seq}", kind=d.kind, severity=d.severity, rev=d.rev,
            message=d.message, evidence=dict(d.evidence), cleared=d.cleared,
            angle_deg=None if d.location is None else d.location.angle_deg,
            angle_span_deg=None if d.location is None else d.location.span_deg, tooth=d.tooth)
        pub.put(alert)  # first: a failing store costs no live alert
        log.warning("alert %s %s rev %d: %s", alert.severity, d.kind, d.rev, d.message)
        self.store.add(alert)

    def _store_health(self) -> None:
        """Say every change of the store's health (``store_failed``, raised or cleared)."""
        while reports := self.store.take_reports():
            for report in reports:
                self._alert(store_failed(report, self.state.last_rev))

    # -- history queries -------------------------------------------------------------------
    def answer_queries(self) -> None:
        for query in self.queries.drain():
            with query:
                try:
                    params = query.parameters
                    severity = params.get("severity") or "info"
                    if severity not in SEVERITY_RANK:
                        raise ValueError(f"severity={severity!r}: one of {list(SEVERITY_RANK)}")
                    alerts = self.store.query(
                        from_rev=_int_param(params.get("from_rev")),
                        to_rev=_int_param(params.get("to_rev")), min_severity=severity)
                except ValueError as exc:
                    query.reply_err(str(exc).encode())
                    continue
                for i, alert in enumerate(alerts):  # distinct keys: consolidation keeps all
                    reply_on(query, keys.history_reply(self.bus.rig, i), alert.encode())

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            self.answer_queries()
            self.on_states()
            self.on_block(self.samples.next_revolutions(timeout=0))  # one block
            self.store.flush()  # retried with back-off while the store fails
            self._store_health()
            if not self.samples.peek():
                self.bus.wait(stop, WAIT_S)
        log.info("monitor stopped: %d alerts published, %d rejected %s, %d control "
                 "transients and %d suspended revolutions not judged", self.alert_pub.seq,
                 self.samples.rejects.total + self.states.rejects.total,
                 dict(self.samples.rejects.counts + self.states.rejects.counts),
                 self.state.tooth.transients, self.state.tooth.suspended_revs)
        if self.layout_unknown_revs:
            log.info("%d revolutions skipped: the stream's layout was not known",
                     self.layout_unknown_revs)
        self.store.close()


def write_baseline_file(file: BaselineFile) -> None:
    """Write ``file`` (through a ``.partial`` file renamed over it); a failure is logged."""
    partial = Path(f"{file.path}.partial")
    try:
        partial.write_text(file.baseline.to_json() + "\n")
        os.replace(partial, file.path)
    except OSError as exc:
        log.error("the learned baseline could not be written to %s: %s", file.path, exc)
        return
    log.info("baseline file written: %s", file.path)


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
