"""Tests of meshguard.common.dsp.tfd against direct-sum references and distribution invariants.

The reference implementations below are deliberately naive (explicit Python loops over time
``n``, lag ``m`` and smoothing tap ``p``; the lag DFT as an explicit sum) and follow the
formulas of the module docstring, not the vectorised code. ``bench/tfd_speed.py`` reuses
them for the kernels tftb lacks.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from functools import partial

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.signal import hilbert
from scipy.signal.windows import hamming

from meshguard.common.dsp import tfd
from meshguard.common.dsp.tfd import choi_williams, pwvd, spwvd, swt, wvd

ComplexArray = NDArray[np.complex128]
FloatArray = NDArray[np.float64]
Kernel = Callable[[int, int], float]

EPS = float(np.finfo(np.float64).eps)
RTOL = 1e-10  # relative to max |TFR|; observed errors are ~1e-15


def _rel_err(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _random_analytic(rng: np.random.Generator, n: int) -> ComplexArray:
    return rng.standard_normal(n) + 1j * rng.standard_normal(n)


# --------------------------------------------------------------------------------------
# Direct-sum references
# --------------------------------------------------------------------------------------
def _lag_dft(acc: dict[int, complex], h: FloatArray, nf: int) -> ComplexArray:
    """sum_m w_m h[m] acc[m] exp(-j 2 pi k m / nf), explicit sum over the lags."""
    lh = h.size // 2
    k = np.arange(nf)
    out = np.zeros(nf, dtype=complex)
    for m, value in acc.items():
        w = 0.5 if nf % 2 == 0 and abs(m) == nf // 2 else 1.0
        out += w * h[lh + m] / h[lh] * value * np.exp(-2j * np.pi * k * m / nf)
    return out


def reference_tfd(
    z: ComplexArray,
    nf: int,
    h: FloatArray,
    g: FloatArray | None = None,
    kernel: Kernel | None = None,
) -> ComplexArray:
    """Complex direct double (triple, with smoothing) sum; ``h`` and ``g`` odd-length.

    ``kernel(p, m)`` multiplies ``g[p]`` (Choi-Williams); without ``g`` there is no time
    smoothing (WVD/PWVD).
    """
    n_samples = z.size
    max_lag = min(h.size // 2, nf // 2)
    lg = 0 if g is None else g.size // 2
    out = np.zeros((nf, n_samples), dtype=complex)
    for n in range(n_samples):
        acc: dict[int, complex] = {}
        for m in range(-max_lag, max_lag + 1):
            num, den = 0j, 0.0
            for p in range(-lg, lg + 1):
                a, b = n - p + m, n - p - m
                if 0 <= a < n_samples and 0 <= b < n_samples:
                    weight = 1.0 if g is None else g[lg + p]
                    if kernel is not None:
                        weight *= kernel(p, m)
                    num += weight * z[a] * np.conj(z[b])
                    den += weight
            acc[m] = num / den if den != 0 else 0j
        out[:, n] = _lag_dft(acc, h, nf)
    return out


def cw_kernel(sigma: float) -> Kernel:
    def kernel(p: int, m: int) -> float:
        if m == 0:
            return 1.0 if p == 0 else 0.0
        return float(np.exp(-sigma * p**2 / (16.0 * m**2)))

    return kernel


def reference_swt(z: ComplexArray, nf: int, h: FloatArray | None = None) -> ComplexArray:
    """Eq. 5.7 on the slice w1 = -w2 = w3 = w, sampled on the lattice of integer arguments.

    tau_i are integers with tau1 + tau2 + tau3 = 0 (mod 4), so that t - tau (eq. 5.8) is
    an integer sample; the phase is w (tau1 - tau2 + tau3) = 2 pi k m / nf with
    m = (tau1 - tau2 + tau3) / 2 and w = pi k / nf.
    """
    n_samples = z.size
    lags = range(-(n_samples - 1), n_samples)
    h = np.ones(2 * (nf // 2) + 1) if h is None else h
    max_lag = min(h.size // 2, nf // 2)
    out = np.zeros((nf, n_samples), dtype=complex)
    for n in range(n_samples):
        acc: dict[int, complex] = {}
        for t1 in lags:
            for t2 in lags:
                for t3 in lags:
                    if (t1 + t2 + t3) % 4:
                        continue
                    u0 = n - (t1 + t2 + t3) // 4
                    u1, u2, u3 = u0 + t1, u0 + t2, u0 + t3
                    m = (t1 - t2 + t3) // 2
                    if abs(m) > max_lag or not all(
                        0 <= u < n_samples for u in (u0, u1, u2, u3)
                    ):
                        continue
                    term = np.conj(z[u0]) * z[u1] * np.conj(z[u2]) * z[u3]
                    acc[m] = acc.get(m, 0j) + term
        out[:, n] = _lag_dft(acc, h, nf)
    return out


# --------------------------------------------------------------------------------------
# Agreement with the direct sums
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("n", "nf"), [(48, 48), (41, 41), (40, 24), (33, 16)])
def test_wvd_matches_direct_sum(n: int, nf: int) -> None:
    z = _random_analytic(np.random.default_rng(n), n)
    ref = reference_tfd(z, nf, np.ones(2 * (nf // 2) + 1))
    tfr, t, f = wvd(z, n_fbins=nf)
    assert tfr.shape == (nf, n) and tfr.dtype == np.float64
    np.testing.assert_array_equal(t, np.arange(n))
    np.testing.assert_allclose(f, np.arange(nf) / (2 * nf))
    assert _rel_err(tfr, ref.real) < RTOL
    assert np.max(np.abs(ref.imag)) < RTOL * np.max(np.abs(ref.real))  # real-valued


@pytest.mark.parametrize(
    ("n", "nf", "window"),
    [(48, 48, 13), (40, 32, 33), (37, 37, 9), (32, 16, 31)],  # incl. Lh >= nf/2 (Nyquist)
)
def test_pwvd_matches_direct_sum(n: int, nf: int, window: int) -> None:
    z = _random_analytic(np.random.default_rng(n + window), n)
    ref = reference_tfd(z, nf, hamming(window))
    tfr, _, _ = pwvd(z, window=window, n_fbins=nf)
    assert _rel_err(tfr, ref.real) < RTOL
    assert np.max(np.abs(ref.imag)) < RTOL * np.max(np.abs(ref.real))


def test_pwvd_asymmetric_window_uses_its_even_part() -> None:
    rng = np.random.default_rng(7)
    z = _random_analytic(rng, 40)
    h = rng.uniform(0.2, 1.0, 11)
    ref = reference_tfd(z, 40, h)
    tfr, _, _ = pwvd(z, window=h)
    assert _rel_err(tfr, ref.real) < RTOL
    h_even = (h + h[::-1]) / 2
    np.testing.assert_allclose(tfr, pwvd(z, window=h_even)[0], rtol=0, atol=1e-12 * tfr.max())


def _hops_for_both_paths(n: int, taps: int) -> tuple[int, int]:
    """hop = 1 takes the FFT-convolution smoothing path; the returned larger hop (few
    columns) takes the direct path."""
    hop = n // 2 + 1
    assert not tfd._use_direct_smoothing(n, taps, n)
    assert tfd._use_direct_smoothing(len(range(0, n, hop)), taps, n)
    return 1, hop


@pytest.mark.parametrize(
    ("n", "nf", "window", "time_window"), [(48, 48, 13, 7), (40, 32, 9, 15), (35, 35, 35, 5)]
)
def test_spwvd_matches_direct_sum(n: int, nf: int, window: int, time_window: int) -> None:
    z = _random_analytic(np.random.default_rng(n), n)
    ref = reference_tfd(z, nf, hamming(window), hamming(time_window))
    for hop in _hops_for_both_paths(n, time_window):
        tfr, _, _ = spwvd(z, window=window, time_window=time_window, n_fbins=nf, hop=hop)
        assert _rel_err(tfr, ref.real[:, ::hop]) < RTOL
    assert np.max(np.abs(ref.imag)) < RTOL * np.max(np.abs(ref.real))


@pytest.mark.parametrize(("n", "sigma"), [(48, 1.0), (40, 0.05), (33, 20.0)])
def test_choi_williams_matches_direct_sum(n: int, sigma: float) -> None:
    z = _random_analytic(np.random.default_rng(n), n)
    window, time_window = 15, 9
    ref = reference_tfd(z, n, hamming(window), hamming(time_window), cw_kernel(sigma))
    for hop in _hops_for_both_paths(n, time_window):
        tfr, _, _ = choi_williams(
            z, sigma=sigma, window=window, time_window=time_window, hop=hop
        )
        assert _rel_err(tfr, ref.real[:, ::hop]) < RTOL
    assert np.max(np.abs(ref.imag)) < RTOL * np.max(np.abs(ref.real))


def test_default_windows_follow_tftb() -> None:
    z = _random_analytic(np.random.default_rng(3), 64)
    np.testing.assert_array_equal(pwvd(z)[0], pwvd(z, window=17)[0])  # 64 // 4 -> 17
    np.testing.assert_array_equal(spwvd(z)[0], spwvd(z, window=17, time_window=7)[0])
    np.testing.assert_array_equal(
        choi_williams(z)[0], choi_williams(z, sigma=1.0, window=17, time_window=7)[0]
    )


@pytest.mark.parametrize(("n", "nf"), [(12, 24), (11, 11), (10, 8)])
def test_swt_matches_fourth_order_definition(n: int, nf: int) -> None:
    z = _random_analytic(np.random.default_rng(n), n)
    ref = reference_swt(z, nf)
    tfr, _, f = swt(z, n_fbins=nf)
    assert _rel_err(tfr, ref.real) < RTOL
    assert np.max(np.abs(ref.imag)) < RTOL * np.max(np.abs(ref.real))
    np.testing.assert_allclose(f, np.arange(nf) / (2 * nf))


def test_swt_with_window_matches_fourth_order_definition() -> None:
    z = _random_analytic(np.random.default_rng(5), 10)
    ref = reference_swt(z, 20, hamming(9))
    assert _rel_err(swt(z, window=9, n_fbins=20)[0], ref.real) < RTOL


def test_swt_is_wvd_of_self_convolution_at_even_times() -> None:
    z = _random_analytic(np.random.default_rng(9), 50)
    y = np.convolve(z, z)
    assert _rel_err(swt(z, n_fbins=64)[0], wvd(y, n_fbins=64)[0][:, ::2]) < 1e3 * EPS


# --------------------------------------------------------------------------------------
# Column blocks (each with its own lag limit) and worker threads
# --------------------------------------------------------------------------------------
def _few_columns_per_block(monkeypatch: pytest.MonkeyPatch, nf: int, columns: int) -> None:
    """Shrink the cache budget so that a block holds ``columns`` columns of ``nf`` bins."""
    monkeypatch.setattr(tfd, "_BLOCK_BYTES", 32 * (nf // 2 + 1) * columns)
    assert tfd._column_blocks(10 * columns, nf)[0] == (0, columns)


@pytest.mark.parametrize("workers", [1, 2, 3])
@pytest.mark.parametrize(("n", "nf", "window"), [(48, 48, None), (41, 64, 21), (40, 24, 9)])
def test_blocks_and_workers_match_direct_sum(
    monkeypatch: pytest.MonkeyPatch, workers: int, n: int, nf: int, window: int | None
) -> None:
    """Blocks of 3 columns: the edge blocks form products only up to their own short lag
    support, the middle ones up to the window's; threads share the blocks."""
    _few_columns_per_block(monkeypatch, nf, 3)
    z = _random_analytic(np.random.default_rng(n + workers), n)
    h = np.ones(2 * (nf // 2) + 1) if window is None else hamming(window)
    ref = reference_tfd(z, nf, h).real
    kernel = wvd if window is None else partial(pwvd, window=window)
    for hop in (1, 2, 5):
        tfr, _, _ = kernel(z, n_fbins=nf, hop=hop, workers=workers)
        assert tfr.flags.f_contiguous
        assert _rel_err(tfr, ref[:, ::hop]) < 1e2 * EPS


@pytest.mark.parametrize("workers", [1, 2])
def test_blocked_smoothed_kernels_and_swt_match_direct_sums(
    monkeypatch: pytest.MonkeyPatch, workers: int
) -> None:
    n = 36
    _few_columns_per_block(monkeypatch, n, 4)
    z = _random_analytic(np.random.default_rng(17), n)
    h, g = hamming(13), hamming(7)
    ref = reference_tfd(z, n, h, g).real
    assert _rel_err(spwvd(z, window=13, time_window=7, workers=workers)[0], ref) < 1e2 * EPS
    ref = reference_tfd(z, n, h, g, cw_kernel(0.7)).real
    cw = choi_williams(z, sigma=0.7, window=13, time_window=7, workers=workers)[0]
    assert _rel_err(cw, ref) < 1e2 * EPS
    _few_columns_per_block(monkeypatch, 20, 2)
    w = z[:10]
    assert _rel_err(swt(w, n_fbins=20, workers=workers)[0], reference_swt(w, 20).real) < 1e2 * EPS


def test_workers_give_identical_columns(monkeypatch: pytest.MonkeyPatch) -> None:
    _few_columns_per_block(monkeypatch, 256, 8)
    z = _random_analytic(np.random.default_rng(6), 256)
    one = pwvd(z, workers=1)[0]
    np.testing.assert_array_equal(pwvd(z, workers=2)[0], one)
    np.testing.assert_array_equal(pwvd(z, workers=2)[0], pwvd(z, workers=7)[0])


# --------------------------------------------------------------------------------------
# Invariants
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("nf", [64, 31, 20])
def test_frequency_marginal_is_instantaneous_power(nf: int) -> None:
    z = _random_analytic(np.random.default_rng(nf), 64)
    power = np.abs(z) ** 2
    g = hamming(7)
    smoothed = np.convolve(power, g, "same") / np.convolve(np.ones(64), g, "same")
    for tfr, expected in [
        (wvd(z, n_fbins=nf)[0], power),
        (pwvd(z, n_fbins=nf)[0], power),
        (choi_williams(z, n_fbins=nf)[0], power),
        (spwvd(z, time_window=g, n_fbins=nf)[0], smoothed),
    ]:
        error = np.abs(tfr.sum(axis=0) - nf * expected)
        assert np.all(error <= 1e3 * EPS * np.abs(tfr).sum(axis=0))  # FFT round-off


@pytest.mark.parametrize("n", [64, 63])
def test_wvd_time_marginal_is_even_lag_spectrum(n: int) -> None:
    """sum_n WVD[k, n] = (|Z(f_k)|^2 + |Z(f_k + 1/2)|^2) / 2, f_k = k / (2 Nf)."""
    z = _random_analytic(np.random.default_rng(n), n)
    spec = np.abs(np.fft.fft(z, 2 * n)) ** 2
    expected = (spec[:n] + spec[n:]) / 2
    marginal = wvd(z)[0].sum(axis=1)
    np.testing.assert_allclose(marginal, expected, rtol=0, atol=1e3 * EPS * expected.max())


def test_wvd_time_marginal_of_analytic_signal_is_its_spectrum() -> None:
    n = np.arange(128)
    burst = np.exp(-(((n - 64) / 10.0) ** 2)) * np.exp(2j * np.pi * 0.2 * n)
    spec = np.abs(np.fft.fft(burst, 256)[:128]) ** 2
    marginal = wvd(burst)[0].sum(axis=1)
    np.testing.assert_allclose(marginal, spec / 2, rtol=0, atol=1e-9 * spec.max())


def test_swt_time_marginal_exact() -> None:
    """sum_n SWT = (|Y(f)|^2 + |Y(f+1/2)|^2 + 2 Re Y(f-1/4) Y*(f+1/4)) / 4, Y = Z^2."""
    n_samples = 40
    nf = 2 * n_samples
    z = _random_analytic(np.random.default_rng(11), n_samples)
    y_spec = np.fft.fft(z, 2 * nf) ** 2  # Y(f) at f = j / (2 nf)
    k = np.arange(nf)
    cross = y_spec[(k - nf // 2) % (2 * nf)] * np.conj(y_spec[k + nf // 2])
    expected = (np.abs(y_spec[k]) ** 2 + np.abs(y_spec[k + nf]) ** 2 + 2 * cross.real) / 4
    marginal = swt(z, n_fbins=nf)[0].sum(axis=1)
    np.testing.assert_allclose(marginal, expected, rtol=0, atol=1e3 * EPS * expected.max())


def test_swt_time_marginal_of_analytic_signal_is_fourth_power_spectrum() -> None:
    n = np.arange(128)
    burst = np.exp(-(((n - 64) / 8.0) ** 2)) * np.exp(2j * np.pi * 0.15 * n)
    spec4 = np.abs(np.fft.fft(burst, 512)[:256]) ** 4
    marginal = swt(burst, n_fbins=256)[0].sum(axis=1)
    np.testing.assert_allclose(marginal, spec4 / 4, rtol=0, atol=1e-9 * spec4.max())


def test_swt_tone_peaks_at_its_own_frequency() -> None:
    f0 = 0.125
    z = np.exp(2j * np.pi * f0 * np.arange(128))
    tfr, _, f = swt(z, window=63)
    peaks = f[np.argmax(tfr[:, 32:96], axis=0)]
    np.testing.assert_array_equal(peaks, f0)
    assert tfr[int(np.searchsorted(f, 2 * f0)), 64] < 1e-3 * tfr[:, 64].max()


def test_swt_scales_with_fourth_power_of_amplitude() -> None:
    z = _random_analytic(np.random.default_rng(2), 64)
    a = 0.7 - 1.9j
    ref = abs(a) ** 4 * swt(z, window=31)[0]
    assert _rel_err(swt(a * z, window=31)[0], ref) < 1e3 * EPS


def test_real_input_is_made_analytic() -> None:
    x = np.random.default_rng(4).standard_normal(64)
    z = hilbert(x)
    for kernel in (wvd, pwvd, spwvd, choi_williams, swt):
        np.testing.assert_allclose(kernel(x)[0], kernel(z)[0], rtol=0, atol=1e-12)


def test_fs_sets_axes_units() -> None:
    z = _random_analytic(np.random.default_rng(0), 64)
    tfr, t, f = pwvd(z, hop=8, fs=512.0)
    np.testing.assert_array_equal(tfr, pwvd(z, hop=8)[0])
    np.testing.assert_allclose(t, np.arange(0, 64, 8) / 512.0)
    np.testing.assert_allclose(f, np.arange(64) * 512.0 / 128)


KERNELS: dict[str, Callable[..., tuple[FloatArray, FloatArray, FloatArray]]] = {
    "wvd": wvd,
    "pwvd": pwvd,
    "spwvd": spwvd,
    "choi_williams": choi_williams,
    "swt": swt,
}


@settings(max_examples=30, deadline=None)
@given(
    name=st.sampled_from(sorted(KERNELS)),
    n=st.integers(8, 96),
    hop=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
)
def test_hop_columns_equal_full_columns(name: str, n: int, hop: int, seed: int) -> None:
    z = _random_analytic(np.random.default_rng(seed), n)
    full, t_full, _ = KERNELS[name](z)
    part, t_part, _ = KERNELS[name](z, hop=hop)
    np.testing.assert_array_equal(t_part, t_full[::hop])
    np.testing.assert_allclose(part, full[:, ::hop], rtol=0, atol=1e-12 * np.abs(full).max())


@settings(max_examples=30, deadline=None)
@given(
    name=st.sampled_from(["wvd", "pwvd", "swt"]),
    support=st.integers(4, 40),
    start=st.integers(0, 20),
    shift=st.integers(1, 20),
    seed=st.integers(0, 2**32 - 1),
)
def test_time_shift_covariance(name: str, support: int, start: int, shift: int, seed: int) -> None:
    n = 96  # >= start + shift + support
    burst = _random_analytic(np.random.default_rng(seed), support)
    a = np.zeros(n, dtype=complex)
    b = np.zeros(n, dtype=complex)
    a[start : start + support] = burst
    b[start + shift : start + shift + support] = burst
    ta, tb = KERNELS[name](a, n_fbins=n)[0], KERNELS[name](b, n_fbins=n)[0]
    np.testing.assert_allclose(tb[:, shift:], ta[:, : n - shift], rtol=0, atol=1e-12 * ta.max())
    np.testing.assert_allclose(tb[:, :shift], 0.0, atol=1e-12 * ta.max())


def test_smoothed_kernels_are_shift_covariant_away_from_edges() -> None:
    n, shift = 96, 7
    rng = np.random.default_rng(8)
    z = _random_analytic(rng, n + shift)
    for kernel in (spwvd, choi_williams):
        a = kernel(z[:n], window=15, time_window=9, n_fbins=n)[0]
        b = kernel(z[shift:], window=15, time_window=9, n_fbins=n)[0]
        interior = slice(shift + 12, n - 12)  # all lags and taps inside both frames
        shifted = slice(12, n - 12 - shift)
        np.testing.assert_allclose(b[:, shifted], a[:, interior], rtol=0, atol=1e-12 * a.max())


def test_tfd_agrees_with_tftb_python_port() -> None:
    processing = pytest.importorskip("tftb.processing")
    z = _random_analytic(np.random.default_rng(1), 64)
    ref_wvd = processing.WignerVilleDistribution(z).run()[0]
    ref_pwvd = processing.PseudoWignerVilleDistribution(z, fwindow=hamming(17)).run()[0]
    assert _rel_err(wvd(z)[0], np.real(ref_wvd)) < RTOL
    assert _rel_err(pwvd(z, window=17)[0], ref_pwvd) < RTOL


# --------------------------------------------------------------------------------------
# Argument validation
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"hop": 0}, "Parameter hop=0 is not an integer >= 1!"),
        ({"hop": 1.5}, "Parameter hop=1.5 is not an integer >= 1!"),
        ({"n_fbins": 0}, "Parameter n_fbins=0 is not an integer >= 1!"),
        ({"fs": -1.0}, "Parameter fs=-1.0 is not a finite number > 0!"),
        ({"window": 8}, "Parameter window=8 is not an odd integer >= 1!"),
        ({"window": np.ones(4)}, "Parameter window must be an odd int"),
        ({"window": np.array([1.0, 0.0, 1.0])}, "zero centre sample"),
        ({"time_window": 0}, "Parameter time_window=0 is not an odd integer >= 1!"),
        ({"time_window": -np.ones(3)}, "non-negative with a positive sum"),
        ({"sigma": 0.0}, "Parameter sigma=0.0 is not a finite number > 0!"),
        ({"workers": 0}, "Parameter workers=0 is not an integer >= 1!"),
    ],
)
def test_invalid_options_are_rejected(kwargs: dict[str, object], message: str) -> None:
    z = np.ones(16, dtype=complex)
    with pytest.raises(ValueError, match=re.escape(message)):
        choi_williams(z, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("x", [np.ones((4, 4)), np.ones(0), np.array([1.0, np.nan])])
def test_invalid_signals_are_rejected(x: FloatArray) -> None:
    with pytest.raises(ValueError, match="Parameter x"):
        wvd(x)


def test_analytic_signal_and_same_convolution_match_scipy_signal() -> None:
    """tfd's own FFT Hilbert transform and "same" convolution (scipy.signal is not imported
    by the monitor: 0.7 s of start-up) against scipy.signal's, odd and even lengths."""
    import scipy.signal

    rng = np.random.default_rng(5)
    for n in (7, 8, 513):
        x = rng.standard_normal(n)
        np.testing.assert_allclose(tfd.analytic(x), scipy.signal.hilbert(x), atol=1e-12)
    for rows, taps, cols in ((100, 9, 1), (257, 31, 17), (64, 4, 5)):
        a = rng.standard_normal((rows, cols)) + 1j * rng.standard_normal((rows, cols))
        kernel = rng.standard_normal((taps, cols))
        np.testing.assert_allclose(tfd._convolve_same(a, kernel), scipy.signal.fftconvolve(
            a, kernel, mode="same", axes=0), atol=1e-12)
