"""The plain step-by-step RK4 of eq. 2.10 that :mod:`meshguard.common.model.rk4`'s block operators
must reproduce.

A reference for tests and benches only: nothing that runs in a service imports it (an
import-linter contract in ``pyproject.toml`` checks that).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from meshguard.common.model.rk4 import FloatArray, MeshParameters


def rk4_reference(p: MeshParameters, stiffness: Callable[[FloatArray], FloatArray],
                  force: Callable[[float, int], float], s0: FloatArray, n_samples: int
                  ) -> FloatArray:
    """Plain step-by-step RK4 (slow; for tests): states at every sample, shape (n+1, 2).

    ``force(t, n)`` is the total right-hand side F + ΔF (N) at time t (s) during sample n
    (a held force ignores t, a continuous one ignores n).
    """
    h = p.sample_period_s / p.substeps
    m, c = p.mass_kg, p.damping_n_s_per_m

    def rhs(t: float, s: FloatArray, n: int) -> FloatArray:
        theta = np.array([p.initial_angle_rad + p.shaft_rad_per_s * t])
        k = float(stiffness(theta)[0])
        return np.array([s[1], (force(t, n) - c * s[1] - k * s[0]) / m])

    out = np.zeros((n_samples + 1, 2))
    s = np.asarray(s0, dtype=np.float64).copy()
    out[0] = s
    for n in range(n_samples):
        for j in range(p.substeps):
            t = (n * p.substeps + j) * h
            k1 = rhs(t, s, n)
            k2 = rhs(t + h / 2, s + h / 2 * k1, n)
            k3 = rhs(t + h / 2, s + h / 2 * k2, n)
            k4 = rhs(t + h, s + h * k3, n)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[n + 1] = s
    return out
