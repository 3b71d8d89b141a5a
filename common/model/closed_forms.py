"""Closed forms of the report's section 2 and appendix A, in SI units.

The dimensionless model (eq. 2.11) uses ξ = x/E, τ = ω_n t, f = F/(k0 E), Λ = Ω/ω_n with
ω_n = √(k0/m). We take E = 1 m, so ξ is x in metres and Δf = ΔF/k0.
"""

from __future__ import annotations

import math

import numpy as np

from meshguard.common.arrays import FloatArray


def compliance_coefficients(alpha: float, n_max: int) -> FloatArray:
    """Fourier coefficients a_0 … a_{n_max} of ``1/(1 + α cos Nθ)`` (eqs 2.17–2.18).

    ``a_0 = 1/√(1−α²)``, ``a_n = 2/√(1−α²)·((√(1−α²) − 1)/α)^n``. For α = 0 the series is 1.
    """
    if not 0.0 <= alpha < 1.0:
        raise ValueError(f"Parameter {alpha=} is not in [0, 1)!")
    out: FloatArray = np.zeros(n_max + 1)
    if alpha == 0.0:
        out[0] = 1.0
        return out
    root = math.sqrt(1.0 - alpha**2)
    ratio = (root - 1.0) / alpha
    out[:] = 2.0 / root * ratio ** np.arange(n_max + 1)
    out[0] = 1.0 / root
    return out


def harmonic_coefficients(alpha: float, f: float, delta_f: float, n_max: int) -> FloatArray:
    """C_0 … C_{n_max} of eq. 2.21: ``C_n = a_n f + (a_{n−1} + a_{n+1})/2 · Δf``.

    (C_0 = a_0 f + a_1/2 Δf, C_1 = a_1 f + (a_0 + a_2/2) Δf: the n = 0 term of the product
    Δf cos Nθ · Σ a_n cos nNθ lands wholly on the first harmonic.)
    """
    a = compliance_coefficients(alpha, n_max + 1)
    c = a[: n_max + 1] * f
    c[0] += a[1] / 2 * delta_f
    c[1:] += (a[:-2] / 2 + a[2:] / 2) * delta_f
    if n_max >= 1:
        c[1] += a[0] / 2 * delta_f
    return c


def force_ratio(alpha: float) -> float:
    """Δf/f that zeroes C_1 (eq. 2.22): ``−2a_1/(2a_0 + a_2)``, which equals α exactly.

    Sign, checked numerically in ``tests/test_closed_forms.py``: the secondary force
    ``ΔF = +α F cos Nθ``, in phase with the stiffness ripple ``α k0 cos Nθ``, cancels the mesh
    vibration (it is the force that keeps ``x = F/k0`` an exact solution of eq. 2.10); the
    opposite phase ``−α F cos Nθ`` roughly doubles the first-harmonic amplitude.
    """
    a = compliance_coefficients(alpha, 2)
    return float(-2.0 * a[1] / (2.0 * a[0] + a[2]))


def lti_steady_state(t: FloatArray, *, mass_kg: float, damping_ratio: float, k0_n_per_m: float,
                     alpha: float, teeth: int, shaft_rad_per_s: float, load_n: float,
                     delta_f_n: float = 0.0, n_max: int = 8) -> tuple[FloatArray, FloatArray]:
    """Steady-state displacement x (m) and acceleration x'' (m/s²) of the LTI model (eq. 2.20a).

    Eqs 2.19–2.21 / A.12 with Δ_s = 0 and a secondary force ``ΔF = delta_f_n·cos Nθ``:
    ``ξ_ss = Σ C_n Re{e^{j nNΛτ} / (1 − (nNΛ)² + j 2ζ nNΛ)}``, summed to ``n_max``.
    """
    wn = math.sqrt(k0_n_per_m / mass_kg)
    lam = shaft_rad_per_s / wn
    tau = wn * np.asarray(t, dtype=np.float64)
    c = harmonic_coefficients(alpha, load_n / k0_n_per_m, delta_f_n / k0_n_per_m, n_max)
    x = np.zeros_like(tau)
    acc = np.zeros_like(tau)
    for n, cn in enumerate(c):
        r = n * teeth * lam
        phasor = cn / (1.0 - r**2 + 2j * damping_ratio * r) * np.exp(1j * r * tau)
        x += phasor.real
        acc += (-(r**2) * wn**2 * phasor).real
    return x, acc
