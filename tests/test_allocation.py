"""Tests of the allocation and the actuators' geometry against the report's eqs 3.1–3.12, and
of the drive limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from meshguard.common.control.allocation import (
    actuator_forces,
    apply_limits,
    harmonic_waveform,
    ramp_to_zero,
)
from meshguard.common.model.actuators import (
    allocation_matrix,
    equilibrium_residuals,
    equivalent_secondary_force,
    line_of_action_vector,
    max_force_ratio,
)

# The report's case (§3.2): φ = 20°, r = 0.1 m, r0 = 0.15 m.
GEOMETRY = {"r": 0.1, "r0": 0.15, "phi": math.radians(20.0)}
EPS = float(np.finfo(np.float64).eps)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def test_allocation_matrix_is_eq_3_5_vectorised() -> None:
    theta = np.linspace(-7.0, 7.0, 10).reshape(2, 5)
    a = allocation_matrix(theta, 0.1)
    assert a.shape == (2, 5, 3, 3)
    t = theta[1, 3]
    expected = np.array([
        [math.sin(t), math.sin(t - 2 * math.pi / 3), math.sin(t - 4 * math.pi / 3)],
        [math.cos(t), math.cos(t - 2 * math.pi / 3), math.cos(t - 4 * math.pi / 3)],
        [0.1, 0.1, 0.1],
    ])
    np.testing.assert_allclose(a[1, 3], expected, rtol=0, atol=4 * EPS)


def test_closed_form_equals_linear_solve(rng: np.random.Generator) -> None:
    theta = rng.uniform(-10, 10, 200)
    p0 = rng.normal(0, 100, 200)
    forces = actuator_forces(p0, theta, **GEOMETRY)
    a = allocation_matrix(theta, GEOMETRY["r"])
    rvec = line_of_action_vector(GEOMETRY["r0"], GEOMETRY["phi"])
    rhs = np.broadcast_to(rvec, (200, 3))[..., None]  # a stack of column vectors (numpy ≥ 2)
    solved = -p0[:, None] * np.linalg.solve(a, rhs)[..., 0]
    np.testing.assert_allclose(forces, solved.T, rtol=1e-12, atol=1e-12 * np.abs(p0).max())


def test_closed_form_matches_eqs_3_10_and_3_11_as_printed(rng: np.random.Generator) -> None:
    big_theta = rng.uniform(0, 2 * np.pi, 50)
    p0 = rng.normal(0, 100, 50)
    r, r0, phi = GEOMETRY["r"], GEOMETRY["r0"], GEOMETRY["phi"]
    s, c, s3 = np.sin(big_theta), np.cos(big_theta), math.sqrt(3)
    f2 = -p0 / (3 * r) * (-r * math.sin(phi) * (s + s3 * c) + r * math.cos(phi) * (s3 * s - c)
                          + r0 * math.cos(phi))
    f3 = -p0 / (3 * r) * (r * math.sin(phi) * (-s + s3 * c) - r * math.cos(phi) * (s3 * s + c)
                          + r0 * math.cos(phi))
    forces = actuator_forces(p0, big_theta, **GEOMETRY)
    np.testing.assert_allclose(forces[1], f2, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(forces[2], f3, rtol=1e-12, atol=1e-10)


def test_allocated_forces_satisfy_equilibrium_eqs_3_1_to_3_3(rng: np.random.Generator) -> None:
    theta = rng.uniform(-50, 50, 1000)
    p0 = rng.normal(0, 100, 1000)
    forces = actuator_forces(p0, theta, **GEOMETRY)
    residuals = equilibrium_residuals(forces, p0, theta, **GEOMETRY)
    assert residuals.shape == (3, 1000)
    assert np.max(np.abs(residuals)) < 1e-12 * np.max(np.abs(p0))
    # and a wrong force set does not
    assert np.max(np.abs(equilibrium_residuals(forces * 1.01, p0, theta, **GEOMETRY))) > 0.1


@pytest.mark.parametrize(("r", "r0", "phi_deg"), [(0.1, 0.15, 20.0), (0.2, 0.1, 0.0),
                                                    (0.05, 0.3, 35.0)])
def test_max_force_ratio_eq_3_12_is_the_numerical_maximum(r: float, r0: float,
                                                          phi_deg: float) -> None:
    phi = math.radians(phi_deg)
    theta = np.linspace(0, 2 * np.pi, 200_001)
    forces = actuator_forces(1.0, theta, r=r, r0=r0, phi=phi)
    peak = np.max(np.abs(forces), axis=1)
    np.testing.assert_allclose(peak, max_force_ratio(r, r0, phi), rtol=1e-9)


def test_report_ratio_value() -> None:
    assert max_force_ratio(**GEOMETRY) == pytest.approx((2 + 1.5 * math.cos(math.radians(20)))
                                                        / 3)
    assert max_force_ratio(**GEOMETRY) == pytest.approx(1.13651, abs=1e-5)


def test_fig_3_2_case_peak_force_is_bounded_and_attained() -> None:
    # P0 = 100 cos(2π·16 t), θ0 = 0, ω = 1 rad/s: Θ = t over one revolution t ∈ [0, 2π).
    t = np.linspace(0, 2 * np.pi, 2**18, endpoint=False)
    p0 = 100 * np.cos(2 * np.pi * 16 * t)
    forces = actuator_forces(p0, t, **GEOMETRY)
    bound = 100 * max_force_ratio(**GEOMETRY)
    peaks = np.max(np.abs(forces), axis=1)
    assert np.all(peaks <= bound * (1 + 1e-12))
    np.testing.assert_allclose(peaks, bound, rtol=1e-3)


def test_round_trip_returns_delta_f_and_cancels_the_centre_force(
        rng: np.random.Generator) -> None:
    theta = rng.uniform(0, 2 * np.pi, 300)
    delta_f = rng.normal(0, 50, 300)
    forces = actuator_forces(delta_f, theta, **GEOMETRY)
    f_eff, fx, fy = equivalent_secondary_force(forces, theta, **GEOMETRY)
    scale = 1e-12 * np.max(np.abs(delta_f))
    np.testing.assert_allclose(f_eff, delta_f, rtol=0, atol=scale)
    # The actuators' net force on O is −ΔF·(sin φ, cos φ): with the line-of-action
    # fluctuation's +ΔF·(sin φ, cos φ) the centre feels nothing.
    np.testing.assert_allclose(fx + delta_f * math.sin(GEOMETRY["phi"]), 0, atol=scale)
    np.testing.assert_allclose(fy + delta_f * math.cos(GEOMETRY["phi"]), 0, atol=scale)


def test_equivalent_force_of_a_pure_torque() -> None:
    # Equal forces on all three actuators: a torque 3 r f and no net force on O.
    theta = np.linspace(0, 2 * np.pi, 7)
    forces = np.full((3, 7), 10.0)
    f_eff, fx, fy = equivalent_secondary_force(forces, theta, **GEOMETRY)
    r, r0, phi = GEOMETRY["r"], GEOMETRY["r0"], GEOMETRY["phi"]
    np.testing.assert_allclose(f_eff, -3 * r * 10 / (r0 * math.cos(phi)))
    np.testing.assert_allclose(fx, 0, atol=1e-13)
    np.testing.assert_allclose(fy, 0, atol=1e-13)


def test_harmonic_waveform_is_the_w_v_series() -> None:
    theta = np.linspace(0, 2 * np.pi, 33)
    w, v = np.array([1.5, -2.0]), np.array([0.5, 3.0])
    orders = np.array([16, 32])
    expected = (w[0] * np.cos(16 * theta) + v[0] * np.sin(16 * theta)
                + w[1] * np.cos(32 * theta) + v[1] * np.sin(32 * theta))
    np.testing.assert_allclose(harmonic_waveform(w - 1j * v, orders, theta), expected,
                               atol=1e-12)
    with pytest.raises(ValueError, match="w_n - j v_n"):
        harmonic_waveform(np.stack([w, v], axis=1), orders, theta)


def test_geometry_is_validated() -> None:
    with pytest.raises(ValueError, match="pressure angle"):
        actuator_forces(1.0, 0.0, r=0.1, r0=0.15, phi=2.0)
    with pytest.raises(ValueError, match="r=0"):
        allocation_matrix(0.0, 0.0)


# --- limits ---------------------------------------------------------------------------------

def test_limits_leave_a_feasible_drive_alone() -> None:
    theta = 2 * np.pi * np.arange(512) / 512
    forces = actuator_forces(100 * np.cos(16 * theta), theta, **GEOMETRY)
    limited, clipped, info = apply_limits(forces, max_force_n=200.0, max_slew_n_per_s=1e9,
                                          fs=5120.0, previous_last=forces[:, -1])
    assert not clipped
    np.testing.assert_array_equal(limited, forces)
    assert info.amplitude_clipped.tolist() == [0, 0, 0]
    assert info.slew_limited.tolist() == [0, 0, 0]
    assert info.peak_demand_n == pytest.approx(np.abs(forces).max())


def test_amplitude_clip_counts_samples() -> None:
    forces = np.array([[0.0, 5.0, -7.0, 1.0], [3.0, 3.0, 3.0, 3.0], [-9.0, 9.0, 0.0, 0.0]])
    limited, clipped, info = apply_limits(forces, max_force_n=4.0, max_slew_n_per_s=1e6,
                                          fs=1.0, previous_last=np.zeros(3))
    assert clipped
    assert info.amplitude_clipped.tolist() == [2, 0, 2]
    assert info.peak_demand_n == 9.0
    np.testing.assert_array_equal(limited, np.clip(forces, -4, 4))


def test_slew_limit_is_never_exceeded_and_joins_revolutions() -> None:
    fs, slew = 1000.0, 2000.0  # 2 N per sample
    step = slew / fs
    forces = np.array([np.r_[np.zeros(5), np.full(10, 15.0)],
                       np.full(15, -3.0),
                       np.linspace(0, 1, 15)])
    previous_last = np.array([0.0, 3.0, 0.0])
    limited, clipped, info = apply_limits(forces, max_force_n=10.0, max_slew_n_per_s=slew,
                                          fs=fs, previous_last=previous_last)
    assert clipped
    steps = np.diff(limited, axis=1, prepend=previous_last[:, None])
    assert np.all(np.abs(steps) <= step * (1 + 1e-12))
    # actuator 0 ramps 2 N/sample up to the 10 N limit: 0, …, 0, 2, 4, 6, 8, 10, 10, …
    np.testing.assert_allclose(limited[0], np.r_[np.zeros(5), [2, 4, 6, 8], np.full(6, 10.0)])
    # actuator 1 starts at +3 N and needs 3 samples to reach −3 N
    np.testing.assert_allclose(limited[1, :4], [1.0, -1.0, -3.0, -3.0])
    assert info.slew_limited.tolist() == [4, 2, 0]
    # the next revolution continues from this one's last sample
    nxt, _, _ = apply_limits(np.zeros((3, 3)), max_force_n=10.0, max_slew_n_per_s=slew, fs=fs,
                             previous_last=limited[:, -1])
    np.testing.assert_allclose(nxt[0], [8.0, 6.0, 4.0])


@settings(max_examples=200, deadline=None)
@given(
    forces=arrays(np.float64, st.tuples(st.just(3), st.integers(1, 40)),
                  elements=st.floats(-1e4, 1e4)),
    max_force=st.floats(0.0, 2e3),
    slew=st.floats(0.0, 1e6),
    fs=st.floats(1.0, 1e5),
    start=st.floats(-1.0, 1.0),
)
def test_limited_drive_is_always_within_limits(forces: np.ndarray, max_force: float,
                                               slew: float, fs: float, start: float) -> None:
    previous_last = np.array([start, -start, 0.5 * start]) * max_force
    limited, clipped, info = apply_limits(forces, max_force_n=max_force, max_slew_n_per_s=slew,
                                          fs=fs, previous_last=previous_last)
    assert limited.shape == forces.shape
    assert np.all(np.abs(limited) <= max_force)
    steps = np.diff(limited, axis=1, prepend=previous_last[:, None])
    assert np.all(np.abs(steps) <= slew / fs * (1 + 4 * EPS) + 4 * EPS * max_force)
    assert clipped == (not np.array_equal(limited, forces))
    assert info.peak_demand_n == np.abs(forces).max()


def test_limits_validate_their_inputs() -> None:
    with pytest.raises(ValueError, match="shape"):
        apply_limits(np.zeros((2, 4)), max_force_n=1.0, max_slew_n_per_s=1.0, fs=1.0,
                     previous_last=np.zeros(3))
    with pytest.raises(ValueError, match="fs"):
        apply_limits(np.zeros((3, 4)), max_force_n=1.0, max_slew_n_per_s=1.0, fs=0.0,
                     previous_last=np.zeros(3))


def test_ramp_to_zero_ends_exactly_at_zero(rng: np.random.Generator) -> None:
    forces = rng.normal(0, 100, (3, 512))
    ramped = ramp_to_zero(forces)
    np.testing.assert_array_equal(ramped[:, 0], forces[:, 0])
    assert np.all(ramped[:, -1] == 0.0)
    np.testing.assert_allclose(ramped[:, 256], forces[:, 256] * (1 - 256 / 511))
    assert np.all(np.abs(ramped) <= np.abs(forces))


# --- validation boundaries and precision ------------------------------------------------------

@pytest.mark.parametrize(("geometry", "message"), [
    ({"r": 0.0}, "actuator radius"),
    ({"r0": 0.0}, "pitch radius"),
    ({"phi": math.pi / 2}, "pressure angle"),
    ({"phi": -1e-9}, "pressure angle"),
])
def test_geometry_boundaries_are_refused(geometry: dict[str, float], message: str) -> None:
    bad = {**GEOMETRY, **geometry}
    forces = np.ones((3, 2))
    for call in (lambda: actuator_forces(1.0, 0.0, **bad),
                 lambda: equilibrium_residuals(forces, 1.0, 0.0, **bad),
                 lambda: equivalent_secondary_force(forces, 0.0, **bad),
                 lambda: max_force_ratio(**bad)):
        with pytest.raises(ValueError, match=message):
            call()


def test_a_steep_pressure_angle_below_90_degrees_is_allowed() -> None:
    # φ in [0, π/2): 60° and 85° are geometry, if unusual ones; φ = 0 too
    for phi in (math.radians(60), math.radians(85), 0.0):
        geometry = {**GEOMETRY, "phi": phi}
        assert max_force_ratio(**geometry) == pytest.approx((2 + 1.5 * math.cos(phi)) / 3)
        forces = actuator_forces(1.0, 0.3, **geometry)
        assert np.max(np.abs(equilibrium_residuals(forces, 1.0, 0.3, **geometry))) < 1e-12


def test_forces_need_one_row_per_actuator() -> None:
    for call in (lambda f: equilibrium_residuals(f, 1.0, 0.0, **GEOMETRY),
                 lambda f: equivalent_secondary_force(f, 0.0, **GEOMETRY)):
        with pytest.raises(ValueError, match="one row per actuator"):
            call(np.ones((2, 5)))
        with pytest.raises(ValueError, match="one row per actuator"):
            call(np.float64(1.0))


def test_a_single_sample_of_forces_is_a_vector_of_three() -> None:
    forces = actuator_forces(50.0, 1.1, **GEOMETRY)
    assert forces.shape == (3,)
    f_eff, fx, fy = equivalent_secondary_force(forces, 1.1, **GEOMETRY)
    assert f_eff.shape == () and float(f_eff) == pytest.approx(50.0, rel=1e-12)
    column = equivalent_secondary_force(forces[:, None], [1.1], **GEOMETRY)
    np.testing.assert_allclose([f_eff, fx, fy], np.array(column)[:, 0], rtol=1e-15)
    residuals = equilibrium_residuals(forces, 50.0, 1.1, **GEOMETRY)
    assert residuals.shape == (3,) and np.max(np.abs(residuals)) < 1e-11


def test_single_precision_input_is_computed_in_double(rng: np.random.Generator) -> None:
    """float32 samples (a DAQ's) are widened first: the results are those of the same values
    in float64, not float32 arithmetic (which would be ~1e-7 off)."""
    theta = rng.uniform(0, 2 * np.pi, 400).astype(np.float32)
    delta_f = rng.normal(0, 100, 400).astype(np.float32)
    wide_theta, wide_df = theta.astype(np.float64), delta_f.astype(np.float64)
    forces = actuator_forces(delta_f, theta, **GEOMETRY)
    assert forces.dtype == np.float64
    np.testing.assert_array_equal(forces, actuator_forces(wide_df, wide_theta, **GEOMETRY))
    narrow = forces.astype(np.float32)
    wide = narrow.astype(np.float64)
    for got, expected in zip(equivalent_secondary_force(narrow, theta, **GEOMETRY),
                             equivalent_secondary_force(wide, wide_theta, **GEOMETRY),
                             strict=True):
        np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(equilibrium_residuals(narrow, delta_f, theta, **GEOMETRY),
                                  equilibrium_residuals(wide, wide_df, wide_theta, **GEOMETRY))
    np.testing.assert_array_equal(allocation_matrix(theta, 0.1),
                                  allocation_matrix(wide_theta, 0.1))


def test_ramp_needs_three_rows_of_at_least_two_samples() -> None:
    np.testing.assert_array_equal(ramp_to_zero(np.full((3, 2), 4.0)),
                                  [[4.0, 0.0], [4.0, 0.0], [4.0, 0.0]])
    for shape in [(2, 10), (4, 10), (3, 1), (3,), (1, 3, 4)]:
        with pytest.raises(ValueError, match="n >= 2"):
            ramp_to_zero(np.ones(shape))


def test_waveform_coefficients_and_orders_must_pair_up() -> None:
    with pytest.raises(ValueError, match="w_n - j v_n"):
        harmonic_waveform([1.0, 2.0, 3.0], [16, 32], np.linspace(0, 1, 5))


def test_limits_outside_the_amplitude_limit_the_amplitude_wins() -> None:
    # the previous drive ended beyond ±max (e.g. the limit was lowered): the slew limit would
    # keep the first samples out there, the amplitude limit brings them in at once
    previous_last = np.array([-20.0, 20.0, 0.0])
    limited, clipped, info = apply_limits(np.zeros((3, 6)), max_force_n=10.0,
                                          max_slew_n_per_s=2.0, fs=1.0,
                                          previous_last=previous_last)
    assert clipped
    assert np.all(np.abs(limited) <= 10.0)
    # slewing from −20 at 2 N/sample: −18, …, −10, −8, clipped to −10 until it is inside
    np.testing.assert_array_equal(limited[0], [-10.0, -10.0, -10.0, -10.0, -10.0, -8.0])
    np.testing.assert_array_equal(limited[1], [10.0, 10.0, 10.0, 10.0, 10.0, 8.0])
    np.testing.assert_array_equal(limited[2], np.zeros(6))
    assert info.slew_limited.tolist() == [6, 6, 0]


def test_limits_of_an_empty_drive_and_their_types() -> None:
    limited, clipped, info = apply_limits(np.zeros((3, 0)), max_force_n=1.0,
                                          max_slew_n_per_s=1.0, fs=1.0,
                                          previous_last=np.zeros(3))
    assert limited.shape == (3, 0) and not clipped and info.peak_demand_n == 0.0
    # counts are integers, the drive is double precision also for single-precision demands
    forces = np.array([[0.0, 5.0, -7.0], [3.0, 3.0, 3.0], [-9.0, 9.0, 0.1]], dtype=np.float32)
    limited, _, info = apply_limits(forces, max_force_n=4.0, max_slew_n_per_s=1e6, fs=1.0,
                                    previous_last=np.zeros(3))
    assert info.amplitude_clipped.dtype == np.int64 and info.slew_limited.dtype == np.int64
    assert info.amplitude_clipped.tolist() == [2, 0, 2]
    assert limited.dtype == np.float64
    np.testing.assert_array_equal(limited, np.clip(forces.astype(np.float64), -4, 4))


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"previous_last": np.zeros(2)}, "previous_last"),
    ({"max_force_n": -1.0}, "max_force_n"),
    ({"max_slew_n_per_s": -1.0}, "max_slew_n_per_s"),
])
def test_limit_errors_name_the_parameter(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {"max_force_n": 1.0, "max_slew_n_per_s": 1.0, "fs": 1.0,
                               "previous_last": np.zeros(3), **kwargs}
    with pytest.raises(ValueError, match=message):
        apply_limits(np.zeros((3, 4)), **args)  # type: ignore[arg-type]


def test_zero_limits_are_valid_and_hold_the_drive() -> None:
    # max force 0: no drive at all; max slew 0: the drive stays where it was
    forces = np.array([[1.0, -2.0, 3.0], [0.5, 0.5, 0.5], [-4.0, 0.0, 4.0]])
    limited, clipped, info = apply_limits(forces, max_force_n=0.0, max_slew_n_per_s=1e6,
                                          fs=1.0, previous_last=np.zeros(3))
    assert clipped and not np.any(limited)
    assert info.amplitude_clipped.tolist() == [3, 3, 2]
    held, clipped, _ = apply_limits(forces, max_force_n=10.0, max_slew_n_per_s=0.0, fs=1.0,
                                    previous_last=np.array([1.0, 2.0, 3.0]))
    assert clipped
    np.testing.assert_array_equal(held, np.repeat([[1.0], [2.0], [3.0]], 3, axis=1))
