"""Tests of meshguard.common.control.harmonic_control: Fourier coefficients (eqs 4.1–4.3), the
secondary-path model (eq. 2.19 + ZOH), the adaptive update (eqs 4.3–4.5) against its stability
theory, online identification and divergence detection."""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.signal import cont2discrete, dlsim, lfilter, ss2tf

from meshguard.common.control.allocation import harmonic_waveform
from meshguard.common.control.harmonic_control import (
    DivergenceDetector,
    HarmonicController,
    HarmonicControllerState,
    Measurement,
    approximate_cost,
    model_secondary_path,
    revolution_coefficients,
    revolution_cost,
)

# The report's mesh (§6): m = 12 kg, ζ = 0.03, k0 = 5e8 N/m, 600 RPM, 512 samples/rev.
MASS, ZETA, K0, SHAFT_HZ, SPR = 12.0, 0.03, 5e8, 10.0, 512
FS = SHAFT_HZ * SPR
DAMPING = 2 * ZETA * math.sqrt(K0 * MASS)
MESH: dict[str, Any] = {"mass_kg": MASS, "damping_ratio": ZETA, "k0_n_per_m": K0,
                        "shaft_hz": SHAFT_HZ, "fs": FS}
THETA = 2 * np.pi * np.arange(SPR) / SPR
ORDERS = (16, 32, 48)

# A synthetic per-order plant E = G·C + D, (m/s²)/N and m/s².
G_TRUE = np.array([2e-3 * np.exp(2.9j), 1e-2 * np.exp(-0.4j), 0.5j])
D_TRUE = np.array([0.3 - 0.1j, 0.05 + 0.2j, -1.0 + 0.0j])

ComplexArray = NDArray[np.complex128]


def run_loop(ctl: HarmonicController, g_hat: ComplexArray, revs: int, *,
             g: ComplexArray = G_TRUE, d: ComplexArray = D_TRUE, noise: float = 0.0,
             seed: int = 0) -> tuple[ComplexArray, HarmonicControllerState]:
    """Run the controller on the synthetic plant; errors (revs, n_orders) and final state."""
    rng = np.random.default_rng(seed)
    state = ctl.initial_state(g_hat)
    errors = np.empty((revs, g.size), dtype=np.complex128)
    for i in range(revs):
        e = g * state.applied + d
        if noise:
            e = e + noise * (rng.standard_normal(g.size) + 1j * rng.standard_normal(g.size))
        errors[i] = e
        state = ctl.update(state, e)
    return errors, state


def rate(errors: ComplexArray, first: int, last: int, window: int = 12) -> float:
    """Per-revolution growth factor of the RMS error between two windows of revolutions."""
    def rms(start: int) -> float:
        return float(np.sqrt(np.mean(np.abs(errors[start:start + window]) ** 2)))
    return (rms(last) / rms(first)) ** (1.0 / (last - first))


def spectral_radius(coeffs: list[complex]) -> float:
    return float(np.max(np.abs(np.roots(coeffs))))


def uncompensated_delay1_boundary(dphi: float) -> float:
    """Largest μ for which z² − z + μ e^{jΔφ} = 0 has both roots inside the unit circle."""
    lo, hi = 1e-6, 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_radius([1, -1, mid * np.exp(1j * dphi)]) < 1 else (lo, mid)
    return lo


# --- Fourier coefficients and cost (eqs 4.1–4.3) ---------------------------------------------

def test_revolution_coefficients_recover_w_v_and_match_the_dft() -> None:
    c = np.array([1.5 - 0.5j, -2.0 + 1.0j, 0.25j])
    signal = harmonic_waveform(c, ORDERS, THETA) + 3.0 + 0.7 * np.cos(5 * THETA)
    coeffs = revolution_coefficients(signal, ORDERS, spr=SPR)
    np.testing.assert_allclose(coeffs, c, atol=1e-13)
    dft = np.fft.rfft(signal)[list(ORDERS)] * 2 / SPR
    np.testing.assert_allclose(coeffs, dft, atol=1e-13)
    np.testing.assert_allclose(np.abs(coeffs), np.abs(c), atol=1e-13)


def test_coefficients_refer_to_the_absolute_shaft_angle() -> None:
    theta_start = 0.3 + 2 * np.pi * 7
    c = np.array([1.0 + 2.0j, -0.5j, 0.1 + 0j])
    signal = harmonic_waveform(c, ORDERS, theta_start + THETA)
    coeffs = revolution_coefficients(signal, ORDERS, spr=SPR, theta_start=theta_start)
    np.testing.assert_allclose(coeffs, c, atol=1e-12)


def test_cost_is_the_mean_square_and_parseval_holds() -> None:
    c = np.array([1.5 - 0.5j, -2.0 + 1.0j, 0.25j])
    signal = harmonic_waveform(c, ORDERS, THETA)
    assert revolution_cost(signal) == pytest.approx(np.mean(signal**2), rel=1e-15)
    assert revolution_cost(signal) == pytest.approx(approximate_cost(c), rel=1e-12)


@pytest.mark.parametrize("orders", [(0, 16), (16, 256), (16.5,), ()])
def test_orders_are_validated(orders: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="orders"):
        revolution_coefficients(np.zeros(SPR), orders, spr=SPR)


def test_a_revolution_must_be_complete() -> None:
    with pytest.raises(ValueError, match="one revolution"):
        revolution_coefficients(np.zeros(SPR - 1), ORDERS, spr=SPR)


# --- secondary path model (eq. 2.19 with a zero-order hold) ---------------------------------

def continuous_acceleration_coefficient(order: int, substeps: int = 64) -> complex:
    """Steady-state order-n coefficient of the continuous-time x''(t) for the ZOH'd command
    Re(e^{jnθ}), by exact discretisation and midpoint integration inside each held sample."""
    a = np.array([[0.0, 1.0], [-K0 / MASS, -DAMPING / MASS]])
    b = np.array([[0.0], [1.0 / MASS]])
    c, d = np.eye(2), np.zeros((2, 1))
    h = 1 / FS
    ad, bd, *_ = cont2discrete((a, b, c, d), h)
    u = harmonic_waveform(np.array([1.0 + 0j]), [order], 2 * np.pi * np.arange(2 * SPR) / SPR)
    _, _, states = dlsim((ad, bd, c, d, h), u[:, None])
    x0, u0 = states[SPR:], u[SPR:]  # second revolution: the transient has decayed (e^-19)
    taus = (np.arange(substeps) + 0.5) * h / substeps
    maps = [cont2discrete((a, b, c, d), tau)[:2] for tau in taus]
    phi = np.array([m[0] for m in maps])
    gam = np.array([m[1][:, 0] for m in maps])
    s = np.einsum("mij,kj->kmi", phi, x0) + gam[None] * u0[:, None, None]
    accel = (u0[:, None] - DAMPING * s[..., 1] - K0 * s[..., 0]) / MASS
    t = np.arange(SPR)[:, None] * h + taus[None, :]
    omega = 2 * np.pi * order * SHAFT_HZ
    return complex(2 / (SPR * h) * np.sum(accel * np.exp(-1j * omega * t)) * h / substeps)


def test_continuous_model_matches_simulated_oscillator() -> None:
    orders = [1, 16, 48, 103, 200]  # 103 ≈ the natural frequency (√(k0/m) in shaft orders)
    g = model_secondary_path(orders, **MESH)
    simulated = np.array([continuous_acceleration_coefficient(n) for n in orders])
    np.testing.assert_allclose(simulated, g, rtol=1e-3)


def test_model_sign_convention() -> None:
    low, high = model_secondary_path([1, 2500], **{**MESH, "fs": 1e9})
    omega = 2 * np.pi * SHAFT_HZ
    assert low == pytest.approx(-(omega**2) / K0, rel=1e-3)  # stiffness line, antiphase
    assert abs(high * MASS - 1) < 0.01  # mass line, in phase with the force


@lru_cache(maxsize=1)
def sampled_mesh_filter() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Transfer function, force sample → x'' read at that sample's instant as its held force
    starts (as meshguard.common.model.gear_plant reads it), from scipy's exact ZOH
    discretisation."""
    a = np.array([[0.0, 1.0], [-K0 / MASS, -DAMPING / MASS]])
    b = np.array([[0.0], [1.0 / MASS]])
    c = np.array([[-K0 / MASS, -DAMPING / MASS]])
    d = np.array([[1.0 / MASS]])
    ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), 1 / FS)
    num, den = ss2tf(ad, bd, cd, dd)
    return num[0], den


def sampled_acceleration(forces: NDArray[np.float64]) -> NDArray[np.float64]:
    """x'' at the sample instants for held force samples, starting at rest."""
    num, den = sampled_mesh_filter()
    return np.asarray(lfilter(num, den, forces))


def test_sampled_model_matches_instantaneous_samples_and_differs_from_continuous() -> None:
    orders = (1, 16, 48, 103, 200)
    command = np.array([1.0 - 2.0j, 0.5 + 0j, 3j, -1.0 + 0j, 0.2 + 0.2j])
    two_revs = 2 * np.pi * np.arange(2 * SPR) / SPR
    accel = sampled_acceleration(harmonic_waveform(command, orders, two_revs))
    measured = revolution_coefficients(accel[SPR:], orders, spr=SPR) / command
    sampled = model_secondary_path(orders, **MESH, measurement="sampled")
    np.testing.assert_allclose(measured, sampled, rtol=1e-6)
    # The direct feedthrough ΔF/m dominates the sampled value below resonance: at the mesh
    # order the continuous model is wrong by ~4x in magnitude and ~74° in phase.
    continuous = model_secondary_path([16], **MESH)[0]
    ratio = sampled[1] / continuous
    assert abs(ratio) == pytest.approx(4.17, abs=0.01)
    assert abs(math.degrees(np.angle(ratio))) == pytest.approx(73.6, abs=0.1)


def test_model_validates_its_parameters() -> None:
    with pytest.raises(ValueError, match="mass_kg"):
        model_secondary_path([16], **{**MESH, "mass_kg": 0.0})
    with pytest.raises(ValueError, match="measurement"):
        model_secondary_path([16], **MESH, measurement="bogus")  # type: ignore[arg-type]


# --- the adaptive update against its theory ---------------------------------------------------

@pytest.mark.parametrize("mu", [0.2, 0.5, 1.5])
def test_undelayed_exact_model_converges_at_one_minus_mu(mu: float) -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=mu, delay_revs=0)
    errors, _ = run_loop(ctl, G_TRUE, 30)
    ratios = np.abs(errors[1:]) / np.abs(errors[:-1])
    np.testing.assert_allclose(ratios, abs(1 - mu), rtol=1e-6)
    np.testing.assert_allclose(errors[1:] / errors[:-1], 1 - mu, rtol=1e-6)  # E_{i+1}=(1−μ)E_i


def test_unit_step_cancels_in_one_revolution() -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=1.0, delay_revs=0)
    errors, state = run_loop(ctl, G_TRUE, 3)
    assert np.all(np.abs(errors[1:]) < 1e-12 * np.abs(D_TRUE))
    np.testing.assert_allclose(state.command, -D_TRUE / G_TRUE, rtol=1e-12)


@pytest.mark.parametrize(("mu", "stable"), [(0.9, True), (1.1, False)])
def test_undelayed_phase_error_boundary(mu: float, stable: bool) -> None:
    # |1 − μ e^{jΔφ}| < 1 ⟺ cos Δφ > μ/2; Δφ = 60° puts the boundary at μ = 1.
    dphi = math.radians(60)
    ctl = HarmonicController(orders=ORDERS, step_size=mu, delay_revs=0)
    errors, _ = run_loop(ctl, G_TRUE * np.exp(-1j * dphi), 60)
    theory = abs(1 - mu * np.exp(1j * dphi))
    assert (theory < 1) == stable
    np.testing.assert_allclose(np.abs(errors[1:]) / np.abs(errors[:-1]), theory, rtol=1e-6)
    assert (np.abs(errors[-1]) < np.abs(errors[0])).all() == stable


@pytest.mark.parametrize("dphi_deg", [0.0, 30.0])
@pytest.mark.parametrize("side", [0.9, 1.1])
def test_uncompensated_delay_boundary(dphi_deg: float, side: float) -> None:
    # delay_revs = 1 without compensation: z² − z + μ e^{jΔφ} = 0.
    dphi = math.radians(dphi_deg)
    boundary = uncompensated_delay1_boundary(dphi)
    if dphi_deg == 0:
        assert boundary == pytest.approx(1.0, abs=1e-9)
    mu = side * boundary
    ctl = HarmonicController(orders=ORDERS, step_size=mu, delay_revs=1, compensate_delay=False)
    errors, _ = run_loop(ctl, G_TRUE * np.exp(-1j * dphi), 90)
    theory = spectral_radius([1, -1, mu * np.exp(1j * dphi)])
    assert (theory < 1) == (side < 1)
    assert rate(errors, 15, 75) == pytest.approx(theory, rel=0.01)


def test_delay_compensation_tolerates_a_step_that_destabilises_the_plain_update() -> None:
    mu = 1.5
    plain = HarmonicController(orders=ORDERS, step_size=mu, delay_revs=1,
                               compensate_delay=False)
    compensated = HarmonicController(orders=ORDERS, step_size=mu, delay_revs=1)
    plain_errors, _ = run_loop(plain, G_TRUE, 60)
    comp_errors, _ = run_loop(compensated, G_TRUE, 60)
    assert spectral_radius([1, -1, mu]) == pytest.approx(math.sqrt(mu))
    assert rate(plain_errors, 5, 45) == pytest.approx(math.sqrt(mu), rel=0.01)  # 1.22: unstable
    assert rate(comp_errors, 5, 25) == pytest.approx(abs(1 - mu), rel=1e-6)  # 0.5: as undelayed


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_compensated_delayed_loop_is_the_undelayed_loop_shifted(delay: int) -> None:
    undelayed, _ = run_loop(HarmonicController(orders=ORDERS, step_size=0.7, delay_revs=0),
                            G_TRUE, 30)
    delayed, _ = run_loop(HarmonicController(orders=ORDERS, step_size=0.7, delay_revs=delay),
                          G_TRUE, 30)
    np.testing.assert_allclose(delayed[:delay + 1], np.broadcast_to(D_TRUE, (delay + 1, 3)))
    np.testing.assert_allclose(delayed[delay:], undelayed[:30 - delay], rtol=1e-9,
                               atol=1e-15)


def test_leakage_trades_residual_for_effort() -> None:
    # Fixed point of C ← (1 − μℓ)C − μ(C + D/G): C = −D/(G(1+ℓ)), E = D ℓ/(1+ℓ).
    leak = 0.25
    ctl = HarmonicController(orders=ORDERS, step_size=0.5, leakage=leak)
    errors, state = run_loop(ctl, G_TRUE, 200)
    np.testing.assert_allclose(errors[-1], D_TRUE * leak / (1 + leak), rtol=1e-9)
    np.testing.assert_allclose(state.command, -D_TRUE / (G_TRUE * (1 + leak)), rtol=1e-9)


# --- online identification ----------------------------------------------------------------

NOISE = 1e-3  # m/s² per real/imaginary part of each coefficient
IDENT: dict[str, Any] = {"identify": True, "min_excitation": 5 * NOISE}


def test_moderate_phase_error_converges_without_identification() -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=0.25)
    errors, _ = run_loop(ctl, G_TRUE * np.exp(-1j * math.radians(60)), 300, noise=NOISE)
    assert np.all(np.abs(errors[-20:]) < 10 * NOISE)


def test_large_phase_error_diverges_without_identification() -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=0.25)
    errors, _ = run_loop(ctl, G_TRUE * np.exp(-1j * math.radians(150)), 100, noise=NOISE)
    assert np.all(np.abs(errors[-1]) > 1e3 * np.abs(D_TRUE))


@pytest.mark.parametrize("phase_error_deg", [60.0, 150.0])
def test_identification_converges_from_a_wrong_phase(phase_error_deg: float) -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=0.5, **IDENT)
    g_hat = 3.0 * G_TRUE * np.exp(-1j * math.radians(phase_error_deg))
    errors, state = run_loop(ctl, g_hat, 200, noise=NOISE, seed=3)
    assert np.all(np.abs(errors[-50:]) < 10 * NOISE)
    np.testing.assert_allclose(state.g_hat, G_TRUE, rtol=0.03)


def test_identification_skips_unexciting_revolutions() -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=0.0, **IDENT)  # the command stays zero
    state = ctl.initial_state(G_TRUE)
    for e in [D_TRUE, D_TRUE + 0.1, D_TRUE - 0.2j]:  # while the error wanders
        state = ctl.update(state, e)
    np.testing.assert_array_equal(state.g_hat, G_TRUE)
    np.testing.assert_array_equal(state.covariance, ctl.initial_covariance)


# --- divergence detection and the safe state -------------------------------------------------

def test_rising_cost_over_consecutive_revolutions_is_divergence() -> None:
    det = DivergenceDetector(rise_revs=3, rise_ratio=1.1)
    state = det.reset()
    for cost in [1.0, 1.2, 1.5, 1.4, 1.6, 1.8]:  # the dip at 1.4 restarts the count
        state = det.update(state, cost, at_limit=False)
        assert not state.diverged
    state = det.update(state, 2.0, at_limit=False)
    assert state.diverged and state.reason == "rising cost"
    assert det.update(state, 0.0, at_limit=False).diverged  # latched
    assert not det.reset().diverged


def test_costs_below_the_floor_never_count_as_rising() -> None:
    det = DivergenceDetector(rise_revs=2, rise_ratio=1.1, cost_floor=1e-3)
    state = det.reset()
    for cost in [1e-6, 1e-5, 1e-4, 5e-4]:
        state = det.update(state, cost, at_limit=False)
    assert not state.diverged


def test_drive_at_its_limit_is_divergence() -> None:
    det = DivergenceDetector(limit_revs=3)
    state = det.reset()
    for at_limit in [True, True, False, True, True]:
        state = det.update(state, 1.0, at_limit=at_limit)
        assert not state.diverged
    state = det.update(state, 1.0, at_limit=True)
    assert state.diverged and state.reason == "force limit"


def test_detector_catches_a_diverging_loop_and_safe_state_holds() -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=0.25)
    det = DivergenceDetector()
    state = ctl.initial_state(G_TRUE * np.exp(-1j * math.radians(150)))
    watch = det.reset()
    rng = np.random.default_rng(5)
    for rev in range(100):
        e = G_TRUE * state.applied + D_TRUE + NOISE * rng.standard_normal(3)
        watch = det.update(watch, approximate_cost(e), at_limit=False)
        if watch.diverged:
            assert rev < 40
            break
        state = ctl.update(state, e)
    assert watch.diverged and watch.reason == "rising cost"
    safe = ctl.safe(state)
    assert safe.frozen
    assert np.all(safe.pending == 0)
    np.testing.assert_array_equal(safe.g_hat, state.g_hat)
    assert ctl.update(safe, D_TRUE) is safe  # adaptation frozen, command stays zero
    resumed = ctl.initial_state(safe.g_hat)
    assert not resumed.frozen



def test_resume_takes_the_latest_command_as_in_force_and_keeps_the_path() -> None:
    """After an interruption the latest command is sent again: every pending row is it, the
    RLS makes no step across the gap (no last error), Ĝ and its covariance are kept."""
    ctl = HarmonicController(orders=ORDERS, step_size=0.5, delay_revs=2, identify=True)
    _, state = run_loop(ctl, G_TRUE * 1.2, 3)  # mid-way: the pending commands differ
    resumed = ctl.resume(state)
    assert all(np.array_equal(row, state.command) for row in resumed.pending)
    assert resumed.last_error is None and np.array_equal(resumed.last_applied, state.command)
    assert resumed.g_hat is state.g_hat and resumed.covariance is state.covariance
    assert ctl.resume(ctl.safe(state)).frozen  # the safe state stays safe
    # no error under the resent command: nothing to correct (the delay compensation no
    # longer predicts the older commands' effect, which the interruption wiped out)
    zero = np.zeros(len(ORDERS), dtype=complex)
    np.testing.assert_array_equal(ctl.update(resumed, zero).command, state.command)
    assert not np.allclose(ctl.update(state, zero).command, state.command)


def test_converging_noisy_loop_raises_no_false_alarm() -> None:
    ctl = HarmonicController(orders=ORDERS, step_size=0.5)
    errors, _ = run_loop(ctl, G_TRUE, 300, noise=NOISE, seed=11)
    det = DivergenceDetector(cost_floor=10 * NOISE**2)
    state = det.reset()
    for e in errors:
        state = det.update(state, approximate_cost(e), at_limit=False)
    assert not state.diverged


# --- the loop around the time-domain mesh ---------------------------------------------------

@pytest.mark.parametrize(("measurement", "identify", "converges"),
                         [("sampled", False, True), ("continuous", False, False),
                          ("continuous", True, True)])
def test_closed_loop_on_the_sampled_oscillator(measurement: Measurement, identify: bool,
                                               converges: bool) -> None:
    """The mesh driven through a ZOH, x'' read at the sample instants, delay_revs = 1."""
    disturbance = harmonic_waveform(np.array([100.0 + 0j, 25j, -10 + 5j]), ORDERS, THETA)
    ctl = HarmonicController(orders=ORDERS, step_size=0.5, identify=identify,
                             min_excitation=1e-9)
    state = ctl.initial_state(model_secondary_path(ORDERS, **MESH, measurement=measurement))
    num, den = sampled_mesh_filter()
    zi = np.zeros(den.size - 1)
    amplitudes = []
    for _ in range(40):
        drive = disturbance + harmonic_waveform(state.applied, ORDERS, THETA)
        accel, zi = lfilter(num, den, drive, zi=zi)
        e = revolution_coefficients(accel, ORDERS, spr=SPR)
        amplitudes.append(np.abs(e))
        state = ctl.update(state, e)
    first, last = amplitudes[1], amplitudes[-1]
    if converges:
        assert np.all(last < 1e-9 * first)
    else:
        assert np.any(last > 1e3 * first)


# --- validation (timings: bench/controller_speed.py) ------------------------------------

def test_controller_validates_its_configuration() -> None:
    with pytest.raises(ValueError, match="step_size"):
        HarmonicController(orders=ORDERS, step_size=2.5)
    with pytest.raises(ValueError, match="orders"):
        HarmonicController(orders=())
    ctl = HarmonicController(orders=ORDERS)
    with pytest.raises(ValueError, match="g_hat"):
        ctl.initial_state([1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="error_coeffs"):
        ctl.update(ctl.initial_state(G_TRUE), np.zeros(2))


# --- boundaries, the RLS closed form and the state's documented types ----------------------

def test_default_revolution_is_512_samples() -> None:
    c = np.array([0.5 - 1.0j, 2.0 + 0j, -0.25j])
    np.testing.assert_allclose(revolution_coefficients(harmonic_waveform(c, ORDERS, THETA),
                                                       ORDERS), c, atol=1e-13)


def test_costs_of_integer_and_single_precision_samples_are_exact() -> None:
    # ADC counts (int16) squared overflow int16; complex64 coefficients lose digits when
    # squared and summed in single precision: both are computed in double.
    counts = np.array([200, -200, 30000, -1], dtype=np.int16)
    assert revolution_cost(counts) == (2 * 200**2 + 30000**2 + 1) / 4
    coeffs = (np.random.default_rng(8).standard_normal(1000)
              + 1j * np.random.default_rng(9).standard_normal(1000)).astype(np.complex64)
    exact = 0.5 * float(np.sum(np.abs(coeffs.astype(np.complex128)) ** 2))
    assert approximate_cost(coeffs) == pytest.approx(exact, rel=1e-13)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"orders": (0,)}, "orders"),
    ({"orders": (16.5,)}, "orders"),
    ({"orders": (16, -3)}, "orders"),
    ({"step_size": -0.1}, "step_size"),
    ({"leakage": -1e-3}, "leakage"),
    ({"delay_revs": -1}, "delay_revs"),
    ({"delay_revs": 1.0}, "delay_revs"),
    ({"forgetting": 0.0}, "forgetting"),
    ({"forgetting": 1.5}, "forgetting"),
    ({"min_excitation": -1e-9}, "min_excitation"),
    ({"initial_covariance": 0.0}, "initial_covariance"),
])
def test_controller_configuration_boundaries_are_refused(kwargs: dict[str, Any],
                                                         message: str) -> None:
    with pytest.raises(ValueError, match=message):
        HarmonicController(**{"orders": ORDERS, **kwargs})


def test_controller_configuration_boundaries_are_allowed() -> None:
    # the closed ends of [0, 2], (0, 1], >= 1 and > 0 are valid configurations
    for kwargs in [{"orders": (1,)}, {"step_size": 2.0}, {"step_size": 0.0},
                   {"forgetting": 1.0}, {"initial_covariance": 0.5}, {"delay_revs": 0},
                   {"orders": (np.int64(16),)}]:
        HarmonicController(**{"orders": ORDERS, **kwargs})


def test_path_estimate_must_be_non_zero_but_may_be_one() -> None:
    ctl = HarmonicController(orders=ORDERS)
    assert ctl.initial_state([1.0, 1.0, 1.0]).g_hat.tolist() == [1, 1, 1]
    for bad in ([0.5, 0.0, 0.5], [1.0, np.inf, 1.0], [1.0, 1.0]):
        with pytest.raises(ValueError, match="g_hat"):
            ctl.initial_state(bad)


def test_state_arrays_are_complex_whatever_the_input() -> None:
    """The state's documented types (complex commands, Ĝ and errors, a bool flag) hold from
    real or integer input: a consumer may serialise or compare them as such."""
    ctl = HarmonicController(orders=(16, 32), delay_revs=2)
    state = ctl.initial_state([2, 1])  # integers
    for array in (state.pending, state.g_hat, state.last_applied, state.command):
        assert array.dtype == np.complex128
    assert state.pending.shape == (3, 2) and not np.any(state.pending)
    assert not np.any(state.last_applied) and state.last_error is None
    np.testing.assert_array_equal(state.covariance, [1e6, 1e6])
    assert state.frozen is False
    state = ctl.update(state, [1.0, -2.0])  # real error coefficients
    assert state.last_error is not None and state.last_error.dtype == np.complex128
    assert state.pending.dtype == np.complex128 and state.frozen is False
    assert ctl.safe(state).frozen is True


def _one_identification_step(g_true: complex, min_excitation: float,
                             covariance: float = 2.0**60) -> complex:
    """Ĝ after the first RLS step: Ĝ0 = 2, μ = 1 and E0 = 2 make the first command −1."""
    ctl = HarmonicController(orders=(16,), step_size=1.0, delay_revs=0, identify=True,
                             forgetting=1.0, min_excitation=min_excitation,
                             initial_covariance=covariance)
    d = np.array([2.0 + 0j])
    state = ctl.initial_state([2.0])
    state = ctl.update(state, d)  # no command yet: E0 = D
    np.testing.assert_array_equal(state.applied, [-1.0])
    state = ctl.update(state, g_true * state.applied + d)  # ΔC = −1, ΔE = −G
    return complex(state.g_hat[0])


@pytest.mark.parametrize("g_true", [1.0, 0.5, -3.0, 1j, 0.25 - 2j])
def test_first_rls_step_from_a_diffuse_prior_is_the_ratio_of_the_changes(g_true: complex
                                                                         ) -> None:
    # With λ = 1 and P → ∞ the first step is ΔE/ΔC = G exactly (G = 1 is not special).
    assert _one_identification_step(g_true, 0.0) == pytest.approx(g_true, rel=1e-15)


def test_rls_skips_a_change_at_the_excitation_threshold() -> None:
    # |Ĝ ΔC| = |2 · (−1)| = 2: at the threshold it is skipped, just above it is used
    assert _one_identification_step(0.5, 2.0) == 2.0
    assert _one_identification_step(0.5, 2.0 - 1e-9) == pytest.approx(0.5)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"rise_revs": 0}, "rise_revs"), ({"limit_revs": 0}, "limit_revs"),
    ({"rise_revs": 2.0}, "rise_revs"), ({"rise_ratio": 1.0}, "rise_ratio"),
    ({"cost_floor": -1.0}, "cost_floor"),
])
def test_detector_configuration_boundaries(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        DivergenceDetector(**kwargs)
    DivergenceDetector(rise_revs=1, limit_revs=1, rise_ratio=1.0 + 1e-9, cost_floor=0.0)


def test_a_cost_at_the_floor_or_at_the_ratio_is_not_rising() -> None:
    det = DivergenceDetector(rise_revs=1, rise_ratio=2.0, cost_floor=1.0)
    start = det.update(det.reset(), 0.25, at_limit=False)
    assert not det.update(start, 1.0, at_limit=False).diverged  # 4× the previous, at the floor
    assert det.update(start, 1.0 + 1e-9, at_limit=False).diverged
    start = det.update(det.reset(), 2.0, at_limit=False)
    assert not det.update(start, 4.0, at_limit=False).diverged  # exactly 2× the previous
    assert det.update(start, 4.0 + 1e-9, at_limit=False).reason == "rising cost"
    one = DivergenceDetector(limit_revs=1)
    assert one.update(one.reset(), 1.0, at_limit=True).reason == "force limit"


def test_bandlimited_model_is_the_oscillators_frequency_response() -> None:
    orders = np.array([1, 16, 103, 200])
    omega = 2 * np.pi * orders * SHAFT_HZ
    expected = -(omega**2) / (K0 - MASS * omega**2 + 1j * DAMPING * omega)
    np.testing.assert_allclose(model_secondary_path(orders, **MESH, measurement="bandlimited"),
                               expected, rtol=1e-14)


def test_small_and_undamped_parameters_are_valid() -> None:
    # values in (0, 1] are physical (a light gear, a slow shaft); ζ = 0 is undamped
    g = model_secondary_path([1], mass_kg=0.5, damping_ratio=0.0, k0_n_per_m=0.8,
                             shaft_hz=0.1, fs=1.0, measurement="bandlimited")
    omega = 2 * np.pi * 0.1
    np.testing.assert_allclose(g, [-(omega**2) / (0.8 - 0.5 * omega**2)], rtol=1e-14)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"mass_kg": 0.0}, "mass_kg=0.0"), ({"k0_n_per_m": 0.0}, "k0_n_per_m=0.0"),
    ({"shaft_hz": 0.0}, "shaft_hz=0.0"), ({"fs": 0.0}, "fs=0.0"),
    ({"damping_ratio": -0.01}, "damping_ratio"),
    ({"orders": [0, 16]}, "orders"), ({"orders": [-16]}, "orders"),
    ({"orders": [[16]]}, "orders"),
])
def test_model_errors_name_the_parameter(kwargs: dict[str, Any], message: str) -> None:
    args = {"orders": [16], **MESH, **kwargs}
    with pytest.raises(ValueError, match=message):
        model_secondary_path(**args)
