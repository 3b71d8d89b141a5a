"""The three on-gear actuators' geometry (report §3, fig. 3.1, eqs 3.1–3.3, 3.5, 3.7, 3.12).

Three tangential actuators sit at radius ``r`` (m), 120° apart; actuator i (i = 0, 1, 2) is at
angle ``Θ_i = Θ − 2πi/3`` where ``Θ`` is the shaft angle (rad, the report's ``ωt + θ0``). Its
force ``f_i`` (N) has fixed-frame components ``(f_i sin Θ_i, f_i cos Θ_i)`` and torque ``r f_i``
about the centre O. A force ``P0`` along the line of action (pressure angle ``φ``, rad, acting at
the pitch radius ``r0``, m) puts ``P0·R`` on O, with ``R = [sin φ, cos φ, r0 cos φ]`` (eq. 3.7).

This is the forward direction, what given actuator forces do to the gear (the plant's side,
:func:`equivalent_secondary_force`) and how well they balance a secondary force
(:func:`equilibrium_residuals`); the allocation that chooses the forces
(:func:`meshguard.common.control.allocation.actuator_forces`, eq. 3.8) builds on it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import FloatArray

ACTUATOR_OFFSETS = 2.0 * np.pi * np.arange(3) / 3.0
"""Angle (rad) by which actuator i lags the shaft angle: ``Θ_i = Θ − ACTUATOR_OFFSETS[i]``."""


def check_geometry(r: float, r0: float, phi: float) -> None:
    if not r > 0:
        raise ValueError(f"Parameter {r=} (actuator radius, m) is not > 0!")
    if not r0 > 0:
        raise ValueError(f"Parameter {r0=} (pitch radius, m) is not > 0!")
    if not 0 <= phi < math.pi / 2:
        raise ValueError(f"Parameter {phi=} (pressure angle, rad) is not in [0, π/2)!")


def actuator_angles(theta: FloatArray) -> FloatArray:
    """``Θ_i`` with the actuator index first: shape ``(3, *theta.shape)``."""
    return theta[np.newaxis, ...] - ACTUATOR_OFFSETS.reshape((3,) + (1,) * theta.ndim)


def _check_forces(forces: FloatArray) -> None:
    if forces.ndim < 1 or forces.shape[0] != 3:
        raise ValueError(f"forces must have shape (3, ...), one row per actuator; got "
                         f"{forces.shape}")


def line_of_action_vector(r0: float, phi: float) -> FloatArray:
    """The distance vector ``R = [sin φ, cos φ, r0 cos φ]`` of eq. 3.7.

    Parameters
    ----------
    r0 : float
        Pitch radius at which the mesh force acts, m.
    phi : float
        Pressure angle, rad.

    Returns
    -------
    ndarray, shape (3,)
        Force on O in x and y (dimensionless, per N of line-of-action force) and torque about O
        (m, i.e. N·m per N).
    """
    return np.array([math.sin(phi), math.cos(phi), r0 * math.cos(phi)])


def allocation_matrix(theta: ArrayLike, r: float) -> FloatArray:
    """The coefficient matrix ``A`` of eq. 3.5, vectorised over the shaft angle.

    Parameters
    ----------
    theta : array_like
        Shaft angle ``Θ``, rad, any shape.
    r : float
        Radius of the actuators, m.

    Returns
    -------
    ndarray, shape ``(*theta.shape, 3, 3)``
        Rows: x force, y force (per N of actuator force) and torque about O (m); column i is
        actuator i, so ``A @ F`` is the net (x force, y force, torque) of actuator forces ``F``.

    Examples
    --------
    >>> import numpy as np
    >>> allocation_matrix(0.0, 0.1).round(3)
    array([[ 0.   , -0.866,  0.866],
           [ 1.   , -0.5  , -0.5  ],
           [ 0.1  ,  0.1  ,  0.1  ]])
    """
    if not r > 0:
        raise ValueError(f"Parameter {r=} (actuator radius, m) is not > 0!")
    angles = np.moveaxis(actuator_angles(np.asarray(theta, dtype=np.float64)), 0, -1)
    a = np.empty((*angles.shape[:-1], 3, 3))
    a[..., 0, :] = np.sin(angles)
    a[..., 1, :] = np.cos(angles)
    a[..., 2, :] = r
    return a


def _net_load(forces: FloatArray, theta: FloatArray, r: float) -> FloatArray:
    """``A·F`` per sample: net (x force N, y force N, torque N·m) of the actuators, (3, ...)."""
    angles = actuator_angles(theta)
    return np.stack([np.sum(forces * np.sin(angles), axis=0),
                     np.sum(forces * np.cos(angles), axis=0),
                     r * np.sum(forces, axis=0)])


def equilibrium_residuals(forces: ArrayLike, delta_f: ArrayLike, theta: ArrayLike, *, r: float,
                          r0: float, phi: float) -> FloatArray:
    """Residuals of the equilibrium equations 3.1–3.3: ``A·F + ΔF·R`` per sample.

    Parameters
    ----------
    forces : array_like, shape (3, ...)
        Actuator forces, N.
    delta_f : array_like
        Secondary force ``ΔF`` the forces should cancel at O, N; broadcast to ``forces[0]``.
    theta : array_like
        Shaft angle, rad; broadcast to ``forces[0]``.
    r, r0 : float
        Actuator and pitch radius, m.
    phi : float
        Pressure angle, rad.

    Returns
    -------
    ndarray, shape (3, ...)
        Net x force (N), y force (N) and torque about O (N·m) left over; zero for forces from
        :func:`meshguard.common.control.allocation.actuator_forces`.
    """
    check_geometry(r, r0, phi)
    f = np.asarray(forces, dtype=np.float64)
    _check_forces(f)
    theta_b = np.broadcast_to(np.asarray(theta, dtype=np.float64), f.shape[1:])
    p0 = np.broadcast_to(np.asarray(delta_f, dtype=np.float64), f.shape[1:])
    rvec = line_of_action_vector(r0, phi).reshape((3,) + (1,) * theta_b.ndim)
    result: FloatArray = _net_load(f, theta_b, r) + p0[np.newaxis, ...] * rvec
    return result


def equivalent_secondary_force(forces: ArrayLike, theta: ArrayLike, *, r: float, r0: float,
                               phi: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """What the actuators do to the gear: the plant's inverse of
    :func:`meshguard.common.control.allocation.actuator_forces`.

    Parameters
    ----------
    forces : array_like, shape (3, ...)
        Actuator forces, N.
    theta : array_like
        Shaft angle of each sample, rad; broadcast to ``forces[0]``.
    r, r0 : float
        Actuator and pitch radius, m.
    phi : float
        Pressure angle, rad.

    Returns
    -------
    delta_f_eff : ndarray
        Equivalent secondary force along the line of action, N: ``−(torque row of A·F) /
        (r0 cos φ)`` (eqs 3.3, 3.4). Equals ``ΔF`` for ``forces = actuator_forces(ΔF, …)``.
    centre_fx, centre_fy : ndarray
        Net translational force of the actuators on the gear centre O, N: the x and y rows of
        ``A·F`` (eqs 3.1, 3.2). Correctly allocated forces give ``−ΔF·(sin φ, cos φ)``, which
        cancels the line-of-action fluctuation's force on O.
    """
    check_geometry(r, r0, phi)
    f = np.asarray(forces, dtype=np.float64)
    _check_forces(f)
    load = _net_load(f, np.broadcast_to(np.asarray(theta, dtype=np.float64), f.shape[1:]), r)
    return -load[2] / (r0 * math.cos(phi)), load[0], load[1]


def max_force_ratio(r: float, r0: float, phi: float) -> float:
    """Largest ``|f_i / P0|`` over the shaft angle for a constant ``P0`` (eq. 3.12).

    ``|f/P0|_max = (2 + (r0/r) cos φ) / 3``, independent of speed and the same for all three
    actuators (reached at ``Θ_i = φ``).

    Parameters
    ----------
    r, r0 : float
        Actuator and pitch radius, m.
    phi : float
        Pressure angle, rad.

    Returns
    -------
    float
        Peak actuator force per N of secondary force (dimensionless).

    Examples
    --------
    >>> import math
    >>> round(max_force_ratio(0.1, 0.15, math.radians(20)), 4)
    1.1365
    """
    check_geometry(r, r0, phi)
    return (2 + (r0 / r) * math.cos(phi)) / 3
