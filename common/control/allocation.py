"""Secondary force → forces of the three on-gear actuators, and back (report §3, eqs 3.1–3.12).

Geometry (report fig. 3.1). Three tangential actuators sit at radius ``r`` (m), 120° apart;
actuator i (i = 0, 1, 2) is at angle ``Θ_i = Θ − 2πi/3`` where ``Θ`` is the shaft angle (rad,
the report's ``ωt + θ0``). Its force ``f_i`` (N) has fixed-frame components
``(f_i sin Θ_i, f_i cos Θ_i)`` and torque ``r f_i`` about the centre O. A force ``P0`` along the
line of action (pressure angle ``φ``, rad, acting at the pitch radius ``r0``, m) puts
``P0·R`` on O, with ``R = [sin φ, cos φ, r0 cos φ]`` (eq. 3.7).

Allocation (eq. 3.8 with ``P0 = ΔF``): for a commanded secondary force ``ΔF`` the actuators give
``F = −ΔF·A⁻¹R``, so that ``A·F = −ΔF·R`` (eqs 3.1–3.4): they cancel at O the force and torque of
a line-of-action fluctuation ``ΔF``. The geometry itself (``A``, ``R``, the residuals and the
plant's inverse) is :mod:`meshguard.common.model.actuators`.

Waveforms over a revolution are harmonic series in shaft order n with complex coefficients
``C_n = w_n − j v_n``: ``ΔF(θ) = Σ_n [w_n cos nθ + v_n sin nθ] = Re Σ_n C_n e^{jnθ}`` (eq. 4.4).

:func:`apply_limits` and :func:`ramp_to_zero` are the drive's amplitude/slew limits and the
watchdog's safe state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import FloatArray, IntArray
from meshguard.common.model.actuators import actuator_angles, check_geometry


def actuator_forces(delta_f: ArrayLike, theta: ArrayLike, *, r: float, r0: float,
                    phi: float) -> FloatArray:
    """Actuator forces that realise the secondary force ``ΔF``: ``F = −ΔF·A⁻¹R`` (eq. 3.8).

    Evaluated in closed form, eq. 3.9 ``f = −P0/(3r)·{2r sin φ sin Θ_i + 2r cos φ cos Θ_i +
    r0 cos φ}`` at each actuator's angle ``Θ_i`` (eqs 3.10 and 3.11 are eq. 3.9 at ``Θ − 2π/3``
    and ``Θ − 4π/3``), with ``P0 = ΔF``; no linear solve per sample.

    Parameters
    ----------
    delta_f : array_like
        Commanded secondary force ``ΔF`` along the line of action, N.
    theta : array_like
        Shaft angle ``Θ`` of each sample, rad; broadcast against ``delta_f``.
    r : float
        Actuator radius, m.
    r0 : float
        Pitch radius, m.
    phi : float
        Pressure angle, rad.

    Returns
    -------
    ndarray, shape ``(3, *broadcast shape)``
        Tangential force of actuators 0, 1, 2, N.

    Examples
    --------
    >>> import math
    >>> f = actuator_forces(100.0, 0.0, r=0.1, r0=0.15, phi=math.radians(20))
    >>> f.round(2)
    array([-109.63,    4.08,  -35.41])
    """
    check_geometry(r, r0, phi)
    p0, theta_b = np.broadcast_arrays(np.asarray(delta_f, dtype=np.float64),
                                      np.asarray(theta, dtype=np.float64))
    angles = actuator_angles(theta_b)
    bracket = (2 * r * math.sin(phi) * np.sin(angles) + 2 * r * math.cos(phi) * np.cos(angles)
               + r0 * math.cos(phi))
    result: FloatArray = -p0 / (3 * r) * bracket
    return result


def harmonic_waveform(coeffs: ArrayLike, orders: ArrayLike, theta: ArrayLike) -> FloatArray:
    """A secondary force waveform from its harmonic coefficients (eq. 4.4, several orders).

    Parameters
    ----------
    coeffs : array_like of complex, shape (n_orders,)
        ``C_n = w_n − j v_n``, N, where ``w_n`` and ``v_n`` are the in-phase and quadrature
        amplitudes of eq. 4.4.
    orders : array_like of int, shape (n_orders,)
        Shaft orders n.
    theta : array_like
        Shaft angle, rad, any shape.

    Returns
    -------
    ndarray, shape of ``theta``
        ``ΔF(θ) = Σ_n [w_n cos nθ + v_n sin nθ] = Re Σ_n C_n e^{jnθ}``, N.

    Examples
    --------
    >>> import numpy as np
    >>> harmonic_waveform([3 - 4j], [2], np.array([0.0, np.pi / 4, np.pi / 2])).round(12)
    array([ 3.,  4., -3.])
    """
    c = np.asarray(coeffs, dtype=np.complex128)
    n = np.asarray(orders, dtype=np.float64)
    if c.ndim != 1 or c.shape != n.shape:
        raise ValueError(f"coeffs (complex C_n = w_n - j v_n) must have the shape of orders "
                         f"(n_orders,); got coeffs {c.shape}, orders {n.shape}")
    phase = np.multiply.outer(np.asarray(theta, dtype=np.float64), n)
    result: FloatArray = np.cos(phase) @ c.real - np.sin(phase) @ c.imag
    return result


@dataclass(frozen=True)
class LimitInfo:
    """What :func:`apply_limits` changed, per actuator."""

    amplitude_clipped: IntArray
    """(3,) samples clipped to ±max force."""
    slew_limited: IntArray
    """(3,) samples moved by the slew-rate limit."""
    peak_demand_n: float
    """Largest ``|force|`` asked for, N."""


def _slew_limit(target: list[float], start: float, step: float) -> list[float]:
    """Follow ``target`` from ``start``, moving at most ``step`` per sample."""
    out = []
    y = start
    for t in target:
        y = min(max(t, y - step), y + step)
        out.append(y)
    return out


def apply_limits(forces: ArrayLike, *, max_force_n: float, max_slew_n_per_s: float, fs: float,
                 previous_last: ArrayLike) -> tuple[FloatArray, bool, LimitInfo]:
    """Clip a revolution's actuator drive to the actuators' force and slew-rate limits.

    Each sample is clipped to ``±max_force_n``, then the sample-to-sample change is limited to
    ``max_slew_n_per_s / fs``, starting from ``previous_last`` (the last sample of the previous
    drive) so consecutive revolutions join. With ``|previous_last| <= max_force_n`` the output
    meets both limits everywhere; otherwise the amplitude limit wins on the first samples.

    Parameters
    ----------
    forces : array_like, shape (3, n)
        Demanded actuator forces, N.
    max_force_n : float
        Per-actuator force limit, N (>= 0).
    max_slew_n_per_s : float
        Per-actuator slew-rate limit, N/s (>= 0).
    fs : float
        Sample rate of the drive, Hz.
    previous_last : array_like, shape (3,)
        Drive sample that precedes ``forces[:, 0]``, N.

    Returns
    -------
    limited : ndarray, shape (3, n)
        The drive actually applied, N.
    clipped : bool
        True if any sample was changed.
    info : LimitInfo
        Counts of changed samples and the peak demand.
    """
    f = np.asarray(forces, dtype=np.float64)
    prev = np.asarray(previous_last, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] != 3:
        raise ValueError(f"forces must have shape (3, n); got {f.shape}")
    if prev.shape != (3,):
        raise ValueError(f"previous_last must have shape (3,); got {prev.shape}")
    if not max_force_n >= 0:
        raise ValueError(f"Parameter {max_force_n=} is not >= 0!")
    if not max_slew_n_per_s >= 0:
        raise ValueError(f"Parameter {max_slew_n_per_s=} is not >= 0!")
    if not fs > 0:
        raise ValueError(f"Parameter {fs=} is not > 0!")
    target = np.clip(f, -max_force_n, max_force_n)
    step = max_slew_n_per_s / fs
    if np.all(np.abs(np.diff(target, axis=1, prepend=prev[:, np.newaxis])) <= step):
        slewed = target
    else:
        slewed = np.array([_slew_limit(row, start, step)
                           for row, start in zip(target.tolist(), prev.tolist(), strict=True)])
    info = LimitInfo(
        amplitude_clipped=np.count_nonzero(target != f, axis=1).astype(np.int64),
        slew_limited=np.count_nonzero(slewed != target, axis=1).astype(np.int64),
        peak_demand_n=float(np.max(np.abs(f), initial=0.0)),
    )
    limited = np.clip(slewed, -max_force_n, max_force_n)
    clipped = bool(info.amplitude_clipped.any() or info.slew_limited.any())
    return limited, clipped, info


def ramp_to_zero(forces: ArrayLike) -> FloatArray:
    """Fade a revolution's drive linearly from full to zero (the watchdog's safe state).

    Parameters
    ----------
    forces : array_like, shape (3, n), n >= 2
        Actuator drive, N.

    Returns
    -------
    ndarray, shape (3, n)
        ``forces`` times a ramp from 1 at the first sample to exactly 0 at the last, N.
    """
    f = np.asarray(forces, dtype=np.float64)
    if f.ndim != 2 or f.shape[0] != 3 or f.shape[1] < 2:
        raise ValueError(f"forces must have shape (3, n) with n >= 2; got {f.shape}")
    result: FloatArray = f * np.linspace(1.0, 0.0, f.shape[1])
    return result
