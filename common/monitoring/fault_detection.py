"""Tooth-fault evidence, location and alert hysteresis, as pure functions and small states.

A cracked tooth lowers the mesh stiffness over a short span of shaft angle; each revolution the
mesh then rings at its natural frequency from the span's edges (report §6.2, fig. 6.2b–d). We
look for that in the residual signal (mesh harmonics and shaft orders 0–3 removed,
``meshguard.common.dsp.gear_metrics.residual_mask``), whose instantaneous power along the
revolution comes from a
time-frequency distribution's time marginal (``meshguard.common.dsp.tfd``; for the pseudo-WVD it is
the lag-windowed local power).

Location. The power of a free ringing decays as ``exp(−2ζω_n t)``, so the power profile is
the excitation smeared by that one-sided exponential. :func:`ringing_compensated` undoes the
smear with the first-order inverse filter ``s[n] = e[n] − a·e[n−1]``, ``a = exp(−2ζω_n Δt)``,
which turns the two kicks of a crack's edges back into two peaks at the edges. The fault
spans the angles near the largest of ``s`` where ``s`` reaches half of it; its centre is the
located angle (:func:`locate`).

Detection. The residual's rms against a learned baseline (robust centre and spread over
healthy revolutions): a revolution is evidence of a fault when it exceeds the baseline by
``sigma`` spreads, by a fixed factor, and an absolute floor. :class:`Hysteresis` raises an
alert on the first revolution of evidence and clears it after ``clear_revs`` quiet
revolutions.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from meshguard.common.arrays import FloatArray

Change = Literal["raise", "clear"]  # an alert's transition
MAD_TO_STD = 1.4826  # 1/Φ⁻¹(3/4): the MAD of Gaussian scatter is 0.6745 standard deviations


def ringing_decay(damping_ratio: float, natural_rad_per_s: float, step_s: float) -> float:
    """``a = exp(−2ζω_n·Δt)``: the factor by which ringing power falls in one step."""
    return math.exp(-2.0 * damping_ratio * natural_rad_per_s * step_s)


def step_ringing_rms(step_n: float, *, mass_kg: float, damping_ratio: float,
                     natural_rad_per_s: float, revolution_s: float) -> float:
    """Rms over one revolution (m/s²) of the mesh ringing that a force step ``step_n`` (N)
    starts: ``x'' = (ΔF/m)·e^{−ζω_n t} cos ω_d t``, whose mean square over T is about
    ``(ΔF/m)² (1 − e^{−2ζω_n T}) / (4ζω_n T)`` (cos² averaged to ½): ``(ΔF/m)² / (4ζω_n T)``
    for a well-damped revolution, ``(ΔF/m)² / 2`` undamped."""
    decay = 2.0 * damping_ratio * natural_rad_per_s * revolution_s
    share = 0.5 if decay == 0 else -math.expm1(-decay) / (2.0 * decay)
    return step_n / mass_kg * math.sqrt(share)


def ringing_compensated(power: FloatArray, decay: float) -> FloatArray:
    """``s[n] = e[n] − a·e[n−1]`` over a periodic revolution (the inverse of the decay)."""
    return power - decay * np.roll(power, 1)


@dataclass(frozen=True)
class Location:
    angle_deg: float  # centre of the located span
    span_deg: tuple[float, float]  # [start, end], start may exceed end across 0°
    peak_to_background: float  # max of s over its median absolute value
    peak_index: int  # sample (or column) of the maximum of s


def locate(compensated: FloatArray, angles_deg: FloatArray, *, max_span_deg: float = 45.0
           ) -> Location:
    """The fault span: the angles within ``max_span_deg`` of the maximum of ``compensated``
    where it reaches half that maximum (a crack kicks the mesh at both of its edges), from
    the first to the last of them; its centre; and the peak over the median absolute value."""
    n = compensated.size
    step = 360.0 / n
    peak = int(np.argmax(compensated))
    reach = int(max_span_deg / step)
    offsets = np.arange(-reach, reach + 1)
    strong = offsets[compensated[(peak + offsets) % n] >= 0.5 * compensated[peak]]
    lo, hi = int(strong.min()), int(strong.max())
    start = float(angles_deg[(peak + lo) % n])
    width = (hi - lo) * step
    background = float(np.median(np.abs(compensated))) or float("inf")
    return Location((start + width / 2) % 360.0, (start, (start + width) % 360.0),
                    float(compensated[peak] / background), peak)


def tooth_index(angle_deg: float, teeth: int) -> int:
    """The tooth (0 … teeth−1) meshing at ``angle_deg``: tooth i spans [i, i+1)·360°/teeth."""
    return int(angle_deg // (360.0 / teeth)) % teeth


@dataclass(frozen=True)
class Baseline:
    """Typical residual rms of the healthy gear and its spread over the learning revolutions:
    their median and 1.4826·MAD (the median absolute deviation scaled to be the standard
    deviation for Gaussian scatter), robust to the odd start-up or control transient among
    them."""

    median_m_per_s2: float
    scaled_mad_m_per_s2: float
    revs: int

    def to_json(self) -> str:
        return json.dumps({"median_m_per_s2": self.median_m_per_s2,
                           "scaled_mad_m_per_s2": self.scaled_mad_m_per_s2,
                           "revs": self.revs})

    @staticmethod
    def from_json(text: str) -> Baseline:
        """Parse :meth:`to_json`'s output (or the older ``residual_rms_m_per_s2`` /
        ``spread_m_per_s2`` keys); ValueError naming what is wrong."""
        try:
            data = json.loads(text)
            median = data.get("median_m_per_s2", data.get("residual_rms_m_per_s2"))
            scale = data.get("scaled_mad_m_per_s2", data.get("spread_m_per_s2"))
            baseline = Baseline(float(median), float(scale), int(data["revs"]))
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"not a baseline (median_m_per_s2, scaled_mad_m_per_s2, "
                             f"revs): {exc}") from None
        if not (math.isfinite(baseline.median_m_per_s2)
                and math.isfinite(baseline.scaled_mad_m_per_s2)
                and baseline.median_m_per_s2 >= 0 and baseline.scaled_mad_m_per_s2 >= 0
                and baseline.revs >= 1):
            raise ValueError(f"baseline values out of range: {baseline}")
        return baseline

    def exceeds(self, value: float, *, sigma: float, factor: float, floor: float,
                known_rms: float = 0.0) -> bool:
        """Evidence: above ``expected + sigma·scaled_mad``, above ``factor·expected`` and
        above ``floor``, where ``expected`` adds a known vibration (rms, e.g. a control
        transient's ringing) in quadrature to the median."""
        expected = math.hypot(self.median_m_per_s2, known_rms)
        return (value > expected + sigma * self.scaled_mad_m_per_s2
                and value > factor * expected and value > floor)


@dataclass(frozen=True)
class BaselineLearner:
    """The values seen so far (explicit state)."""

    values: tuple[float, ...] = ()

    @property
    def n(self) -> int:
        return len(self.values)

    def add(self, value: float) -> BaselineLearner:
        return BaselineLearner((*self.values, value))

    def baseline(self) -> Baseline:
        v = np.asarray(self.values)
        median = float(np.median(v))
        return Baseline(median, MAD_TO_STD * float(np.median(np.abs(v - median))), v.size)


@dataclass(frozen=True)
class Hysteresis:
    """Raise on the first revolution of evidence; clear after ``clear_revs`` without."""

    clear_revs: int
    active: bool = False
    quiet: int = 0

    def update(self, evidence: bool) -> tuple[Hysteresis, Change | None]:
        """New state and the transition: ``"raise"``, ``"clear"`` or None."""
        if evidence:
            return replace(self, active=True, quiet=0), (None if self.active else "raise")
        if not self.active:
            return self, None
        quiet = self.quiet + 1
        if quiet >= self.clear_revs:
            return replace(self, active=False, quiet=0), "clear"
        return replace(self, quiet=quiet), None
