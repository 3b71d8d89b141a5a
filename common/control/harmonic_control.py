"""Once-per-revolution adaptive harmonic controller (report §4, eqs 4.1–4.5).

Conventions. Waveforms over one shaft revolution are harmonic series in shaft order n with
complex coefficients on ``e^{+jnθ}``: the error ``ε(θ) = Σ_n [α_n cos nθ + β_n sin nθ]``
(eq. 4.2) has ``E_n = α_n − jβ_n``; the command ``ΔF(θ) = Σ_n [w_n cos nθ + v_n sin nθ]``
(eq. 4.4) has ``C_n = w_n − jv_n`` (N), synthesised by
:func:`meshguard.common.control.allocation.harmonic_waveform`. One revolution is ``spr`` samples,
sample k at ``θ = θ_start + 2πk/spr``.

Secondary path. Per order, ``E_n = G_n C_n + D_n`` with ``D_n`` the disturbance
(:func:`model_secondary_path` gives an LTI model of ``G_n``).

Timing. At the end of revolution i the caller hands the error coefficients ``E_i`` to
:meth:`HarmonicController.update`; the new :attr:`HarmonicControllerState.command` applies from
revolution ``i + 1 + delay_revs`` (revolution i + 1 is already running). ``E_i`` therefore
reflects the command computed ``1 + delay_revs`` updates earlier, which the state keeps
(:attr:`HarmonicControllerState.applied`).

Update (eqs 4.3–4.5, normalised by the path estimate ``Ĝ``). Gradient descent on
``J_a = ½|E|²`` gives ``C ← (1 − μλ_leak) C − μ Ĝ* E / |Ĝ|²``. With delay compensation ``E`` is
replaced by the predicted error ``E + Ĝ (C_latest − C_applied)`` — the error the latest command
would have produced — so that with ``Ĝ = G`` the delayed loop behaves as the undelayed one,
``E_{i+1} = (1 − μ) E_i``. Without it, the delay-1 loop obeys ``z² − z + μ G/Ĝ = 0``.

Identification (optional). A complex scalar recursive least-squares estimate per order of
``ΔE = G ΔC_applied`` over successive revolutions (the disturbance cancels in the difference),
with a forgetting factor; revolutions whose predicted change ``|Ĝ ΔC_applied|`` is below
``min_excitation`` (the error's noise level) are skipped. It lets the loop converge from an
estimate whose phase is wrong by more than 90°. With ``delay_revs >= 1`` the regressor
``ΔC_applied`` is independent of the noise in ``ΔE``, so the closed-loop estimate is unbiased.

:class:`DivergenceDetector` flags a loop whose cost keeps rising or whose drive sits at its
limit; the caller then applies :meth:`HarmonicController.safe` (zero command, adaptation
frozen).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from meshguard.common.arrays import ComplexArray, FloatArray, IntArray

Measurement = Literal["bandlimited", "continuous", "sampled"]


@lru_cache(maxsize=64)
def _projection(orders: tuple[int, ...], spr: int) -> tuple[ComplexArray, IntArray]:
    """Validated orders and the (n_orders, spr) basis ``(2/spr)·e^{−jn·2πk/spr}``."""
    if spr < 4:
        raise ValueError(f"Parameter {spr=} is not an integer >= 4!")
    n = np.asarray(orders)
    if n.ndim != 1 or n.size == 0 or not np.issubdtype(n.dtype, np.integer):
        raise ValueError(f"Parameter {orders=} is not a non-empty sequence of integers!")
    if np.any(n < 1) or np.any(2 * n >= spr):
        raise ValueError(f"Parameter {orders=}: every order must be in [1, spr/2) = "
                         f"[1, {spr / 2:g})!")
    basis: ComplexArray = np.asarray(
        (2.0 / spr) * np.exp(-2j * np.pi * np.outer(n, np.arange(spr)) / spr),
        dtype=np.complex128)
    basis.flags.writeable = False
    orders_out: IntArray = n.astype(np.int64)
    orders_out.flags.writeable = False
    return basis, orders_out


def revolution_coefficients(error: ArrayLike, orders: ArrayLike, *, spr: int = 512,
                            theta_start: float = 0.0) -> ComplexArray:
    """Fourier coefficients ``E_n = α_n − jβ_n`` (eq. 4.2) of one revolution of a signal.

    Direct projection on a cached basis, ``E_n = (2/spr) Σ_k ε_k e^{−jnθ_k}`` with
    ``θ_k = θ_start + 2πk/spr`` — the DFT bin n scaled to amplitude and referred to the
    absolute shaft angle. The amplitude of order n is ``|E_n|``.

    Parameters
    ----------
    error : array_like, shape (spr,)
        One full revolution of the error signal (e.g. mesh acceleration, m/s²).
    orders : array_like of int, shape (n_orders,)
        Shaft orders, each in ``[1, spr/2)``.
    spr : int
        Samples per revolution.
    theta_start : float
        Shaft angle of the first sample, rad.

    Returns
    -------
    ndarray of complex, shape (n_orders,)
        ``E_n`` in the unit of ``error``.

    Examples
    --------
    >>> import numpy as np
    >>> theta = 2 * np.pi * np.arange(64) / 64
    >>> revolution_coefficients(3 * np.cos(5 * theta) + 4 * np.sin(5 * theta), [5], spr=64)
    array([3.-4.j])
    """
    basis, n = _projection(tuple(np.asarray(orders).tolist()), int(spr))
    e = np.asarray(error, dtype=np.float64)
    if e.shape != (spr,):
        raise ValueError(f"error must be one revolution, shape ({spr},); got {e.shape}")
    coeffs: ComplexArray = (basis @ e) * np.exp(-1j * theta_start * n)
    return coeffs


def revolution_cost(error: ArrayLike) -> float:
    """Mean-square error over one revolution, ``J`` of eq. 4.1 (unit of ``error`` squared)."""
    return float(np.mean(np.square(np.asarray(error, dtype=np.float64))))


def approximate_cost(coeffs: ArrayLike) -> float:
    """``J_a = ½ Σ_n |E_n|²`` (eq. 4.3 over the controlled orders), by Parseval."""
    return float(0.5 * np.sum(np.abs(np.asarray(coeffs, dtype=np.complex128)) ** 2))


def model_secondary_path(orders: ArrayLike, *, mass_kg: float, damping_ratio: float,
                         k0_n_per_m: float, shaft_hz: float, fs: float,
                         measurement: Measurement = "continuous") -> ComplexArray:
    """LTI model of the secondary path: mesh acceleration per unit command, per shaft order.

    The mesh is the mean-stiffness oscillator of eq. 2.19, ``m x'' + c x' + k0 x = ΔF`` with
    ``c = 2ζ√(k0 m)``, driven through a zero-order hold of period ``h = 1/fs``. A command
    ``ΔF = Re(C e^{jωt})`` gives the error ``x'' = Re(G C e^{jωt})`` at ``ω = 2πn·shaft_hz``
    (x positive in the sense ΔF pushes; at low order ``G ≈ −ω²/k0``, above resonance → 1/m).

    ``measurement="bandlimited"``: the drive is reconstructed band-limited between samples
    (what :class:`meshguard.common.model.gear_plant.GearPlant` does), so the order-n force is the
    command itself and ``G = −ω²/(k0 − mω² + jcω)``, read at the samples or in continuous time
    alike.

    ``measurement="continuous"``: a zero-order-held drive, the order-n coefficient of the
    continuous-time ``x''(t)``, ``G = −ω²/(k0 − mω² + jcω) · sinc(ωh/2) e^{−jωh/2}``.

    ``measurement="sampled"``: the order-n coefficient of ``x''`` read at the sample instants
    just as each held force sample starts, ``x''_k = (ΔF_k − c x'_k − k0 x_k)/m``, from the exact
    ZOH discretisation: ``G = 1/m + c_a (e^{jωh} I − A_d)⁻¹ b_d``. The direct feedthrough
    ``ΔF/m`` makes this differ strongly from the continuous value below resonance (at the
    report's order 16, 600 RPM and 512 samples per revolution, by about 4× in magnitude
    and 74° in phase).

    Parameters
    ----------
    orders : array_like of int, shape (n_orders,)
        Shaft orders n (> 0).
    mass_kg : float
        Equivalent mass m, kg.
    damping_ratio : float
        ζ (dimensionless).
    k0_n_per_m : float
        Mean mesh stiffness, N/m.
    shaft_hz : float
        Shaft speed, rev/s.
    fs : float
        Sample rate of the drive and of the error, Hz.
    measurement : {"bandlimited", "continuous", "sampled"}
        How the drive is held and the error read (see above).

    Returns
    -------
    ndarray of complex, shape (n_orders,)
        ``G_n``, (m/s²)/N.
    """
    for name, value in (("mass_kg", mass_kg), ("k0_n_per_m", k0_n_per_m),
                        ("shaft_hz", shaft_hz), ("fs", fs)):
        if not value > 0:
            raise ValueError(f"Parameter {name}={value!r} is not > 0!")
    if not damping_ratio >= 0:
        raise ValueError(f"Parameter {damping_ratio=} is not >= 0!")
    n = np.asarray(orders, dtype=np.float64)
    if n.ndim != 1 or np.any(n <= 0):
        raise ValueError(f"Parameter {orders=} is not a 1-D sequence of orders > 0!")
    omega = 2 * np.pi * n * shaft_hz
    h = 1.0 / fs
    c = 2 * damping_ratio * math.sqrt(k0_n_per_m * mass_kg)
    lti: ComplexArray = np.asarray(
        -(omega**2) / (k0_n_per_m - mass_kg * omega**2 + 1j * c * omega), dtype=np.complex128)
    if measurement == "bandlimited":
        return lti
    if measurement == "continuous":
        half = omega * h / 2
        zoh: ComplexArray = lti * np.sinc(half / np.pi) * np.exp(-1j * half)
        return zoh
    if measurement == "sampled":
        a = np.array([[0.0, 1.0], [-k0_n_per_m / mass_kg, -c / mass_kg]])
        ad = scipy.linalg.expm(a * h)
        bd = np.linalg.solve(a, (ad - np.eye(2)) @ np.array([0.0, 1.0 / mass_kg]))
        resolvent = np.exp(1j * omega * h)[:, np.newaxis, np.newaxis] * np.eye(2) - ad
        state = np.linalg.solve(resolvent, np.broadcast_to(bd, (n.size, 2))[..., np.newaxis])
        g: ComplexArray = 1.0 / mass_kg + state[:, :, 0] @ a[1]
        return g
    raise ValueError(f"Parameter {measurement=} is not 'bandlimited', 'continuous' or "
                     f"'sampled'!")


@dataclass(frozen=True, eq=False)
class HarmonicControllerState:
    """The controller's whole state; :meth:`HarmonicController.update` returns a new one.

    Arrays are never modified in place (and states compare by identity).
    """

    pending: ComplexArray
    """(delay_revs + 1, n_orders) issued commands, N: row 0 is in force during the revolution
    whose error the next update receives, the last row is the latest."""
    g_hat: ComplexArray
    """(n_orders,) secondary-path estimate Ĝ, error unit per N."""
    covariance: FloatArray
    """(n_orders,) RLS covariance of Ĝ, N⁻²."""
    last_error: ComplexArray | None
    """(n_orders,) the previous revolution's error coefficients (None before the first)."""
    last_applied: ComplexArray
    """(n_orders,) the command in force during that previous revolution, N."""
    frozen: bool
    """True in the safe state: command zero, no adaptation."""

    @property
    def command(self) -> ComplexArray:
        """Latest command ``C_n = w_n − jv_n``, N, to apply ``1 + delay_revs`` revolutions on."""
        return self.pending[-1]

    @property
    def applied(self) -> ComplexArray:
        """The command in force during the revolution whose error the next update receives."""
        return self.pending[0]


def _rls_update(g_hat: ComplexArray, covariance: FloatArray, delta_c: ComplexArray,
                delta_e: ComplexArray, forgetting: float, min_excitation: float,
                max_covariance: float) -> tuple[ComplexArray, FloatArray]:
    """One complex scalar RLS step per order for ``ΔE = G ΔC``.

    Orders whose predicted error change ``|Ĝ ΔC|`` is at or below ``min_excitation`` are left
    alone (no information), as are steps that would make Ĝ zero or non-finite. The covariance
    is capped at ``max_covariance`` against wind-up under weak excitation.
    """
    denom = forgetting + covariance * np.abs(delta_c) ** 2
    g_new = g_hat + covariance * np.conj(delta_c) / denom * (delta_e - g_hat * delta_c)
    accept = (np.abs(g_hat * delta_c) > min_excitation) & np.isfinite(g_new) & (g_new != 0)
    p_new = np.minimum(covariance / denom, max_covariance)
    return np.where(accept, g_new, g_hat), np.where(accept, p_new, covariance)


@dataclass(frozen=True)
class HarmonicController:
    """Configuration and pure update of the adaptive harmonic controller (eqs 4.3–4.5).

    Parameters
    ----------
    orders : tuple of int
        Controlled shaft orders.
    step_size : float
        Normalised step μ in [0, 2]; 0 freezes adaptation.
    leakage : float
        Leak λ_leak >= 0; the command shrinks by ``1 − μλ_leak`` per revolution.
    delay_revs : int
        Extra revolutions between computing a command and applying it (>= 0).
    compensate_delay : bool
        Use the predicted error ``E + Ĝ(C_latest − C_applied)`` in the update.
    identify : bool
        Update Ĝ online by RLS.
    forgetting : float
        RLS forgetting factor in (0, 1].
    min_excitation : float
        RLS skips revolutions whose predicted error change ``|Ĝ ΔC_applied|`` is at or below
        this (error unit); set it a few times above the noise of the error coefficients.
    initial_covariance : float
        Initial (and largest) RLS covariance, N⁻²; large values trust the first measurements
        over the prior Ĝ.

    Examples
    --------
    >>> ctl = HarmonicController(orders=(16,), step_size=0.5, delay_revs=0)
    >>> state = ctl.initial_state([2.0])
    >>> for _ in range(20):
    ...     state = ctl.update(state, 2.0 * state.applied + (1 - 1j))
    >>> np.round(state.command, 4)
    array([-0.5+0.5j])
    """

    orders: tuple[int, ...]
    step_size: float = 0.5
    leakage: float = 0.0
    delay_revs: int = 1
    compensate_delay: bool = True
    identify: bool = False
    forgetting: float = 0.9
    min_excitation: float = 0.0
    initial_covariance: float = 1e6

    def __post_init__(self) -> None:
        n = self.orders
        if not n or not all(isinstance(k, int | np.integer) and k >= 1 for k in n):
            raise ValueError(f"Parameter orders={n!r} is not a non-empty tuple of ints >= 1!")
        if not 0 <= self.step_size <= 2:
            raise ValueError(f"Parameter step_size={self.step_size!r} is not in [0, 2]!")
        if not self.leakage >= 0:
            raise ValueError(f"Parameter leakage={self.leakage!r} is not >= 0!")
        if not (isinstance(self.delay_revs, int) and self.delay_revs >= 0):
            raise ValueError(f"Parameter delay_revs={self.delay_revs!r} is not an int >= 0!")
        if not 0 < self.forgetting <= 1:
            raise ValueError(f"Parameter forgetting={self.forgetting!r} is not in (0, 1]!")
        if not self.min_excitation >= 0:
            raise ValueError(f"Parameter min_excitation={self.min_excitation!r} is not >= 0!")
        if not self.initial_covariance > 0:
            raise ValueError(f"Parameter initial_covariance={self.initial_covariance!r} is "
                             f"not > 0!")

    def _zero_state(self, g_hat: ComplexArray, frozen: bool) -> HarmonicControllerState:
        k = len(self.orders)
        return HarmonicControllerState(
            pending=np.zeros((self.delay_revs + 1, k), dtype=np.complex128),
            g_hat=g_hat,
            covariance=np.full(k, self.initial_covariance),
            last_error=None,
            last_applied=np.zeros(k, dtype=np.complex128),
            frozen=frozen,
        )

    def initial_state(self, g_hat: ArrayLike) -> HarmonicControllerState:
        """Zero command, path estimate ``g_hat`` ((n_orders,) complex, non-zero).

        Also the way back from the safe state: ``initial_state(state.g_hat)``.
        """
        g = np.array(g_hat, dtype=np.complex128)
        if g.shape != (len(self.orders),):
            raise ValueError(f"g_hat must have shape ({len(self.orders)},); got {g.shape}")
        if not np.all(np.isfinite(g) & (g != 0)):
            raise ValueError(f"g_hat must be finite and non-zero; got {g}")
        return self._zero_state(g, frozen=False)

    def update(self, state: HarmonicControllerState, error_coeffs: ArrayLike
               ) -> HarmonicControllerState:
        """One revolution's update from its error coefficients ``E`` ((n_orders,) complex).

        Returns the new state; its :attr:`~HarmonicControllerState.command` applies from
        ``1 + delay_revs`` revolutions after the one ``E`` was measured on. A frozen (safe)
        state is returned unchanged.
        """
        if state.frozen:
            return state
        e = np.asarray(error_coeffs, dtype=np.complex128)
        if e.shape != state.g_hat.shape:
            raise ValueError(f"error_coeffs must have shape {state.g_hat.shape}; got {e.shape}")
        applied, latest = state.pending[0], state.pending[-1]
        g_hat, covariance = state.g_hat, state.covariance
        if self.identify and state.last_error is not None:
            g_hat, covariance = _rls_update(g_hat, covariance, applied - state.last_applied,
                                            e - state.last_error, self.forgetting,
                                            self.min_excitation, self.initial_covariance)
        e_used = e + g_hat * (latest - applied) if self.compensate_delay else e
        mu = self.step_size
        new = (1 - mu * self.leakage) * latest - mu * np.conj(g_hat) * e_used / np.abs(g_hat)**2
        return HarmonicControllerState(
            pending=np.concatenate((state.pending[1:], new[np.newaxis])),
            g_hat=g_hat,
            covariance=covariance,
            last_error=e,
            last_applied=applied,
            frozen=False,
        )

    def resume(self, state: HarmonicControllerState) -> HarmonicControllerState:
        """The state of a loop whose drive was interrupted (the sensor node restarted, or the
        drive was zeroed for a while) and whose latest command is sent again: that command is
        taken to be in force (every pending row), the error history is dropped (so the RLS
        makes no step across the interruption), Ĝ and its covariance are kept. The command
        belongs to the gear, not to the interruption, so the loop carries on where it was. A
        frozen (safe) state is returned unchanged."""
        if state.frozen:
            return state
        latest = state.command
        return replace(state, pending=np.tile(latest, (self.delay_revs + 1, 1)),
                       last_error=None, last_applied=latest)

    def safe(self, state: HarmonicControllerState) -> HarmonicControllerState:
        """The safe state: all commands zero, adaptation frozen, Ĝ kept."""
        return self._zero_state(state.g_hat, frozen=True)


DivergenceReason = Literal["rising cost", "force limit"]


@dataclass(frozen=True)
class DivergenceState:
    """State of :class:`DivergenceDetector`; ``diverged`` latches until reset."""

    previous_cost: float | None = None
    rising_revs: int = 0
    limited_revs: int = 0
    diverged: bool = False
    reason: DivergenceReason | None = None


@dataclass(frozen=True)
class DivergenceDetector:
    """Flags a diverging loop once per revolution.

    Parameters
    ----------
    rise_revs : int
        Consecutive revolutions whose cost exceeds ``rise_ratio`` times the previous one (and
        ``cost_floor``) that mean divergence.
    rise_ratio : float
        Cost ratio (> 1) that counts as rising.
    limit_revs : int
        Consecutive revolutions with the drive at its limit that mean divergence.
    cost_floor : float
        Costs at or below this never count as rising (the noise floor; cost unit).
    """

    rise_revs: int = 5
    rise_ratio: float = 1.05
    limit_revs: int = 5
    cost_floor: float = 0.0

    def __post_init__(self) -> None:
        for name in ("rise_revs", "limit_revs"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"Parameter {name}={value!r} is not an int >= 1!")
        if not self.rise_ratio > 1:
            raise ValueError(f"Parameter rise_ratio={self.rise_ratio!r} is not > 1!")
        if not self.cost_floor >= 0:
            raise ValueError(f"Parameter cost_floor={self.cost_floor!r} is not >= 0!")

    def reset(self) -> DivergenceState:
        """A fresh state (not diverged, no history)."""
        return DivergenceState()

    def update(self, state: DivergenceState, cost: float, *, at_limit: bool) -> DivergenceState:
        """Account for one revolution: its cost (eq. 4.1 or 4.3) and whether the drive was
        clipped (:func:`meshguard.common.control.allocation.apply_limits`)."""
        if state.diverged:
            return state
        rising = (state.previous_cost is not None and cost > self.cost_floor
                  and cost > self.rise_ratio * state.previous_cost)
        rising_revs = state.rising_revs + 1 if rising else 0
        limited_revs = state.limited_revs + 1 if at_limit else 0
        reason: DivergenceReason | None = None
        if rising_revs >= self.rise_revs:
            reason = "rising cost"
        elif limited_revs >= self.limit_revs:
            reason = "force limit"
        return replace(state, previous_cost=cost, rising_revs=rising_revs,
                       limited_revs=limited_revs, diverged=reason is not None, reason=reason)
