"""A rig as seen from the bus: what the dashboard draws and the exporter exports.

Pure: no zenoh, no web server, no clock. A service decodes messages
(``meshguard.common.wire.messages``) and
hands them to :meth:`RigView.apply`, liveliness changes to :meth:`RigView.alive`; it reads

- per-revolution history in rings (:class:`History`): the controller's error amplitude per
  order in dB re 1 m/s² and its commanded force per order (N), the allocator's peak force (N),
  the monitor's condition indicators;
- the fused torsional acceleration of the last :data:`TRACE_REVS` revolutions
  (:meth:`RigView.trace`) and its order spectrum (:meth:`RigView.spectrum`);
- the latest TFD image of each kernel and signal, the latest actuator drive;
- the alerts, deduplicated by id (:class:`AlertBook`), and the services alive;
- why the stored alerts are not shown, when more than one session answered the rig's history
  (:attr:`RigView.history_conflict`, common/wire/history.py).

What it draws is decimated here, so a drawing costs the same at any bus rate:
:func:`minmax_decimate` keeps a trace's extremes, :func:`peak_decimate` a spectrum's peaks and
:meth:`History.since` spreads at most a given number of rows over the revolutions it skips.

:func:`controller_orders` is the only reader of ``ControllerState``'s per-order fields.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from meshguard.common.arrays import FloatArray
from meshguard.common.dsp.revolution import AssemblerState, feed
from meshguard.common.model import sensors
from meshguard.common.wire.messages import (
    ActuatorDrive,
    Alert,
    AllocatorState,
    ControllerState,
    Message,
    Metrics,
    SampleBlock,
    SensorInfo,
    TfdFrame,
)

HISTORY_REVS = 4096  # revolutions of history kept per rig
TRACE_REVS = 4  # revolutions of the fused signal kept (and transformed for the spectrum)
MAX_ALERTS = 1000  # alerts kept per rig, the oldest forgotten first
BAND_REVS = 10  # an indicator's band: mean ± BAND_SIGMA σ of the first BAND_REVS values seen
BAND_SIGMA = 3.0
SPECTRUM_RANGE = 1e-6  # a spectrum shows 120 dB below its largest line
DB_FLOOR = -200.0  # dB re 1 m/s² of a zero amplitude
SERVICES = ("plant", "allocator", "controller", "monitor")  # expected up on a running rig


def controller_orders(state: ControllerState
                      ) -> tuple[tuple[int, ...], FloatArray, FloatArray, FloatArray]:
    """``(orders, error amplitude m/s², command w N, command v N)`` of a controller state,
    orders ascending; the one place that reads its per-order fields."""
    order = np.argsort(np.asarray(state.orders), kind="stable")
    return (tuple(int(state.orders[i]) for i in order), state.error_amplitude[order],
            state.command_w[order], state.command_v[order])


def amplitude_db(amplitude_m_per_s2: FloatArray) -> FloatArray:
    """20 log10(|a| / 1 m/s²), :data:`DB_FLOOR` for zero."""
    a = np.abs(np.asarray(amplitude_m_per_s2, dtype=float))
    with np.errstate(divide="ignore"):
        return np.maximum(20.0 * np.log10(a), DB_FLOOR)


def minmax_decimate(x: FloatArray, y: FloatArray, max_points: int
                    ) -> tuple[FloatArray, FloatArray]:
    """At most ``max_points`` (≥ 2) points of the trace (x, y) that keep each bucket's minimum
    and maximum in x order, so a peak never disappears from the drawing."""
    n = len(x)
    if n <= max_points:
        return np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    buckets = max(1, max_points // 2)
    edges = np.linspace(0, n, buckets + 1).astype(int)
    idx: list[int] = []
    for lo, hi in itertools.pairwise(edges):
        seg = y[lo:hi]
        a, b = lo + int(np.argmin(seg)), lo + int(np.argmax(seg))
        idx.extend((min(a, b), max(a, b)) if a != b else (a,))
    keep = np.asarray(idx)
    return np.asarray(x, dtype=float)[keep], np.asarray(y, dtype=float)[keep]


def peak_decimate(x: FloatArray, y: FloatArray, max_points: int
                  ) -> tuple[FloatArray, FloatArray]:
    """At most ``max_points`` points of a spectrum: the largest value of each bucket, at its
    own x (a line in a spectrum is never averaged away)."""
    n = len(x)
    if n <= max_points:
        return np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    edges = np.linspace(0, n, max_points + 1).astype(int)
    keep = np.array([lo + int(np.argmax(y[lo:hi]))
                     for lo, hi in itertools.pairwise(edges) if hi > lo])
    return np.asarray(x, dtype=float)[keep], np.asarray(y, dtype=float)[keep]


def spread(count: int, max_rows: int) -> NDArray[np.intp]:
    """Indices of at most ``max_rows`` rows spread evenly over ``count``, the last included."""
    if count <= max_rows:
        return np.arange(count)
    return np.unique(np.round(np.linspace(count - 1, 0, max_rows)).astype(np.intp))


class History:
    """Per-revolution rows (a revolution number plus named float columns) in a ring of
    ``capacity`` rows. A column first seen later is NaN in the rows before it, and so is a
    value a row does not carry (an indicator undefined in that revolution)."""

    def __init__(self, capacity: int = HISTORY_REVS) -> None:
        self.capacity = capacity
        self.revs = np.zeros(capacity, dtype=np.int64)
        self.columns: dict[str, FloatArray] = {}
        self.count = 0  # rows stored so far (the ring holds the last ``capacity``)

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    @property
    def last_rev(self) -> int | None:
        return None if self.count == 0 else int(self.revs[(self.count - 1) % self.capacity])

    def append(self, rev: int, values: dict[str, float]) -> None:
        """Add revolution ``rev``'s row. A repeated revolution replaces the last row; an
        earlier one (a restarted sensor node counts from 0 again) clears the history first."""
        last = self.last_rev
        if last is not None and rev < last:
            self.clear()
        if last is not None and rev == last:
            self.count -= 1
        slot = self.count % self.capacity
        self.revs[slot] = rev
        for name, column in self.columns.items():
            column[slot] = values.get(name, math.nan)
        for name in values.keys() - self.columns.keys():
            column = np.full(self.capacity, math.nan)
            column[slot] = values[name]
            self.columns[name] = column
        self.count += 1

    def clear(self) -> None:
        self.columns.clear()
        self.count = 0

    def _ordered(self) -> NDArray[np.intp]:
        n = len(self)
        start = self.count - n
        return np.arange(start, self.count) % self.capacity

    def since(self, rev: int | None, max_rows: int) -> tuple[FloatArray, dict[str, FloatArray]]:
        """Rows after revolution ``rev`` (all rows for None), at most ``max_rows`` of them
        spread evenly, the latest always included: ``(revs, {column: values})``."""
        order = self._ordered()
        if rev is not None:
            order = order[self.revs[order] > rev]
        order = order[spread(len(order), max_rows)]
        return (self.revs[order].astype(float),
                {name: column[order] for name, column in self.columns.items()})

    def first_values(self, name: str, n: int) -> FloatArray:
        """The first ``n`` defined values of column ``name`` still held."""
        column = self.columns.get(name)
        if column is None:
            return np.zeros(0)
        values = column[self._ordered()]
        return values[np.isfinite(values)][:n]


@dataclass(frozen=True)
class Band:
    """An indicator's band (its first values' mean ± :data:`BAND_SIGMA` σ)."""

    low: float
    high: float


class AlertBook:
    """The alerts of one rig, one per id, newest first; which kinds are active."""

    def __init__(self, capacity: int = MAX_ALERTS) -> None:
        self.capacity = capacity
        self.by_id: dict[str, Alert] = {}

    def add(self, alert: Alert) -> bool:
        """Keep ``alert``; False if an alert with its id is already there."""
        if alert.id in self.by_id:
            return False
        self.by_id[alert.id] = alert
        if len(self.by_id) > self.capacity:
            del self.by_id[min(self.by_id.values(), key=_alert_order).id]
        return True

    def newest_first(self) -> list[Alert]:
        return sorted(self.by_id.values(), key=_alert_order, reverse=True)

    def active(self) -> dict[str, Alert]:
        """For each kind, its latest alert if that one is not a clearing."""
        latest: dict[str, Alert] = {}
        for alert in sorted(self.by_id.values(), key=_alert_order):
            latest[alert.kind] = alert
        return {kind: a for kind, a in latest.items() if not a.cleared}

    def alarms(self) -> list[Alert]:
        """The active alerts of severity alarm, newest first (the banner)."""
        return sorted((a for a in self.active().values() if a.severity == "alarm"),
                      key=_alert_order, reverse=True)


def _alert_order(alert: Alert) -> tuple[int, int, str]:
    return alert.rev, alert.t_ns, alert.id


@dataclass
class Trace:
    """The fused torsional acceleration (m/s²) of the last revolutions."""

    revs: deque[tuple[int, FloatArray]] = field(
        default_factory=lambda: deque(maxlen=TRACE_REVS))

    @property
    def last_rev(self) -> int | None:
        return self.revs[-1][0] if self.revs else None


class RigView:
    """Everything one rig has said on the bus that is drawn or exported."""

    def __init__(self, rig: str, *, teeth: int, gravity_m_per_s2: float,
                 history_revs: int = HISTORY_REVS) -> None:
        self.rig = rig
        self.teeth = teeth
        self.gravity_m_per_s2 = gravity_m_per_s2
        self.assembler: AssemblerState | None = None
        self.trace = Trace()
        self.control = History(history_revs)  # err_<order> dB, cmd_<order> N
        self.orders: tuple[int, ...] = ()
        self.controller: ControllerState | None = None
        self.allocation = History(history_revs)  # peak_force_n, max_residual
        self.allocator: AllocatorState | None = None
        self.indicators = History(history_revs)  # Metrics.values
        self.metrics: Metrics | None = None
        self.tfd: dict[tuple[str, str], TfdFrame] = {}
        self.drive: ActuatorDrive | None = None
        self.alerts = AlertBook()
        self.history_conflict: str | None = None  # its history came from several answerers
        self.services: dict[str, set[int]] = {}
        self.received = 0

    # -- input ------------------------------------------------------------------------------
    def apply(self, msg: Message) -> None:
        """Take one decoded message of this rig into the view."""
        self.received += 1
        if isinstance(msg, SampleBlock):
            self._block(msg)
        elif isinstance(msg, ControllerState):
            self.controller = msg
            self.orders, err, w, v = controller_orders(msg)
            row = {f"err_{o}": float(db) for o, db in zip(self.orders, amplitude_db(err),
                                                           strict=True)}
            row.update({f"cmd_{o}": float(np.hypot(a, b))
                        for o, a, b in zip(self.orders, w, v, strict=True)})
            self.control.append(msg.rev, row)
        elif isinstance(msg, AllocatorState):
            self.allocator = msg
            self.allocation.append(msg.rev, {"peak_force_n": msg.peak_force_n,
                                             "max_residual": msg.max_residual})
        elif isinstance(msg, Metrics):
            self.metrics = msg
            self.indicators.append(msg.rev, msg.values)
        elif isinstance(msg, TfdFrame):
            self.tfd[msg.kernel, msg.signal] = msg
        elif isinstance(msg, ActuatorDrive):
            self.drive = msg
        elif isinstance(msg, Alert):
            self.alerts.add(msg)
        elif isinstance(msg, SensorInfo):
            self.teeth = msg.teeth
            self.gravity_m_per_s2 = msg.gravity_m_per_s2

    def alive(self, service: str, pid: int, present: bool) -> None:
        """A liveliness token of ``service`` (process ``pid``) appeared or went away."""
        pids = self.services.setdefault(service, set())
        if present:
            pids.add(pid)
        else:
            pids.discard(pid)

    def _block(self, block: SampleBlock) -> None:
        if self.assembler is None or self.assembler.samples_per_rev != block.samples_per_rev:
            self.assembler = AssemblerState(block.samples_per_rev)
            self.trace = Trace()
        for r in feed(self.assembler, block.first_index, block.angle_rad, block.samples):
            if self.trace.last_rev is not None and r.rev <= self.trace.last_rev:
                self.trace = Trace()  # the sensor node restarted
            spr = r.samples.shape[1]
            theta = r.angle_rad + 2 * np.pi * np.arange(spr) / spr
            torsional, _, _ = sensors.fuse(sensors.sensor_trig(theta), r.samples,
                                           self.gravity_m_per_s2)
            self.trace.revs.append((r.rev, torsional))

    # -- output -----------------------------------------------------------------------------
    @property
    def lost_revs(self) -> int:
        """Revolutions the sensor stream lost on the way here."""
        return 0 if self.assembler is None else self.assembler.dropped

    def consecutive(self) -> list[tuple[int, FloatArray]]:
        """The latest run of consecutive revolutions of the trace, oldest first."""
        revs = list(self.trace.revs)
        while len(revs) > 1 and revs[-1][0] - revs[0][0] != len(revs) - 1:
            revs.pop(0)
        return revs

    def trace_xy(self, max_points: int) -> tuple[int | None, FloatArray, FloatArray]:
        """``(first revolution, shaft angle in degrees since its start, m/s²)`` of the latest
        consecutive revolutions, min/max-decimated to ``max_points``."""
        revs = self.consecutive()
        if not revs:
            return None, np.zeros(0), np.zeros(0)
        first = revs[0][0]
        x = np.concatenate([(rev - first) * 360.0 + 360.0 * np.arange(len(y)) / len(y)
                            for rev, y in revs])
        y = np.concatenate([y for _, y in revs])
        return (first, *minmax_decimate(x, y, max_points))

    def spectrum(self, max_points: int) -> tuple[FloatArray, FloatArray]:
        """(shaft order, amplitude m/s²) of the latest consecutive revolutions of the trace
        (1/n-order resolution for n revolutions), peak-decimated to ``max_points``, orders ≥ 1;
        amplitudes floored :data:`SPECTRUM_RANGE` below the largest, for a log axis."""
        revs = self.consecutive()  # consecutive revolutions make one periodic record
        if not revs:
            return np.zeros(0), np.zeros(0)
        y = np.concatenate([y for _, y in revs])
        amp = 2.0 * np.abs(np.fft.rfft(y)) / len(y)
        orders = np.arange(len(amp)) / len(revs)
        keep = orders >= 1.0
        amp = amp[keep]
        floor = max(float(amp.max(initial=0.0)) * SPECTRUM_RANGE, 1e-300)
        return peak_decimate(orders[keep], np.maximum(amp, floor), max_points)

    def band(self, indicator: str) -> Band | None:
        """The indicator's band from its first :data:`BAND_REVS` values; None until it has them."""
        first = self.indicators.first_values(indicator, BAND_REVS)
        if len(first) < BAND_REVS:
            return None
        mean, std = float(np.mean(first)), float(np.std(first))
        return Band(mean - BAND_SIGMA * std, mean + BAND_SIGMA * std)

    def threshold(self, indicator: str) -> float | None:
        """The threshold the monitor judged ``indicator`` against, where an alert told it (the
        tooth-fault alerts' ``threshold_ratio`` for ``residual_ratio``)."""
        if indicator != "residual_ratio":
            return None
        for alert in self.alerts.newest_first():
            if alert.kind == "tooth_fault" and "threshold_ratio" in alert.evidence:
                return alert.evidence["threshold_ratio"]
        return None

    def fault_angle(self, kernel: str) -> float | None:
        """The located fault angle (deg) for a TFD image of ``kernel``: the latest
        tooth-fault alert's while it is active, else the metrics' located peak."""
        active = self.alerts.active().get("tooth_fault")
        if active is not None and active.angle_deg is not None:
            return active.angle_deg
        if self.metrics is None:
            return None
        return self.metrics.values.get("swt_angle_deg" if kernel == "swt"
                                       else "fault_angle_deg")

    def service_status(self) -> dict[str, bool]:
        """Every service seen (and the expected ones): whether a process of it is alive."""
        names = set(self.services) | set(SERVICES)
        if "daq" in self.services:
            names.discard("plant")  # a DAQ bridge stands in for the plant
        return {name: bool(self.services.get(name)) for name in sorted(names)}
