"""Periodic mesh-stiffness functions k(θ) (N/m) of the shaft angle θ (rad).

The report's shapes (Chen & Brennan §6): healthy ``k0(1 + α cos Nθ)`` (§6.1, eq. 2.12),
two mesh harmonics (§6.4), one cracked tooth (§6.2), the Dalpiaz–Meneghetti function (§6.3),
and a tabulated k(θ) read from a file. All are periodic in one shaft revolution, which the
integrator relies on (:mod:`meshguard.common.model.rk4`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from meshguard.common.arrays import FloatArray

Stiffness = Callable[[FloatArray], FloatArray]
Scenario = Literal["healthy", "two-harmonic", "cracked", "dalpiaz", "table"]
SCENARIOS: tuple[Scenario, ...] = ("healthy", "two-harmonic", "cracked", "dalpiaz", "table")


def healthy(k0: float, alpha: float, teeth: int) -> Stiffness:
    """``k0 (1 + α cos Nθ)`` (eq. 2.12, fig. 6.1a)."""
    return lambda theta: k0 * (1.0 + alpha * np.cos(teeth * theta))


def two_harmonic(k0: float, alpha1: float, alpha2: float, teeth: int) -> Stiffness:
    """``k0 (1 + α1 cos Nθ + α2 cos 2Nθ)`` (§6.4, fig. 6.4a)."""
    return lambda theta: k0 * (
        1.0 + alpha1 * np.cos(teeth * theta) + alpha2 * np.cos(2 * teeth * theta)
    )


def crack_window(theta: FloatArray, start_deg: float, end_deg: float, profile: str) -> FloatArray:
    """Fraction (0…1) of the crack's stiffness loss at shaft angle θ.

    ``step``: 1 inside ``[start, end)``; ``smooth``: a Hann bump over the same span, peaking
    at its centre, with a continuous first derivative.
    """
    span = math.radians(end_deg - start_deg)
    phase = np.mod(theta - math.radians(start_deg), 2 * np.pi)
    inside = phase < span
    if profile == "step":
        return inside.astype(np.float64)
    return np.where(inside, 0.5 * (1.0 - np.cos(2 * np.pi * phase / span)), 0.0)


def cracked(base: Stiffness, depth: float, start_deg: float, end_deg: float,
            profile: str) -> Stiffness:
    """``base(θ)·(1 − depth·w(θ))``: one tooth loses ``depth`` of its stiffness (§6.2)."""
    return lambda theta: base(theta) * (
        1.0 - depth * crack_window(theta, start_deg, end_deg, profile)
    )


def dalpiaz_meneghetti(k0: float, teeth: int, double_fraction: float,
                       double_amplitude: float, single_amplitude: float) -> Stiffness:
    """Two half-sinusoids of different height and duration on a constant (§6.3, fig. 6.3a).

    In each mesh period the first ``double_fraction`` carries a half-sine of height
    ``double_amplitude·k0`` (two tooth pairs in contact), the rest one of height
    ``single_amplitude·k0``; the constant makes the mean exactly ``k0``. The first derivative
    jumps where the half-sines meet, which is what excites the natural frequency.
    """
    d, a1, a2 = double_fraction, double_amplitude, single_amplitude
    base = k0 * (1.0 - (2.0 / np.pi) * (a1 * d + a2 * (1.0 - d)))

    def k(theta: FloatArray) -> FloatArray:
        p = np.mod(teeth * theta / (2 * np.pi), 1.0)
        first = a1 * np.sin(np.pi * p / d)
        second = a2 * np.sin(np.pi * (p - d) / (1.0 - d))
        return base + k0 * np.where(p < d, first, second)

    return k


def tabulated(path: str | Path) -> Stiffness:
    """k(θ) from a two-column text file ``θ_deg  k_n_per_m``, linearly interpolated, periodic.

    Raises ValueError if the file is unreadable, has fewer than two rows, angles
    outside [0, 360) or not increasing, or a non-positive stiffness.
    """
    try:
        table = np.loadtxt(path, ndmin=2, comments="#")
    except (OSError, ValueError) as exc:
        raise ValueError(f"stiffness table {str(path)!r}: {exc}") from exc
    if table.shape[1] != 2 or table.shape[0] < 2:
        raise ValueError(f"stiffness table {str(path)!r}: need ≥ 2 rows of 2 columns")
    deg, k = table[:, 0], table[:, 1]
    if np.any(np.diff(deg) <= 0) or deg[0] < 0 or deg[-1] >= 360:
        raise ValueError(f"stiffness table {str(path)!r}: angles must increase in [0, 360)")
    if not np.all(np.isfinite(k)) or np.any(k <= 0):
        raise ValueError(f"stiffness table {str(path)!r}: stiffness must be finite and > 0")
    return lambda theta: np.interp(np.degrees(theta) % 360.0, deg, k, period=360.0)


def for_scenario(scenario: Scenario, *, k0_n_per_m: float, alpha: float, teeth: int,
                 alpha2: float = 0.05, crack_depth: float = 0.1,
                 crack_start_deg: float = 180.0, crack_end_deg: float = 200.0,
                 crack_profile: str = "step", dm_double_fraction: float = 0.4,
                 dm_double_amplitude: float = 0.3, dm_single_amplitude: float = 0.1,
                 table_file: str | Path = "") -> Stiffness:
    """The stiffness function that ``scenario`` names: ``healthy`` (eq. 2.12, with k0, α and
    N), ``two-harmonic`` (α2), ``cracked`` (the healthy one with ``crack_depth`` lost over
    ``crack_start_deg``–``crack_end_deg``, ``crack_profile`` step or smooth), ``dalpiaz``
    (the ``dm_*`` shape) or ``table`` (``table_file``). The defaults are the report's."""
    if scenario == "healthy":
        return healthy(k0_n_per_m, alpha, teeth)
    if scenario == "two-harmonic":
        return two_harmonic(k0_n_per_m, alpha, alpha2, teeth)
    if scenario == "cracked":
        return cracked(healthy(k0_n_per_m, alpha, teeth), crack_depth, crack_start_deg,
                       crack_end_deg, crack_profile)
    if scenario == "dalpiaz":
        return dalpiaz_meneghetti(k0_n_per_m, teeth, dm_double_fraction, dm_double_amplitude,
                                  dm_single_amplitude)
    if scenario == "table":
        return tabulated(table_file)
    raise ValueError(f"unknown scenario {scenario!r}: one of {SCENARIOS}")


def mesh_harmonic_part(k: Stiffness, teeth: int, samples_per_rev: int
                       ) -> tuple[float, FloatArray, FloatArray]:
    """Mean and mesh-harmonic Fourier coefficients of one revolution of k(θ).

    Returns ``(k_mean, cos_coeffs, sin_coeffs)`` for orders ``teeth·p``, p = 1, 2, … below the
    Nyquist order, from ``samples_per_rev`` samples: ``k ≈ k_mean + Σ a_p cos(pNθ) + b_p sin(pNθ)``
    restricted to the mesh harmonics.
    """
    theta = 2 * np.pi * np.arange(samples_per_rev) / samples_per_rev
    spectrum = np.fft.rfft(k(theta)) / samples_per_rev
    orders = np.arange(teeth, (samples_per_rev + 1) // 2, teeth)
    return float(spectrum[0].real), 2 * spectrum[orders].real, -2 * spectrum[orders].imag
