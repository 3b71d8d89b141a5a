"""The condition monitor: sensor/accel + control/state → monitor/alerts, metrics, tfd.

Per completed revolution it fuses the three sensors into the mesh acceleration, runs
``common.monitoring.analyse_revolution`` (pseudo-WVD and SWT of the signal and of its
residual, fault location), the gear condition indicators of ``common.gear_metrics`` over a
short time-synchronous average, and the tooth-fault detector of ``common.fault_detection``
against a baseline learned over the first healthy revolutions (kept in the alert store, so a
restarted monitor does not relearn it from a faulty gear), or loaded from
``monitor.baseline_file`` — learned on a healthy gear and kept for the one to watch. From
``control/state`` it raises ``control_diverged``, ``actuator_saturation`` and ``watchdog``
alerts; from the sample stream ``sensor_gap``.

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
import threading
from pathlib import Path
from typing import Any

import numpy as np

from common import fault_detection as fd
from common import gear_metrics, keys, sensors
from common.alert_flags import AlertFlags
from common.bus import Bus, Inbox, QueryInbox, SampleInbox, ZenohBus, reply_on
from common.config import Config, ConfigError
from common.messages import (
    SEVERITY_RANK,
    Alert,
    AllocatorState,
    ControllerState,
    Metrics,
    TfdFrame,
)
from common.monitoring import (
    RevolutionAnalysis,
    analyse_revolution,
    defined_values,
    image_db,
)
from common.revolution import Revolution
from common.tooth_fault_policy import (
    CommandHistory,
    ToothFaultPolicy,
    ToothVerdict,
)

from .store import AlertStore

log = logging.getLogger("meshguard.monitor")
TSA_REVS = 4  # revolutions averaged for the condition indicators
IMAGE_ORDERS = 64  # rows of a published TFD image
WAIT_S = 1.0  # longest wait for a block, a state or a query before looking again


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


class MonitorNode:
    def __init__(self, cfg: Config, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        g = cfg.gear
        self.rig = cfg.rig
        self.spr = g.samples_per_rev
        self.samples = SampleInbox("monitor", self.spr, maxsize=16384)
        self.states = Inbox("monitor-state")
        self.queries = QueryInbox()
        bus.subscribe(keys.SENSOR_ACCEL, self.samples)
        bus.subscribe(keys.CONTROL_STATE, self.states)
        bus.queryable(f"{keys.MONITOR_ALERT_HISTORY}/**", self.queries)
        self.alert_pub = bus.publisher(keys.MONITOR_ALERTS, control=True)
        self.metrics_pub = bus.publisher(keys.MONITOR_METRICS, control=False)
        self.tfd_pub = bus.publisher(keys.MONITOR_TFD, control=False)
        bus.declare_alive()
        self.store = AlertStore(Path(cfg.monitor.data_dir) / "alerts.sqlite")
        self.baseline_file = Path(cfg.monitor.baseline_file) if cfg.monitor.baseline_file \
            else None
        baseline = self.store.load_baseline(self.rig)
        if self.baseline_file is not None and self.baseline_file.exists():
            try:
                baseline = fd.Baseline.from_json(self.baseline_file.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"monitor.baseline_file = {str(self.baseline_file)!r}: "
                                  f"{exc}") from None
        self.policy = tooth_fault_policy(cfg)
        active = set(self.store.active_kinds(self.rig))
        self.tooth = self.policy.initial_state(baseline, active="tooth_fault" in active)
        self.flags = AlertFlags.restored(active - {"tooth_fault"},
                                         clear_revs=self.policy.clear_revs)
        self.analysis = analysis_options(cfg)
        self.history: collections.deque[np.ndarray] = collections.deque(
            maxlen=max(TSA_REVS, cfg.monitor.window_samples // self.spr))
        self.indicator_state: gear_metrics.IndicatorState | None = None
        self.commands = CommandHistory(cfg.controller.delay_revs)
        if baseline is not None:
            log.info("baseline loaded: residual rms %.4g m/s² (scaled MAD %.2g) over %d "
                     "revolutions", baseline.median_m_per_s2, baseline.scaled_mad_m_per_s2,
                     baseline.revs)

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

    # -- revolutions ------------------------------------------------------------------------
    def on_revolution(self, r: Revolution) -> None:
        g = self.cfg.gear
        self.history.append(sensors.mesh_acceleration(
            r.samples, sensor_radius_m=g.sensor_radius_m, pitch_radius_m=g.pitch_radius_m,
            pressure_angle_deg=g.pressure_angle_deg))
        window_revs = self.cfg.monitor.window_samples // self.spr
        if len(self.history) < window_revs:
            return  # the first analysis window is not full yet
        images = r.rev % self.cfg.monitor.tfd_every_revs == 0
        window = np.concatenate(list(self.history)[-window_revs:])
        analysis = analyse_revolution(window, images=images, **self.analysis)
        self.tooth, verdict = self.policy.update(
            self.tooth, rev=r.rev, residual_rms_m_per_s2=analysis.residual_rms,
            command_step_n=self.commands.step_n(r.rev))
        learned = verdict.learned
        if learned is not None:
            self.store.save_baseline(self.rig, learned)
            if self.baseline_file is not None:
                self.baseline_file.write_text(learned.to_json() + "\n")
            log.info("baseline learned over revs up to %d: residual rms %.4g m/s² (scaled MAD "
                     "%.2g)", r.rev, learned.median_m_per_s2, learned.scaled_mad_m_per_s2)
        if verdict.change is not None:
            self._tooth_alert(r.rev, verdict, analysis, window)
        self.flags, change, lost = self.flags.update_count("sensor_gap", self.samples.lost)
        self._raise_or_clear("sensor_gap", change, r.rev, "warning",
                             f"Sensor samples were lost ({lost} revolution(s) or blocks); "
                             "monitoring and control skip incomplete revolutions.",
                             "The sensor stream is complete again.",
                             {"gaps": float(self.samples.lost)})
        self._publish_metrics(r.rev, analysis, verdict)
        if images:
            self._publish_images(r.rev, analysis)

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

    def _publish_metrics(self, rev: int, a: RevolutionAnalysis, verdict: ToothVerdict) -> None:
        tsa = np.mean(np.stack(list(self.history)[-TSA_REVS:]), axis=0)
        values, self.indicator_state = gear_metrics.condition_indicators(
            tsa, teeth=self.cfg.gear.teeth, samples_per_rev=self.spr,
            state=self.indicator_state)
        self.metrics_pub.send(Metrics, rev=rev, values=defined_values({
            **values, "residual_rms_m_per_s2": a.residual_rms,
            "fault_angle_deg": a.location.angle_deg,
            "peak_to_background": a.location.peak_to_background,
            "signal_peak_to_background": a.signal_pbr,
            "swt_angle_deg": None if a.swt_location is None else a.swt_location.angle_deg,
            "residual_ratio": self.policy.healthy_ratio(self.tooth.baseline, a.residual_rms),
            "rejected": float(self.samples.rejects.total + self.states.rejects.total),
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
            for rev in self.samples.next_revolutions(timeout=0):  # one block
                self.on_revolution(rev)
            if not self.samples.peek():
                self.bus.wait(stop, WAIT_S)
        log.info("monitor stopped: %d alerts published, %d rejected %s, %d control "
                 "transients skipped", self.alert_pub.seq, self.samples.rejects.total
                 + self.states.rejects.total, dict(self.samples.rejects.counts
                                                   + self.states.rejects.counts),
                 self.tooth.transients)
        self.store.close()


def _int_param(text: str | None) -> int | None:
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{text!r} is not an integer revolution") from None


def run(cfg: Config, stop: threading.Event, credentials: Path) -> int:
    with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "monitor", credentials,
                  stop=stop) as bus:
        node = MonitorNode(cfg, bus)
        log.info("monitor up: rig %s, %s + swt every revolution (hop %d), baseline %d revs, "
                 "alerts in %s", cfg.rig, cfg.monitor.kernel, cfg.monitor.hop_samples,
                 cfg.monitor.baseline_revs, cfg.monitor.data_dir)
        node.run(stop)
    return 0
