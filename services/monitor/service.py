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
import threading
from pathlib import Path

import numpy as np

from common import fault_detection as fd
from common import gear_metrics, keys, sensors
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
from common.monitoring import RevolutionAnalysis, analyse_revolution, image_db
from common.revolution import Revolution

from .store import AlertStore

log = logging.getLogger("meshguard.monitor")
TSA_REVS = 4  # revolutions averaged for the condition indicators
EVIDENCE_SIGMA = 6.0  # residual rms above baseline mean + this many standard deviations …
EVIDENCE_FACTOR = 1.5  # … and above this multiple of the baseline mean
ALARM_FACTOR = 3.0  # residual rms ratio from which a tooth fault is an alarm, not a warning
LEARN_RINGING_SHARE = 1.0  # revolutions whose command-step ringing exceeds this share of
# their own residual rms (or of the floor) are not learned from …
SKIP_RINGING_SHARE = 3.0  # … and beyond this share of the baseline (or floor) not judged at
# all (it would hide a fault)
BASELINE_SKIP_REVS = 1  # start-up ringing of the plant (it decays e^-19 per revolution)
CLEAR_REVS = 5  # quiet revolutions before an alert clears
COMMAND_MEMORY_REVS = 256  # controller commands kept: the monitor may lag the loop
IMAGE_ORDERS = 64  # rows of a published TFD image
WAIT_S = 1.0  # longest wait for a block, a state or a query before looking again


class MonitorNode:
    def __init__(self, cfg: Config, bus: Bus) -> None:
        self.cfg, self.bus = cfg, bus
        g = cfg.gear
        self.rig = cfg.rig
        self.spr = g.samples_per_rev
        self.gain = sensors.torsional_gain(g.sensor_radius_m, g.pitch_radius_m,
                                           g.pressure_angle_deg)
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
        self.baseline = self.store.load_baseline(self.rig)
        if self.baseline_file is not None and self.baseline_file.exists():
            try:
                self.baseline = fd.Baseline.from_json(self.baseline_file.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"monitor.baseline_file = {str(self.baseline_file)!r}: "
                                  f"{exc}") from None
        self.learner = fd.BaselineLearner()
        self.hysteresis: dict[str, fd.Hysteresis] = {}
        for kind in self.store.active_kinds(self.rig):
            self.hysteresis[kind] = fd.Hysteresis(CLEAR_REVS, active=True)
        self.history: collections.deque[np.ndarray] = collections.deque(
            maxlen=max(TSA_REVS, cfg.monitor.window_samples // self.spr))
        self.indicator_state: gear_metrics.IndicatorState | None = None
        self.commands: dict[int, np.ndarray] = {}  # controller state rev → |command| per order
        self.transients = 0
        self.gaps_seen = 0
        if self.baseline is not None:
            log.info("baseline loaded: residual rms %.4g ± %.2g m/s² over %d revolutions",
                     self.baseline.mean, self.baseline.std, self.baseline.revs)

    # -- alerts -----------------------------------------------------------------------------
    def _transition(self, kind: str, evidence: bool) -> str | None:
        state = self.hysteresis.get(kind, fd.Hysteresis(CLEAR_REVS))
        self.hysteresis[kind], change = state.update(evidence)
        return change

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
        change = self._transition(kind, evidence)
        if change is not None:
            self._alert(kind, severity, rev, raise_text if change == "raise" else clear_text,
                        values, cleared=change == "clear")

    # -- control/state ----------------------------------------------------------------------
    def on_controller(self, s: ControllerState) -> None:
        self.commands[s.rev] = s.command_w - 1j * s.command_v
        for old in [r for r in self.commands if r < s.rev - COMMAND_MEMORY_REVS]:
            del self.commands[old]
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
    def effort(self, rev: int) -> float:
        """The controller's command magnitude (N, rms over orders) computed after ``rev``."""
        c = self.commands.get(rev)
        return 0.0 if c is None else float(np.sqrt(np.sum(np.abs(c) ** 2)))

    def healthy_ratio(self, baseline: fd.Baseline, residual_rms: float) -> float:
        """Residual rms over the healthy level: the baseline, but never below the floor (a
        noise-free simulation's baseline is round-off)."""
        return residual_rms / max(baseline.mean, self.cfg.monitor.fault_floor_m_per_s2)

    def step_ringing(self, rev: int) -> float:
        """Rms (m/s²) of the ringing that the step between the commands applied in ``rev − 1``
        and ``rev`` starts (``fault_detection.step_ringing_rms``, an upper bound)."""
        d = self.cfg.controller.delay_revs
        now, before = self.commands.get(rev - 1 - d), self.commands.get(rev - 2 - d)
        if now is None or before is None:
            return 0.0
        g = self.cfg.gear
        return fd.step_ringing_rms(
            float(np.sum(np.abs(now - before))), mass_kg=g.mass_kg,
            damping_ratio=g.damping_ratio, natural_rad_per_s=np.sqrt(g.k0_n_per_m / g.mass_kg),
            revolution_s=1.0 / g.shaft_hz)

    def on_revolution(self, r: Revolution) -> None:
        theta = r.angle_rad + 2 * np.pi * np.arange(self.spr) / self.spr
        torsional, _, _ = sensors.fuse(sensors.sensor_trig(theta), r.samples,
                                       self.cfg.sensors.gravity_m_per_s2)
        error = torsional / self.gain
        self.history.append(error)
        window_revs = self.cfg.monitor.window_samples // self.spr
        if len(self.history) < window_revs:
            return  # the first analysis window is not full yet
        images = r.rev % self.cfg.monitor.tfd_every_revs == 0
        window = np.concatenate(list(self.history)[-window_revs:])
        analysis = analyse_revolution(window, self.cfg, images=images)
        ringing = self.step_ringing(r.rev)
        reference = max(self.baseline.mean if self.baseline else 0.0,
                        self.cfg.monitor.fault_floor_m_per_s2)
        transient = ringing > SKIP_RINGING_SHARE * reference
        self.transients += transient
        if (self.baseline is None and r.rev >= BASELINE_SKIP_REVS
                and ringing <= LEARN_RINGING_SHARE * max(analysis.residual_rms,
                                                         self.cfg.monitor.fault_floor_m_per_s2)):
            self.learner = self.learner.add(analysis.residual_rms)
            if self.learner.n >= self.cfg.monitor.baseline_revs:
                self.baseline = self.learner.baseline()
                self.store.save_baseline(self.rig, self.baseline)
                if self.baseline_file is not None:
                    self.baseline_file.write_text(self.baseline.to_json() + "\n")
                log.info("baseline learned over revs up to %d: residual rms %.4g ± %.2g m/s²",
                         r.rev, self.baseline.mean, self.baseline.std)
        self._judge_tooth(r.rev, analysis, ringing, transient, window)
        gaps = self.samples.lost
        self._flag("sensor_gap", gaps > self.gaps_seen, r.rev, "warning",
                   f"Sensor samples were lost ({gaps - self.gaps_seen} revolution(s) or blocks)"
                   "; monitoring and control skip incomplete revolutions.",
                   "The sensor stream is complete again.", {"gaps": float(gaps)})
        self.gaps_seen = gaps
        self._publish_metrics(r.rev, analysis, transient)
        if images:
            self._publish_images(r.rev, analysis)

    def _judge_tooth(self, rev: int, a: RevolutionAnalysis, ringing: float,
                     transient: bool, window: np.ndarray) -> None:
        if self.baseline is None or transient:
            return
        ratio = self.healthy_ratio(self.baseline, a.residual_rms)
        evidence = self.baseline.exceeds(a.residual_rms, sigma=EVIDENCE_SIGMA,
                                         factor=EVIDENCE_FACTOR,
                                         floor=self.cfg.monitor.fault_floor_m_per_s2,
                                         known_rms=ringing)
        change = self._transition("tooth_fault", evidence)
        if change is None:
            return
        loc = a.location
        swt = a.swt_location or analyse_revolution(window, self.cfg).swt_location
        values = {"residual_rms_m_per_s2": a.residual_rms, "residual_ratio": ratio,
                  "threshold_ratio": max(EVIDENCE_FACTOR, 1 + EVIDENCE_SIGMA
                                         * self.baseline.std / self.baseline.mean),
                  "peak_to_background": loc.peak_to_background,
                  "effort_n": self.effort(rev)}
        if swt is not None:
            values["swt_angle_deg"] = swt.angle_deg
        if change == "clear":
            self._alert("tooth_fault", "info", rev, "The localised vibration of the tooth "
                        "fault has gone.", values, cleared=True)
            return
        tooth = fd.tooth_index(loc.angle_deg, self.cfg.gear.teeth)
        self._alert("tooth_fault", "alarm" if ratio >= ALARM_FACTOR else "warning", rev,
                    f"Tooth {tooth} (around {loc.angle_deg:.0f}° of shaft angle, "
                    f"{loc.span_deg[0]:.0f}°–{loc.span_deg[1]:.0f}°) rings the gear mesh "
                    f"{ratio:.1f}× above its healthy level: inspect it for a crack.",
                    values, location=loc)

    def _publish_metrics(self, rev: int, a: RevolutionAnalysis, transient: bool) -> None:
        tsa = np.mean(np.stack(list(self.history)[-TSA_REVS:]), axis=0)
        values, self.indicator_state = gear_metrics.condition_indicators(
            tsa, teeth=self.cfg.gear.teeth, samples_per_rev=self.spr,
            state=self.indicator_state)
        values.update(residual_rms_m_per_s2=a.residual_rms, fault_angle_deg=a.location.angle_deg,
                      peak_to_background=a.location.peak_to_background,
                      signal_peak_to_background=a.signal_pbr,
                      rejected=float(self.samples.rejects.total + self.states.rejects.total),
                      effort_n=self.effort(rev), control_transient=float(transient))
        if a.swt_location is not None:
            values["swt_angle_deg"] = a.swt_location.angle_deg
        if self.baseline is not None:
            values["residual_ratio"] = self.healthy_ratio(self.baseline, a.residual_rms)
        values = {k: float(v) for k, v in values.items() if np.isfinite(v)}  # undefined: out
        self.metrics_pub.send(Metrics, rev=rev, values=values)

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
                 self.transients)
        self.store.close()


def _int_param(text: str | None) -> int | None:
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{text!r} is not an integer revolution") from None


def run(cfg: Config, stop: threading.Event) -> int:
    with ZenohBus(cfg.bus.router_endpoint, cfg.rig, "monitor") as bus:
        node = MonitorNode(cfg, bus)
        log.info("monitor up: rig %s, %s + swt every revolution (hop %d), baseline %d revs, "
                 "alerts in %s", cfg.rig, cfg.monitor.kernel, cfg.monitor.hop_samples,
                 cfg.monitor.baseline_revs, cfg.monitor.data_dir)
        node.run(stop)
    return 0
