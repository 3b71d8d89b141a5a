"""Three tangential accelerometers on the gear, 120° apart, and their fusion (report §1, §4).

Sensor i (i = 0, 1, 2) sits at angle Θ_i = θ − 2πi/3, the same geometry as the actuators of
eqs 3.1–3.3: its sensitive (tangential) axis points along ``t_i = (sin Θ_i, cos Θ_i)`` in the
fixed x–y frame. Its reading (m/s²) is

    a_i = a_t + a_c · t_i + g cos Θ_i + noise,

with ``a_t`` the tangential acceleration of the gear's rotation at the sensor radius, ``a_c``
the translational acceleration of the gear centre, and the last term the rotating gravity seen
by an accelerometer (specific force; y points up). Because Σ sin Θ_i = Σ cos Θ_i = 0 and
Σ sin² Θ_i = Σ cos² Θ_i = 3/2, the three readings invert in closed form (:func:`fuse`).

In the one-degree-of-freedom mesh model the gear's angular acceleration is attributed to the
relative mesh motion along the line of action, ``φ'' = x''/(r0 cos φ)``, so the torsional part
at sensor radius r_s is ``a_t = (r_s / (r0 cos φ)) · x''`` (:func:`torsional_gain`).
"""

from __future__ import annotations

import math

import numpy as np

from meshguard.common.arrays import FloatArray

OFFSETS = 2 * np.pi * np.arange(3) / 3


def sensor_trig(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(sin Θ_i, cos Θ_i) for each sample, each of shape (3, n): the sensors' tangent axes."""
    angles = np.asarray(theta)[None, :] - OFFSETS[:, None]
    return np.sin(angles), np.cos(angles)


def torsional_gain(sensor_radius_m: float, pitch_radius_m: float,
                   pressure_angle_deg: float) -> float:
    """Tangential acceleration at the sensors per unit mesh acceleration x'' (dimensionless)."""
    return sensor_radius_m / (pitch_radius_m * math.cos(math.radians(pressure_angle_deg)))


def readings(trig: tuple[FloatArray, FloatArray], torsional: FloatArray, centre_x: FloatArray,
             centre_y: FloatArray, gravity_m_per_s2: float) -> FloatArray:
    """Noise-free readings (3, n) of the three sensors, m/s²; ``trig`` from :func:`sensor_trig`."""
    sin, cos = trig
    return torsional + centre_x * sin + (centre_y + gravity_m_per_s2) * cos


def fuse(trig: tuple[FloatArray, FloatArray], sensors: FloatArray, gravity_m_per_s2: float
         ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Recover (a_t, a_cx, a_cy), each (n,) m/s², from the readings (3, n): the exact inverse of
    :func:`readings` (gravity removed)."""
    sin, cos = trig
    torsional = sensors.mean(axis=0)
    centre_x = (2.0 / 3.0) * np.sum(sensors * sin, axis=0)
    centre_y = (2.0 / 3.0) * np.sum(sensors * cos, axis=0) - gravity_m_per_s2
    return torsional, centre_x, centre_y


def mesh_acceleration(samples: FloatArray, *, sensor_radius_m: float, pitch_radius_m: float,
                      pressure_angle_deg: float) -> FloatArray:
    """The mesh acceleration x'' (m/s², shape (n,)) from the three readings ``samples``
    (3, n) m/s²: the torsional part of :func:`fuse` — their mean, in which the centre motion
    and gravity cancel at every shaft angle — divided by :func:`torsional_gain`."""
    mesh: FloatArray = samples.mean(axis=0) / torsional_gain(sensor_radius_m, pitch_radius_m,
                                                             pressure_angle_deg)
    return mesh
