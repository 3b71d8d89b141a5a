"""Fourth-order Runge–Kutta for the mesh equation ``m x'' + c x' + k(θ) x = F + ΔF`` (eq. 2.10).

The equation is linear in the state ``s = (x, x')`` with coefficients periodic in one shaft
revolution, so one RK4 step is an affine map ``s ← M s + e`` whose matrix ``M`` depends only on
where in the revolution the step lies, and whose offset ``e`` is linear in the force. We build
those maps once per revolution phase (``samples_per_rev × substeps`` RK4 steps) and compose
the ``substeps`` steps of each output sample into ``s[n+1] = A[n] s[n] + d[n]``, where ``d[n]``
is linear in the force at the sample's RK4 nodes. A block of ``B`` samples then folds into one
linear operator ``S = Φ s0 + L d``, ``S[j]`` the state at the block's j-th sample: one small
matrix product instead of ``B·substeps`` Python-level RK4 steps, and the same RK4 to rounding
(``tests/test_physics.py`` checks it against the plain step-by-step RK4 of
:mod:`meshguard.common.model.rk4_reference` and against ``scipy.integrate.solve_ivp``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from meshguard.common.arrays import FloatArray


@dataclass(frozen=True)
class MeshParameters:
    """Physical constants of eq. 2.10 and the sampling of one revolution."""

    mass_kg: float
    damping_n_s_per_m: float
    load_n: float
    shaft_rad_per_s: float
    samples_per_rev: int
    substeps: int
    initial_angle_rad: float = 0.0

    @property
    def sample_period_s(self) -> float:
        return 2 * np.pi / (self.shaft_rad_per_s * self.samples_per_rev)

    def sample_angles(self, start: int, count: int) -> FloatArray:
        """Shaft angle (rad) of samples ``start … start+count−1``, θ = θ0 + Ω t."""
        n = np.arange(start, start + count, dtype=np.float64)
        return self.initial_angle_rad + 2 * np.pi * n / self.samples_per_rev


def _rk4_step_maps(p: MeshParameters, stiffness: Callable[[FloatArray], FloatArray],
                   sub_times: FloatArray) -> tuple[FloatArray, FloatArray]:
    """RK4 step matrices ``M`` (S, 2, 2) and node force responses ``E`` (S, 3, 2).

    For a step of length h from time t: ``s_next = M s + Σ_i E[:, i] u_i / m`` with ``u_i`` the
    force (N) at the RK4 nodes t, t + h/2, t + h.
    """
    h = p.sample_period_s / p.substeps
    omega = p.shaft_rad_per_s
    theta0 = p.initial_angle_rad
    m, c = p.mass_kg, p.damping_n_s_per_m
    steps = sub_times.size

    def jac(t: FloatArray) -> FloatArray:
        j = np.zeros((steps, 2, 2))
        j[:, 0, 1] = 1.0
        j[:, 1, 0] = -stiffness(theta0 + omega * t) / m
        j[:, 1, 1] = -c / m
        return j

    j0, jh, j1 = jac(sub_times), jac(sub_times + h / 2), jac(sub_times + h)
    eye = np.broadcast_to(np.eye(2), (steps, 2, 2))
    k1 = j0
    k2 = jh @ (eye + h / 2 * k1)
    k3 = jh @ (eye + h / 2 * k2)
    k4 = j1 @ (eye + h * k3)
    big_m = eye + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    unit = np.array([0.0, 1.0])  # b = (0, u/m): response per unit u/m at each node
    e = np.zeros((steps, 3, 2))
    for node, weights in enumerate(((1, 0, 0), (0, 1, 0), (0, 0, 1))):
        b0, bh, b1 = (w * unit for w in weights)
        r1 = np.broadcast_to(b0, (steps, 2))
        r2 = np.einsum("sij,sj->si", jh, h / 2 * r1) + bh
        r3 = np.einsum("sij,sj->si", jh, h / 2 * r2) + bh
        r4 = np.einsum("sij,sj->si", j1, h * r3) + b1
        e[:, node] = h / 6 * (r1 + 2 * r2 + 2 * r3 + r4)
    return big_m, e


@dataclass(frozen=True)
class RevolutionMaps:
    """Per-sample affine maps over one revolution: ``s[n+1] = A[n] s[n] + d[n]``.

    ``d[n] = g[n]·F + Σ_m w[n, m]·u(t_n + m·h/2)`` for a constant load F (N) and a secondary
    force u known at the ``2·substeps + 1`` RK4 nodes of the sample (h = substep length).
    """

    a: FloatArray  # (spr, 2, 2)
    g: FloatArray  # (spr, 2): response to a unit constant force over the sample
    w: FloatArray  # (spr, 2·substeps + 1, 2): response to unit force at each node

    @staticmethod
    def build(p: MeshParameters, stiffness: Callable[[FloatArray], FloatArray]
              ) -> RevolutionMaps:
        spr, ks = p.samples_per_rev, p.substeps
        h = p.sample_period_s / ks
        sub_times: FloatArray = np.arange(spr * ks, dtype=np.float64) * h
        big_m, e = _rk4_step_maps(p, stiffness, sub_times)
        big_m = big_m.reshape(spr, ks, 2, 2)
        e = e.reshape(spr, ks, 3, 2) / p.mass_kg
        a = np.broadcast_to(np.eye(2), (spr, 2, 2)).copy()
        w = np.zeros((spr, 2 * ks + 1, 2))
        for j in range(ks):
            a = big_m[:, j] @ a
            w = np.einsum("nij,nmj->nmi", big_m[:, j], w)
            w[:, 2 * j: 2 * j + 3] += e[:, j]  # nodes t, t + h/2, t + h of substep j
        return RevolutionMaps(a, w.sum(axis=1), w)

    def offsets(self, load_n: float, nodes: FloatArray | None) -> FloatArray:
        """``d`` (spr, 2) for the load and a secondary force at the nodes (spr, 2K + 1)."""
        d = self.g * load_n
        if nodes is not None:
            d = d + np.einsum("nmi,nm->ni", self.w, nodes)
        return d


def node_fractions(substeps: int) -> FloatArray:
    """Positions of the RK4 nodes within one sample period, as fractions 0 … 1."""
    return np.arange(2 * substeps + 1) / (2 * substeps)


def bandlimited_nodes(samples: FloatArray, substeps: int) -> FloatArray:
    """A revolution's force samples (spr,) at the RK4 nodes (spr, 2K + 1), by trigonometric
    (FFT) interpolation: the revolution is periodic and held, so this is the band-limited
    signal through the samples (an ideal reconstruction filter on the actuator drive)."""
    spr = samples.size
    fine = 2 * substeps * spr
    spectrum = np.fft.rfft(samples)
    if spr % 2 == 0:
        spectrum[-1] /= 2.0  # split the Nyquist bin between ±fs/2
    u = np.fft.irfft(spectrum, n=fine) * (fine / spr)
    u = np.append(u, u[0])
    idx = np.arange(spr)[:, None] * 2 * substeps + np.arange(2 * substeps + 1)[None, :]
    nodes: FloatArray = u[idx]
    return nodes


@dataclass(frozen=True)
class BlockOperator:
    """``S = phi @ s0 + lin @ d`` for one block of B samples at one revolution phase.

    ``S`` has B + 1 rows: the states at the block's samples and the state after it; ``d`` is
    the block's slice of :meth:`RevolutionMaps.offsets`, flattened.
    """

    phi: FloatArray  # (B+1, 2, 2)
    lin: FloatArray  # (2(B+1), 2B)

    @staticmethod
    def build(maps: RevolutionMaps, start: int, count: int) -> BlockOperator:
        phi = np.zeros((count + 1, 2, 2))
        lin = np.zeros((count + 1, 2, count, 2))
        phi[0] = np.eye(2)
        for j in range(count):
            a = maps.a[start + j]
            phi[j + 1] = a @ phi[j]
            lin[j + 1] = np.einsum("ik,knl->inl", a, lin[j])
            lin[j + 1, :, j, :] += np.eye(2)
        return BlockOperator(phi, lin.reshape(2 * (count + 1), 2 * count))

    def propagate(self, s0: FloatArray, offsets: FloatArray) -> FloatArray:
        """States (B+1, 2) from the initial state and the block's offsets (B, 2)."""
        return self.phi @ s0 + (self.lin @ offsets.ravel()).reshape(-1, 2)
