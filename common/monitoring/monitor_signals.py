"""The signals the monitor analyses in one sensor stream, and their condition indicators.

A sensor stream's rows are described by its
:class:`~meshguard.common.wire.sensor_layout.SensorLayout`. The
monitor analyses *signals*, each one revolution-synchronous 1-D series:

* ``fused`` (:data:`FUSED`): the report's torsional mesh acceleration (§3,
  :func:`meshguard.common.model.sensors.mesh_acceleration`, m/s²), when the layout has the three
  tangential sensors 120° apart (:meth:`SensorLayout.fusion_rows`);
* a channel by its ``sensor_info`` name: that row as it is (its own unit).

``monitor.channels`` names them (``fused`` and/or channel names); empty means ``fused`` when
the stream has it, else every channel. The *primary* signal -- the one the tooth-fault
detector and the TFD images run on -- is ``fused`` when it is analysed, else the first one
named.

:func:`meshguard.common.monitoring.indicator_baseline.signal_indicators` computes every signal's
condition indicators on the time-synchronous average (TSA) of its last ``K`` revolutions;
:func:`metric_values` names
them for ``monitor/metrics``: ``<indicator>@<signal>`` for every signal, and the primary's
under the plain indicator names too (what a one-signal dashboard draws). :func:`audible`
keeps the signals loud enough for their indicators to be judged.

Pure: no bus, no clock.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.model.sensors import mesh_acceleration
from meshguard.common.monitoring.indicator_baseline import Baseline
from meshguard.common.wire.sensor_layout import LayoutError, SensorLayout

FUSED = "fused"
SEPARATOR = "@"  # metric name = indicator SEPARATOR signal


@dataclass(frozen=True)
class FusionGeometry:
    """Where the three tangential sensors sit (m) and the mesh's pressure angle (degrees)."""

    sensor_radius_m: float
    pitch_radius_m: float
    pressure_angle_deg: float


@dataclass(frozen=True)
class SignalPlan:
    """The analysed signals of one stream, the primary first.

    ``rows[i]`` are the sample-block rows of signal ``names[i]``: three for ``fused`` (in the
    order :func:`mesh_acceleration` takes them), one for a channel.
    """

    names: tuple[str, ...]
    rows: tuple[tuple[int, ...], ...]

    @property
    def primary(self) -> str:
        return self.names[0]

    def extract(self, samples: FloatArray, geometry: FusionGeometry) -> FloatArray:
        """One revolution of every signal: ``(signals, spr)`` from a block's ``(C, spr)``."""
        out = np.empty((len(self.names), samples.shape[1]))
        for i, (name, rows) in enumerate(zip(self.names, self.rows, strict=True)):
            if name == FUSED:
                out[i] = mesh_acceleration(
                    samples[list(rows)], sensor_radius_m=geometry.sensor_radius_m,
                    pitch_radius_m=geometry.pitch_radius_m,
                    pressure_angle_deg=geometry.pressure_angle_deg)
            else:
                out[i] = samples[rows[0]]
        return out


def plan_signals(layout: SensorLayout, configured: Sequence[str] = ()) -> SignalPlan:
    """The signals to analyse in ``layout`` (module docstring); :class:`LayoutError` for a
    name the stream does not have (``fused`` without the three tangential sensors)."""
    fusion = layout.fusion_rows()
    if FUSED in layout.names:
        raise LayoutError(f"a channel is named {FUSED!r}, the monitor's name for the fused "
                          "torsional signal: rename it in the sensor node")
    names = list(configured) or ([FUSED] if fusion is not None else list(layout.names))
    if FUSED in names:
        if fusion is None:
            raise LayoutError(f"{FUSED!r} (monitor.channels) needs three gear_tangential "
                              "sensors 120° apart; the stream has "
                              + ", ".join(f"{n} ({m})" for n, m in
                                          zip(layout.names, layout.mountings, strict=True)))
        names.remove(FUSED)
        names.insert(0, FUSED)
    rows = tuple(fusion if name == FUSED and fusion is not None else (layout.row(name),)
                 for name in names)
    return SignalPlan(tuple(names), rows)


def audible(indicators: Mapping[str, Mapping[str, float]], baseline: Baseline, *,
            floor: float) -> dict[str, Mapping[str, float]]:
    """The signals whose indicators mean something: TSA ``rms`` at least ``floor`` (the
    signal's unit) now and in ``baseline``'s median. The shape of a signal at round-off
    level -- a noise-free simulation under perfect control -- is no condition of anything,
    and a baseline learned on one is no baseline."""
    def loud(signal: str, values: Mapping[str, float]) -> bool:
        learned = baseline.indicators.get(signal, {}).get("rms")
        return (values.get("rms", 0.0) >= floor
                and (learned is None or learned.median >= floor))
    return {signal: values for signal, values in indicators.items() if loud(signal, values)}


def metric_values(indicators: Mapping[str, Mapping[str, float]], primary: str
                  ) -> dict[str, float]:
    """``monitor/metrics`` names: ``<indicator>@<signal>`` for every signal, plus the primary
    signal's under the plain indicator names."""
    out = {f"{name}{SEPARATOR}{signal}": value for signal, values in indicators.items()
           for name, value in values.items()}
    out.update(indicators.get(primary, {}))
    return out
