"""Tests of meshguard.common.dsp.gear_metrics: closed forms on synthetic gear signals and
invariants."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from meshguard.common.dsp import gear_metrics as gm

FloatArray = NDArray[np.float64]

SPR = 512  # samples per revolution (the report's simulation)
TEETH = 16
EPS = float(np.finfo(np.float64).eps)
THETA = 2 * np.pi * np.arange(SPR) / SPR


def _mesh_tone(amplitude: float = 1.0) -> FloatArray:
    return amplitude * np.cos(TEETH * THETA)  # peaks fall on samples


def _gear(rng: np.random.Generator, noise: float = 0.05, impulse: float = 0.0) -> FloatArray:
    """Mesh harmonics + shaft order + noise; optional impulse (local tooth defect)."""
    x = np.cos(TEETH * THETA) + 0.3 * np.cos(2 * TEETH * THETA + 0.4) + 0.2 * np.cos(THETA)
    x = x + noise * rng.standard_normal(SPR)
    x[100] += impulse
    return x


# --------------------------------------------------------------------------------------
# Closed forms
# --------------------------------------------------------------------------------------
def test_pure_mesh_tone_closed_forms() -> None:
    a = 2.5
    x = _mesh_tone(a)
    ci, _ = gm.condition_indicators(x, teeth=TEETH, samples_per_rev=SPR)
    assert ci["rms"] == pytest.approx(a / math.sqrt(2), rel=1e-14)
    assert ci["kurtosis"] == pytest.approx(1.5, rel=1e-12)
    assert ci["crest_factor"] == pytest.approx(math.sqrt(2), rel=1e-12)
    assert ci["fm0"] == pytest.approx(2.0, rel=1e-12)
    assert ci["energy_ratio"] < 1e-14
    assert ci["sideband_level_factor"] < 1e-14
    assert set(ci) == {
        "rms", "kurtosis", "crest_factor", "fm0", "fm4", "m6a", "m8a", "energy_ratio",
        "na4", "nb4", "sideband_level_factor",
    }  # fmt: skip


def test_fm0_sums_all_mesh_harmonics() -> None:
    x = _mesh_tone(1.0) + 0.5 * np.cos(2 * TEETH * THETA) + 0.25 * np.sin(5 * TEETH * THETA)
    assert gm.fm0(x, teeth=TEETH) == pytest.approx(np.ptp(x) / 1.75, rel=1e-12)


def test_amplitude_modulated_mesh_tone() -> None:
    """x = (1 + b cos(theta)) cos(N theta): sidebands b/2 at orders N -+ 1."""
    b = 0.4
    x = (1 + b * np.cos(THETA)) * np.cos(TEETH * THETA)
    expected_slf = b / math.sqrt(0.5 + b**2 / 4)
    assert gm.sideband_level_factor(x, teeth=TEETH) == pytest.approx(expected_slf, rel=1e-12)
    residual = gm.residual_signal(x, teeth=TEETH)
    assert gm.rms(residual) == pytest.approx(b / 2, rel=1e-12)  # the two sidebands
    difference = gm.difference_signal(x, teeth=TEETH)
    assert np.max(np.abs(difference)) < 1e-14
    regular = gm.regular_signal(x, teeth=TEETH)
    np.testing.assert_allclose(regular, np.cos(TEETH * THETA), atol=1e-14)


def test_signal_decomposition() -> None:
    x = _gear(np.random.default_rng(0)) + 3.0  # with a DC offset
    regular = gm.regular_signal(x, teeth=TEETH)
    residual = gm.residual_signal(x, teeth=TEETH)
    difference = gm.difference_signal(x, teeth=TEETH)
    np.testing.assert_allclose(regular + residual, x - x.mean(), atol=1e-13)
    for s in (regular, residual, difference):
        assert abs(s.mean()) < 1e-14
    spectrum = np.abs(np.fft.rfft(difference))
    removed = [0, 1, 2, 3, *[h * TEETH + j for h in range(1, 17) for j in (-1, 0, 1)]]
    assert np.max(spectrum[[r for r in removed if r <= SPR // 2]]) < 1e-12
    assert np.max(np.abs(np.fft.rfft(residual)[[TEETH - 1, TEETH + 1]])) > 0.1


def test_gaussian_noise_moments() -> None:
    x = np.random.default_rng(1).standard_normal(1 << 16)
    # sampling standard deviations: sqrt(24/N), sqrt(720/N)*..., so 5 sigma bounds
    assert gm.kurtosis(x) == pytest.approx(3.0, abs=5 * math.sqrt(24 / x.size))
    assert gm.fm4(x) == gm.kurtosis(x)
    assert gm.m6a(x) == pytest.approx(15.0, rel=0.1)
    assert gm.m8a(x) == pytest.approx(105.0, rel=0.25)
    assert gm.crest_factor(x) > 3.5


def test_noisy_gear_difference_signal_is_gaussian() -> None:
    rng = np.random.default_rng(2)
    values = [gm.fm4(gm.difference_signal(_gear(rng), teeth=TEETH)) for _ in range(64)]
    assert np.mean(values) == pytest.approx(3.0, abs=0.15)


def test_impulse_raises_impulsive_indicators() -> None:
    rng = np.random.default_rng(3)
    state = gm.IndicatorState()
    healthy = []
    for _ in range(10):
        ci, state = gm.condition_indicators(
            _gear(rng), teeth=TEETH, samples_per_rev=SPR, state=state
        )
        healthy.append(ci)
    faulty, _ = gm.condition_indicators(
        _gear(rng, impulse=1.0), teeth=TEETH, samples_per_rev=SPR, state=state
    )
    base = {key: np.mean([h[key] for h in healthy]) for key in healthy[0]}
    assert faulty["fm4"] > 10 * base["fm4"]
    assert faulty["m6a"] > 100 * base["m6a"]
    assert faulty["m8a"] > 1000 * base["m8a"]
    assert faulty["na4"] > 10 * base["na4"]
    assert faulty["energy_ratio"] > 1.2 * base["energy_ratio"]  # energy: a mild rise
    assert faulty["nb4"] > 5 * base["nb4"]


def test_na4_closed_form() -> None:
    r = np.random.default_rng(4).standard_normal(SPR)
    values, state = gm.na4(np.stack([r, r, r]))
    np.testing.assert_allclose(values, gm.kurtosis(r), rtol=1e-13)
    # the variance doubles in the next run: NA4 = 4 m4 / ((3 + 2) v / 4)^2 = (64/25) kurtosis
    value, state = gm.na4(math.sqrt(2) * r, state=state)
    assert value[0] == pytest.approx(64 / 25 * gm.kurtosis(r), rel=1e-13)
    assert state.runs == 4


def test_tsa_reduces_asynchronous_noise_by_sqrt_m() -> None:
    rng = np.random.default_rng(5)
    revs = 64
    synchronous = _mesh_tone()
    x = np.tile(synchronous, revs) + rng.standard_normal(revs * SPR)
    average = gm.tsa(x, samples_per_rev=SPR)
    noise = average - synchronous
    assert np.std(noise) == pytest.approx(1 / math.sqrt(revs), rel=0.1)
    np.testing.assert_array_equal(average, gm.tsa(x.reshape(revs, SPR), samples_per_rev=SPR))


def test_mesh_envelope_of_amplitude_modulation() -> None:
    b = 0.3
    x = (1 + b * np.cos(3 * THETA)) * np.cos(TEETH * THETA) + 0.5 * np.cos(2 * TEETH * THETA)
    envelope = gm.mesh_envelope(x, teeth=TEETH)
    np.testing.assert_allclose(envelope, 1 + b * np.cos(3 * THETA), atol=1e-13)


# --------------------------------------------------------------------------------------
# Explicit state
# --------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    cuts=st.lists(st.integers(1, 11), max_size=6),
    seed=st.integers(0, 2**32 - 1),
    which=st.sampled_from(["na4", "nb4"]),
)
def test_history_in_chunks_equals_in_one_go(cuts: list[int], seed: int, which: str) -> None:
    rng = np.random.default_rng(seed)
    runs = rng.standard_normal((12, 64)) * rng.uniform(0.5, 2.0, (12, 1))
    func = gm.na4 if which == "na4" else gm.nb4
    whole, whole_state = func(runs)
    state, parts = gm.VarianceHistory(), []
    for chunk in np.split(runs, sorted(set(cuts))):
        if chunk.size:
            values, state = func(chunk, state=state)
            parts.append(values)
    np.testing.assert_allclose(np.concatenate(parts), whole, rtol=1e-14)
    assert state.runs == whole_state.runs == 12
    assert state.total == pytest.approx(whole_state.total, rel=1e-15)


def test_condition_indicators_revolution_by_revolution_matches_one_go() -> None:
    rng = np.random.default_rng(6)
    tsas = [_gear(rng, impulse=0.5 * (k == 5)) for k in range(8)]
    state = None
    stream = []
    for x in tsas:
        ci, state = gm.condition_indicators(x, teeth=TEETH, samples_per_rev=SPR, state=state)
        stream.append(ci)
    residuals = [gm.residual_signal(x, teeth=TEETH) for x in tsas]
    envelopes = [gm.mesh_envelope(x, teeth=TEETH) for x in tsas]
    np.testing.assert_allclose([c["na4"] for c in stream], gm.na4(residuals)[0], rtol=1e-14)
    np.testing.assert_allclose([c["nb4"] for c in stream], gm.nb4(envelopes)[0], rtol=1e-14)
    assert state is not None and state.na4.runs == state.nb4.runs == 8
    last = stream[-1]
    d = gm.difference_signal(tsas[-1], teeth=TEETH)
    assert last["fm4"] == gm.fm4(d) and last["m8a"] == gm.m8a(d)
    assert last["energy_ratio"] == gm.energy_ratio(d, gm.regular_signal(tsas[-1], teeth=TEETH))


@settings(max_examples=40, deadline=None)
@given(
    spr=st.sampled_from([64, 511, 512]),
    teeth=st.integers(1, 32),
    shaft_harmonics=st.integers(0, 4),
    sidebands=st.integers(0, 3),
    halfwidth=st.none() | st.integers(0, 12),
    seed=st.integers(0, 2**32 - 1),
)
def test_condition_indicators_equals_the_public_functions(
    spr: int, teeth: int, shaft_harmonics: int, sidebands: int, halfwidth: int | None, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * np.arange(spr) / spr
    options = {"teeth": teeth, "shaft_harmonics": shaft_harmonics}
    state, na4_state, nb4_state = gm.IndicatorState(), gm.VarianceHistory(), gm.VarianceHistory()
    for _ in range(3):
        x = np.cos(teeth * theta) + 0.2 * np.cos(theta) + 0.1 * rng.standard_normal(spr)
        ci, state = gm.condition_indicators(
            x, samples_per_rev=spr, sidebands=sidebands, envelope_halfwidth=halfwidth,
            state=state, **options,
        )  # fmt: skip
        regular = gm.regular_signal(x, **options)
        difference = gm.difference_signal(x, sidebands=sidebands, **options)
        na4, na4_state = gm.na4(gm.residual_signal(x, **options), state=na4_state)
        envelope = gm.mesh_envelope(x, teeth=teeth, halfwidth=halfwidth)
        nb4, nb4_state = gm.nb4(envelope, state=nb4_state)
        expected = {
            "rms": gm.rms(x),
            "kurtosis": gm.kurtosis(x),
            "crest_factor": gm.crest_factor(x),
            "fm0": gm.fm0(x, teeth=teeth),
            "fm4": gm.fm4(difference),
            "m6a": gm.m6a(difference),
            "m8a": gm.m8a(difference),
            "energy_ratio": gm.energy_ratio(difference, regular),
            "na4": na4[0],
            "nb4": nb4[0],
            "sideband_level_factor": gm.sideband_level_factor(x, teeth=teeth),
        }
        assert ci == pytest.approx(expected, rel=1e-12, nan_ok=True)
        assert state == (na4_state, nb4_state)


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------
def test_invalid_arguments_are_rejected() -> None:
    x = _mesh_tone()
    with pytest.raises(ValueError, match=re.escape("Parameter teeth=0 is not an integer >= 1!")):
        gm.fm0(x, teeth=0)
    with pytest.raises(ValueError, match="above the Nyquist order"):
        gm.regular_signal(x, teeth=SPR)
    with pytest.raises(ValueError, match="not a multiple of samples_per_rev=500"):
        gm.tsa(np.ones(1024), samples_per_rev=500)
    with pytest.raises(ValueError, match="does not match len"):
        gm.condition_indicators(x, teeth=TEETH, samples_per_rev=256)
    with pytest.raises(ValueError, match=re.escape("Parameter sidebands=-1 is not an integer")):
        gm.difference_signal(x, teeth=TEETH, sidebands=-1)
    with pytest.raises(ValueError, match="Parameter residuals"):
        gm.na4(np.ones((2, 2, 2)))


def test_degenerate_ratios_are_nan() -> None:
    assert math.isnan(gm.kurtosis(np.ones(8)))
    assert math.isnan(gm.crest_factor(np.zeros(8)))
    assert math.isnan(gm.na4(np.zeros(8))[0][0])


# --------------------------------------------------------------------------------------
# Boundaries: Nyquist, low orders, odd lengths, the envelope band
# --------------------------------------------------------------------------------------
def test_mesh_harmonic_at_the_nyquist_order_counts_once() -> None:
    """An even TSA's Nyquist bin is real: ``A cos(N/2 θ)`` has ``|X| = A·N``, not ``A·N/2``."""
    x = np.cos(TEETH * THETA) + 0.5 * np.cos(SPR // 2 * THETA)  # order 256 = 16·16
    assert gm.fm0(x, teeth=TEETH) == pytest.approx(np.ptp(x) / 1.5, rel=1e-12)
    # the mesh order itself may be the Nyquist order
    n = 64
    alternating = np.cos(np.pi * np.arange(n))
    assert gm.fm0(alternating, teeth=n // 2) == pytest.approx(2.0, rel=1e-12)


def test_sideband_level_factor_reads_each_sideband() -> None:
    # unequal sidebands: (P_{N−1} + P_{N+1}) / std
    x = np.cos(TEETH * THETA) + 0.3 * np.cos((TEETH - 1) * THETA) + 0.1 * np.cos(
        (TEETH + 1) * THETA)
    std = math.sqrt((1 + 0.09 + 0.01) / 2)
    assert gm.sideband_level_factor(x, teeth=TEETH) == pytest.approx(0.4 / std, rel=1e-12)
    # lower sideband at order 1 (a two-tooth gear): a one-sided amplitude like any other
    y = np.cos(2 * THETA) + 0.2 * np.cos(THETA) + 0.1 * np.cos(3 * THETA)
    std = math.sqrt((1 + 0.04 + 0.01) / 2)
    assert gm.sideband_level_factor(y, teeth=2) == pytest.approx(0.3 / std, rel=1e-12)
    # upper sideband at the Nyquist order of a 64-sample TSA
    n = 64
    theta = 2 * np.pi * np.arange(n) / n
    z = np.cos(31 * theta) + 0.2 * np.cos(30 * theta) + 0.1 * np.cos(32 * theta)
    std = math.sqrt(0.5 + 0.02 + 0.01)  # the Nyquist tone cos(πk) has mean square 1·0.1²
    assert gm.sideband_level_factor(z, teeth=31) == pytest.approx(0.3 / std, rel=1e-12)


def test_odd_length_tsa_keeps_its_length() -> None:
    n = 511
    theta = 2 * np.pi * np.arange(n) / n
    x = np.cos(TEETH * theta) + 0.1 * np.cos(40 * theta) + 0.05 * np.sin(TEETH * 3 * theta + 1)
    regular = gm.regular_signal(x, teeth=TEETH)
    residual = gm.residual_signal(x, teeth=TEETH)
    difference = gm.difference_signal(x, teeth=TEETH)
    assert regular.shape == residual.shape == difference.shape == (n,)
    np.testing.assert_allclose(regular + residual, x - x.mean(), atol=1e-13)
    np.testing.assert_allclose(residual, 0.1 * np.cos(40 * theta), atol=1e-13)
    np.testing.assert_allclose(difference, residual, atol=1e-13)  # 40 is no sideband
    ci, _ = gm.condition_indicators(x, teeth=TEETH, samples_per_rev=n)
    assert ci["energy_ratio"] == pytest.approx(gm.rms(0.1 * np.cos(40 * theta))
                                               / gm.rms(x - 0.1 * np.cos(40 * theta)),
                                               rel=1e-12)


def test_mesh_envelope_band_half_width() -> None:
    """The band is ``teeth ∓ halfwidth``, by default ``max(1, teeth // 2)``."""
    b = 0.3
    # order 23 = 16 + 7 is inside the default band 8..24, order 25 outside it
    x = np.cos(TEETH * THETA) + b * np.cos(23 * THETA) + 0.2 * np.cos(25 * THETA)
    expected = np.sqrt(1 + b**2 + 2 * b * np.cos(7 * THETA))  # |1 + b e^{j7θ}|
    np.testing.assert_allclose(gm.mesh_envelope(x, teeth=TEETH), expected, atol=1e-13)
    np.testing.assert_allclose(gm.mesh_envelope(x, teeth=TEETH, halfwidth=8), expected,
                               atol=1e-13)
    # halfwidth 0: the mesh fundamental alone, a constant envelope
    np.testing.assert_allclose(gm.mesh_envelope(x, teeth=TEETH, halfwidth=0), 1.0, atol=1e-13)
    # a three-tooth gear: default half-width 1, band 2..4, so order 5 is left out
    y = np.cos(3 * THETA) + 0.5 * np.cos(5 * THETA) + b * np.cos(4 * THETA)
    np.testing.assert_allclose(gm.mesh_envelope(y, teeth=3),
                               np.sqrt(1 + b**2 + 2 * b * np.cos(THETA)), atol=1e-13)


# --------------------------------------------------------------------------------------
# Input validation: what is accepted, and errors that name the parameter
# --------------------------------------------------------------------------------------
def test_integer_and_single_sample_input_is_accepted() -> None:
    assert gm.rms(np.array([3, -3, 3, -3], dtype=np.int16)) == 3.0
    assert gm.rms([5.0]) == 5.0
    assert gm.crest_factor([-2.0]) == 1.0
    np.testing.assert_array_equal(gm.tsa([1.0, 2.0, 6.0], samples_per_rev=1), [3.0])


@pytest.mark.parametrize("bad", [
    np.array([1.0 + 1j, 2.0]), np.array([]), np.array([True, False]), np.array(["1.0"]),
])
def test_signals_must_be_non_empty_real_numbers(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"Parameter x must be a non-empty real array|"
                                         r"Parameter x must contain finite numbers"):
        gm.rms(bad)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_signals_must_be_finite(value: float) -> None:
    with pytest.raises(ValueError, match=re.escape("Parameter x must contain finite numbers")):
        gm.kurtosis(np.array([1.0, value, 2.0]))


@pytest.mark.parametrize("teeth", [True, 16.0, np.float64(16)])
def test_teeth_must_be_a_true_integer(teeth: object) -> None:
    with pytest.raises(ValueError, match="Parameter teeth="):
        gm.fm0(_mesh_tone(), teeth=teeth)  # type: ignore[arg-type]


def test_validation_errors_name_the_parameter() -> None:
    x = _mesh_tone()
    two_d = np.ones((2, SPR))
    cases = [
        (lambda: gm.regular_signal(two_d, teeth=TEETH), "Parameter tsa must be"),
        (lambda: gm.residual_signal(two_d, teeth=TEETH), "Parameter tsa must be"),
        (lambda: gm.difference_signal(two_d, teeth=TEETH), "Parameter tsa must be"),
        (lambda: gm.mesh_envelope(two_d, teeth=TEETH), "Parameter tsa must be"),
        (lambda: gm.fm0(two_d, teeth=TEETH), "Parameter tsa must be"),
        (lambda: gm.sideband_level_factor(two_d, teeth=TEETH), "Parameter tsa must be"),
        (lambda: gm.condition_indicators(two_d, teeth=TEETH, samples_per_rev=SPR),
         "Parameter tsa must be"),
        (lambda: gm.rms(two_d), "Parameter x must be"),
        (lambda: gm.nb4(np.ones((2, 2, 2))), "Parameter envelopes must be"),
        (lambda: gm.tsa(x, samples_per_rev=0), "Parameter samples_per_rev=0 is not"),
        (lambda: gm.condition_indicators(x, teeth=TEETH, samples_per_rev=0),
         "Parameter samples_per_rev=0 is not"),
        (lambda: gm.regular_signal(x, teeth=TEETH, shaft_harmonics=-1),
         "Parameter shaft_harmonics=-1 is not"),
        (lambda: gm.difference_signal(x, teeth=TEETH, shaft_harmonics=-1),
         "Parameter shaft_harmonics=-1 is not"),
        (lambda: gm.condition_indicators(x, teeth=TEETH, samples_per_rev=SPR,
                                         shaft_harmonics=-1),
         "Parameter shaft_harmonics=-1 is not"),
        (lambda: gm.condition_indicators(x, teeth=TEETH, samples_per_rev=SPR, sidebands=-1),
         "Parameter sidebands=-1 is not"),
        (lambda: gm.mesh_envelope(x, teeth=TEETH, halfwidth=-1),
         "Parameter halfwidth=-1 is not"),
        (lambda: gm.tsa(np.ones((2, 3)), samples_per_rev=4),
         "Parameter x has 3 columns, not samples_per_rev=4"),
        (lambda: gm.fm0(np.ones(65), teeth=33),
         "above the Nyquist order 32 of a TSA with 65 samples"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError, match=re.escape(message)):
            call()


def test_the_mesh_order_may_reach_but_not_pass_the_nyquist_order() -> None:
    assert gm.fm0(np.cos(np.pi * np.arange(65)), teeth=32) > 0
    with pytest.raises(ValueError, match="Nyquist"):
        gm.fm0(np.ones(64), teeth=33)
