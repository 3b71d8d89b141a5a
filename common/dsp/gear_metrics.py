r"""Gear condition indicators computed from the time-synchronous average (TSA).

Input is in the angle domain: ``samples_per_rev`` samples per shaft revolution, so bin
``j`` of the DFT of a one-revolution TSA is shaft order ``j`` and the gear-mesh
fundamental is order ``teeth``. The TSA is split in the order domain by zeroing DFT bins:

* regular signal ``x_reg``: the mesh harmonics ``h * teeth`` (``h >= 1``, up to the Nyquist
  order) and the first ``shaft_harmonics`` shaft orders;
* residual signal ``r = x - mean(x) - x_reg`` (mesh harmonics, shaft orders and DC
  removed; :func:`residual_mask` is this one definition of "residual" in MeshGuard, also the
  monitor's, ``meshguard.common.monitoring.analysis``);
* difference signal ``d``: the residual with the first ``sidebands`` sideband orders
  ``h * teeth +- 1 .. sidebands`` of every mesh harmonic also removed.

Indicators (``x`` the TSA, ``N`` its length; ``m_k(s) = mean((s - mean s)^k)`` are central
moments and ``mu_k(s) = m_k(s) / m_2(s)^(k/2)`` normalised ones; ``P_j`` is the one-sided
amplitude of order ``j``, so a tone ``A cos`` has ``P = A``):

* ``rms = sqrt(mean(x^2))``, units of ``x``;
* ``kurtosis = mu_4(x)`` (Pearson: 3 for Gaussian noise, 1.5 for a tone);
* ``crest_factor = max|x| / rms(x)``;
* ``fm0 = (max x - min x) / sum_h P_{h teeth}`` over the mesh harmonics -- Stewart 1977;
* ``fm4 = mu_4(d) = N sum d^4 / (sum d^2)^2`` (about the mean) -- Stewart 1977;
* ``m6a = mu_6(d)``, ``m8a = mu_8(d)`` -- Martin 1989;
* ``energy_ratio = rms(d) / rms(x_reg)`` -- Swansson 1980;
* ``na4 = m_4(r_M) / [(1/M) sum_{j=1}^{M} m_2(r_j)]^2`` -- Zakrajsek 1993;
* ``nb4``: the NA4 statistic of the envelope of the band around the mesh fundamental --
  Zakrajsek 1994;
* ``sideband_level_factor = (P_{teeth-1} + P_{teeth+1}) / std(x)`` -- Decker 2002.

Ratios with a zero denominator (a constant signal, no mesh component) are NaN.

In NA4/NB4 ``j = 1 .. M`` runs over the runs (TSAs) so far, the current one last: they
normalise the current kurtosis by the running average variance, so they need history. It
is carried explicitly, like scipy's ``zi``: ``values, state = na4(residuals, state=state)``;
processing the runs in one call or in any chunks gives the same values. This is the set of
MATLAB's ``gearConditionMetrics`` plus NB4.

References
----------
.. [1] R. M. Stewart, "Some useful data analysis techniques for gearbox diagnostics",
       Univ. of Southampton, Report MHM/R/10/77, 1977.
.. [2] J. J. Zakrajsek, D. P. Townsend and H. J. Decker, "An analysis of gear fault
       detection methods as applied to pitting fatigue failure data", NASA TM-105950, 1993.
.. [3] J. J. Zakrajsek, R. F. Handschuh and H. J. Decker, "Application of fault detection
       techniques to spiral bevel gear fatigue data", NASA TM-106467, 1994.
.. [4] H. R. Martin, "Statistical moment analysis as a means of surface damage detection",
       Proc. 7th Int. Modal Analysis Conf., 1989.
.. [5] H. J. Decker, "Crack detection for aerospace quality spur gears", NASA TM-2002-211492,
       2002.
.. [6] N. S. Swansson, "Application of vibration signal analysis techniques to signal
       monitoring", Conf. on Friction and Wear in Engineering, Barton, Australia, 1980.
.. [7] M. Lebold, K. McClintic, R. Campbell, C. Byington and K. Maynard, "Review of
       vibration analysis methods for gearbox diagnostics and prognostics", Proc. 54th MFPT
       meeting, 2000 (consistent definitions of the signals and indicators).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sp_fft

from meshguard.common.arrays import ComplexArray, FloatArray

__all__ = [
    "IndicatorState",
    "VarianceHistory",
    "condition_indicators",
    "crest_factor",
    "difference_signal",
    "energy_ratio",
    "fm0",
    "fm4",
    "kurtosis",
    "m6a",
    "m8a",
    "mesh_envelope",
    "na4",
    "nb4",
    "regular_signal",
    "residual_mask",
    "residual_signal",
    "rms",
    "sideband_level_factor",
    "tsa",
]


DEFAULT_SHAFT_HARMONICS = 3
DEFAULT_SIDEBANDS = 1


class VarianceHistory(NamedTuple):
    """Running history for NA4/NB4: the runs seen so far and the sum of their variances.

    ``total`` is ``sum_j m_2(s_j)`` with ``m_2`` the mean-removed mean square (units of the
    signal squared). Start with ``VarianceHistory()``; the functions return the updated one.
    """

    runs: int = 0
    total: float = 0.0


class IndicatorState(NamedTuple):
    """State of :func:`condition_indicators`: the NA4 and NB4 variance histories."""

    na4: VarianceHistory = VarianceHistory()
    nb4: VarianceHistory = VarianceHistory()


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------
def _int_option(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"Parameter {name}={value!r} is not an integer >= {minimum}!")
    return int(value)


def _signal(x: ArrayLike, name: str = "x", ndim: tuple[int, ...] = (1,)) -> FloatArray:
    arr = np.asarray(x)
    if arr.ndim not in ndim or arr.size == 0 or np.iscomplexobj(arr):
        raise ValueError(
            f"Parameter {name} must be a non-empty real array with ndim in {ndim}, "
            f"got shape {arr.shape} and dtype {arr.dtype}!"
        )
    if not (np.issubdtype(arr.dtype, np.number) and np.all(np.isfinite(arr))):
        raise ValueError(f"Parameter {name} must contain finite numbers only!")
    return arr.astype(np.float64)


def _teeth(teeth: object, n: int) -> int:
    teeth = _int_option("teeth", teeth, 1)
    if teeth > n // 2:
        raise ValueError(
            f"Parameter {teeth=} puts the mesh order above the Nyquist order {n // 2} of a "
            f"TSA with {n} samples per revolution!"
        )
    return teeth


def _halfwidth(halfwidth: object, teeth: int) -> int:
    """Band half-width of :func:`mesh_envelope`; ``None`` gives ``max(1, teeth // 2)``."""
    return max(1, teeth // 2) if halfwidth is None else _int_option("halfwidth", halfwidth, 0)


# --------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------
def tsa(x: ArrayLike, *, samples_per_rev: int) -> FloatArray:
    """Time-synchronous average over ``M`` revolutions of an angle-domain signal.

    Parameters
    ----------
    x : array_like
        1-D signal whose length is a multiple of ``samples_per_rev`` (``M`` consecutive
        revolutions), or a 2-D array of shape ``(M, samples_per_rev)``.
    samples_per_rev : int
        Samples per revolution.

    Returns
    -------
    ndarray, shape (samples_per_rev,)
        Mean revolution, in the units of ``x``. Components synchronous with the shaft are
        kept; asynchronous noise of standard deviation ``s`` drops to ``s / sqrt(M)``.

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.gear_metrics import tsa
    >>> tsa(np.arange(8.0), samples_per_rev=4)
    array([2., 3., 4., 5.])
    """
    spr = _int_option("samples_per_rev", samples_per_rev, 1)
    arr = _signal(x, ndim=(1, 2))
    if arr.ndim == 1:
        if arr.size % spr:
            raise ValueError(
                f"Parameter x has {arr.size} samples, not a multiple of {samples_per_rev=}!"
            )
        arr = arr.reshape(-1, spr)
    elif arr.shape[1] != spr:
        raise ValueError(f"Parameter x has {arr.shape[1]} columns, not {samples_per_rev=}!")
    out: FloatArray = arr.mean(axis=0)
    return out


def _mesh_orders(n: int, teeth: int) -> NDArray[np.intp]:
    """Mesh harmonic orders ``h * teeth`` up to the Nyquist order of ``n`` samples."""
    return np.arange(teeth, n // 2 + 1, teeth, dtype=np.intp)


def _order_set(
    n: int, teeth: int, shaft_harmonics: int, sidebands: int, dc: bool
) -> NDArray[np.bool_]:
    """Mask over the ``n // 2 + 1`` one-sided order bins: mesh harmonics, shaft orders
    ``1 .. shaft_harmonics``, mesh sidebands ``+- 1 .. sidebands`` and optionally DC."""
    mask = np.zeros(n // 2 + 1, dtype=bool)
    mesh = _mesh_orders(n, teeth)
    offsets = np.arange(-sidebands, sidebands + 1)
    bins = (mesh[:, None] + offsets[None, :]).ravel()
    mask[bins[(bins > 0) & (bins <= n // 2)]] = True
    mask[1 : shaft_harmonics + 1] = True
    mask[0] = dc
    return mask


@functools.lru_cache(maxsize=64)
def residual_mask(n_bins: int, *, teeth: int, shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS,
                  revs: int = 1) -> FloatArray:
    """0/1 weights over the ``n_bins`` ``rfft`` bins of ``revs`` whole revolutions (bin b is
    shaft order b/revs) that keep the residual: the mesh harmonics (orders h·teeth, h ≥ 0,
    so DC too) and every order up to ``shaft_harmonics`` removed; the other bins, also the
    non-synchronous ones between orders, kept. Read-only (cached).

    Examples
    --------
    >>> from meshguard.common.dsp.gear_metrics import residual_mask
    >>> residual_mask(10, teeth=4, shaft_harmonics=1).tolist()
    [0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0]
    """
    bins = np.arange(n_bins)
    removed = (bins % (teeth * revs) == 0) | (bins <= shaft_harmonics * revs)
    mask: FloatArray = np.where(removed, 0.0, 1.0)
    mask.setflags(write=False)
    return mask


@functools.lru_cache(maxsize=64)
def _split_weights(n: int, teeth: int, shaft_harmonics: int, sidebands: int) -> FloatArray:
    """0/1 weights over the ``n // 2 + 1`` one-sided order bins, shape ``(3, n // 2 + 1)``:
    the rows keep the regular, the residual and the difference signal. Read-only (cached)."""
    weights = np.stack(
        [
            _order_set(n, teeth, shaft_harmonics, 0, dc=False),
            residual_mask(n // 2 + 1, teeth=teeth, shaft_harmonics=shaft_harmonics),
            ~_order_set(n, teeth, shaft_harmonics, sidebands, dc=True),
        ]
    ).astype(np.float64)
    weights.setflags(write=False)
    return weights


@functools.lru_cache(maxsize=64)
def _envelope_weights(n: int, teeth: int, halfwidth: int) -> FloatArray:
    """Weights over the one-sided order bins that turn the spectrum into that of the analytic
    signal of the mesh band ``teeth -+ halfwidth`` (clipped to ``1 .. n/2``): 2 in the band,
    1 at an even ``n``'s Nyquist order, 0 elsewhere. Read-only (cached)."""
    weights = np.zeros(n // 2 + 1)
    weights[max(1, teeth - halfwidth) : min(n // 2, teeth + halfwidth) + 1] = 2.0
    if n % 2 == 0 and teeth + halfwidth >= n // 2:
        weights[-1] = 1.0
    weights.setflags(write=False)
    return weights


def _order_filter(spectrum: ComplexArray, keep: FloatArray, n: int) -> FloatArray:
    """Signal(s) of length ``n`` from the ``rfft`` spectrum weighted by the 0/1 ``keep``
    (one row per signal)."""
    out: FloatArray = sp_fft.irfft(spectrum * keep, n=n, axis=-1)
    return out


def _envelope(spectrum: ComplexArray, weights: FloatArray, n: int) -> FloatArray:
    """Magnitude of the analytic signal whose positive orders are ``weights * spectrum``."""
    out: FloatArray = np.abs(sp_fft.ifft(weights * spectrum, n=n))
    return out


def regular_signal(
    tsa: ArrayLike, *, teeth: int, shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS
) -> FloatArray:
    """Regular signal: the mesh harmonics and the first shaft orders of the TSA.

    Parameters
    ----------
    tsa : array_like, shape (samples_per_rev,)
        One-revolution time-synchronous average.
    teeth : int
        Number of teeth: the mesh fundamental is shaft order ``teeth``.
    shaft_harmonics : int, default 3
        Shaft orders ``1 .. shaft_harmonics`` belong to the regular signal.

    Returns
    -------
    ndarray, shape (samples_per_rev,)
        Zero-mean regular signal, units of ``tsa``.
    """
    x = _signal(tsa, "tsa")
    keep, _, _ = _split_weights(
        x.size, _teeth(teeth, x.size), _int_option("shaft_harmonics", shaft_harmonics, 0), 0
    )
    return _order_filter(sp_fft.rfft(x), keep, x.size)


def residual_signal(
    tsa: ArrayLike, *, teeth: int, shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS
) -> FloatArray:
    """Residual signal: the TSA minus its mean and its regular signal.

    Parameters are those of :func:`regular_signal`; ``tsa - mean(tsa) == regular +
    residual`` holds to round-off.
    """
    return difference_signal(tsa, teeth=teeth, shaft_harmonics=shaft_harmonics, sidebands=0)


def difference_signal(
    tsa: ArrayLike,
    *,
    teeth: int,
    shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS,
    sidebands: int = DEFAULT_SIDEBANDS,
) -> FloatArray:
    """Difference signal: the residual without the mesh sidebands ``+- 1 .. sidebands``.

    Parameters
    ----------
    tsa, teeth, shaft_harmonics
        As in :func:`regular_signal`.
    sidebands : int, default 1
        Sideband orders removed on each side of every mesh harmonic (1: first order).

    Returns
    -------
    ndarray, shape (samples_per_rev,)
        Zero-mean difference signal, units of ``tsa``.
    """
    x = _signal(tsa, "tsa")
    _, _, keep = _split_weights(
        x.size,
        _teeth(teeth, x.size),
        _int_option("shaft_harmonics", shaft_harmonics, 0),
        _int_option("sidebands", sidebands, 0),
    )
    return _order_filter(sp_fft.rfft(x), keep, x.size)


def mesh_envelope(tsa: ArrayLike, *, teeth: int, halfwidth: int | None = None) -> FloatArray:
    """Envelope of the TSA band-passed around the mesh fundamental (input of NB4).

    The orders ``teeth - halfwidth .. teeth + halfwidth`` (clipped to ``1 .. N/2``) are
    kept and the envelope is the magnitude of their analytic signal, all in the order
    domain (exact for the periodic TSA).

    Parameters
    ----------
    tsa : array_like, shape (samples_per_rev,)
        One-revolution time-synchronous average.
    teeth : int
        Number of teeth.
    halfwidth : int, optional
        Half-width of the band in shaft orders; default ``max(1, teeth // 2)``, which keeps
        the modulation sidebands and stays clear of the second mesh harmonic's band.

    Returns
    -------
    ndarray, shape (samples_per_rev,)
        Envelope, units of ``tsa``.
    """
    x = _signal(tsa, "tsa")
    teeth = _teeth(teeth, x.size)
    weights = _envelope_weights(x.size, teeth, _halfwidth(halfwidth, teeth))
    return _envelope(sp_fft.rfft(x), weights, x.size)


# --------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------
def _central_moments(s: FloatArray, highest: int) -> list[FloatArray]:
    """Even central moments ``m_2, m_4, .., m_highest`` along the last axis, from the
    shared powers of the centred signal."""
    n = s.shape[-1]
    centred = s - s.sum(axis=-1, keepdims=True) / n
    square = centred * centred
    power = square
    moments = [square.sum(axis=-1) / n]
    for _ in range(4, highest + 1, 2):
        power = power * square
        moments.append(power.sum(axis=-1) / n)
    return moments


def _normalised_moments(s: FloatArray, highest: int) -> list[float]:
    """``mu_4, mu_6, .., mu_highest`` of a 1-D signal (``m_k / m_2^(k/2)``); NaN for a
    constant signal."""
    variance, *higher = (float(m) for m in _central_moments(s, highest))
    orders = range(4, highest + 1, 2)
    return [_ratio(m, variance ** (k / 2)) for k, m in zip(orders, higher, strict=True)]


def _normalised_moment(x: ArrayLike, k: int) -> float:
    """``m_k / m_2^(k/2)`` of a signal to validate; NaN for a constant signal."""
    return _normalised_moments(_signal(x), k)[-1]


def _amplitudes(spectrum: ComplexArray, n: int, orders: NDArray[np.intp]) -> FloatArray:
    """One-sided amplitudes of the given orders from the ``rfft`` spectrum of ``n`` samples
    (``A cos`` has amplitude ``A``)."""
    scale = np.where((orders == 0) | (2 * orders == n), 1.0, 2.0)
    out: FloatArray = scale * (np.abs(spectrum[orders]) / n)
    return out


def _ratio(numerator: float, denominator: float) -> float:
    return numerator / denominator if denominator != 0 else float("nan")


# Kernels of the public indicators, for validated input; ``spectrum`` is the TSA's rfft.
def _rms(s: FloatArray) -> float:
    return math.sqrt(s @ s / s.size)


def _crest_factor(s: FloatArray) -> float:
    return _ratio(float(np.max(np.abs(s))), _rms(s))


def _fm0(x: FloatArray, spectrum: ComplexArray, teeth: int) -> float:
    amplitudes = _amplitudes(spectrum, x.size, _mesh_orders(x.size, teeth))
    return _ratio(float(np.ptp(x)), float(amplitudes.sum()))


def _energy_ratio(difference: FloatArray, regular: FloatArray) -> float:
    return _ratio(_rms(difference), _rms(regular))


def _sideband_level_factor(x: FloatArray, spectrum: ComplexArray, teeth: int) -> float:
    orders = np.array([teeth - 1, teeth + 1], dtype=np.intp)
    orders = orders[orders <= x.size // 2]
    std = math.sqrt(_central_moments(x, 2)[0])
    return _ratio(float(_amplitudes(spectrum, x.size, orders).sum()), std)


def rms(x: ArrayLike) -> float:
    """Root mean square ``sqrt(mean(x^2))``, units of ``x``."""
    return _rms(_signal(x))


def kurtosis(x: ArrayLike) -> float:
    """Pearson kurtosis ``m_4 / m_2^2`` (not excess): 3 for Gaussian, 1.5 for a tone."""
    return _normalised_moment(x, 4)


def crest_factor(x: ArrayLike) -> float:
    """Crest factor ``max|x| / rms(x)`` (sqrt(2) for a tone sampled at its peak)."""
    return _crest_factor(_signal(x))


def fm0(tsa: ArrayLike, *, teeth: int) -> float:
    """FM0 (Stewart 1977): peak-to-peak of the TSA over the sum of the mesh harmonic
    amplitudes ``P_h``, ``h = 1 .. N/(2 teeth)``; 2 for a pure mesh tone."""
    x = _signal(tsa, "tsa")
    return _fm0(x, sp_fft.rfft(x), _teeth(teeth, x.size))


def fm4(difference: ArrayLike) -> float:
    """FM4 (Stewart 1977): kurtosis of the difference signal, ``N sum d^4 / (sum d^2)^2``
    about the mean; about 3 for a healthy gear (Gaussian-like difference signal)."""
    return _normalised_moment(difference, 4)


def m6a(difference: ArrayLike) -> float:
    """M6A (Martin 1989): ``N^2 sum d^6 / (sum d^2)^3`` about the mean (15 for Gaussian)."""
    return _normalised_moment(difference, 6)


def m8a(difference: ArrayLike) -> float:
    """M8A (Martin 1989): ``N^3 sum d^8 / (sum d^2)^4`` about the mean (105 for Gaussian)."""
    return _normalised_moment(difference, 8)


def energy_ratio(difference: ArrayLike, regular: ArrayLike) -> float:
    """Energy ratio (Swansson 1980): ``rms(difference) / rms(regular)``, dimensionless."""
    return _energy_ratio(_signal(difference), _signal(regular))


def sideband_level_factor(tsa: ArrayLike, *, teeth: int) -> float:
    """Sideband level factor (Decker 2002): the sum of the amplitudes of the first-order
    sidebands of the mesh fundamental, orders ``teeth -+ 1``, over the TSA's standard
    deviation; dimensionless."""
    x = _signal(tsa, "tsa")
    return _sideband_level_factor(x, sp_fft.rfft(x), _teeth(teeth, x.size))


def _history_kurtosis(
    signals: FloatArray, state: VarianceHistory | None
) -> tuple[FloatArray, VarianceHistory]:
    """``m_4(s_M) / [(1/M) sum_{j<=M} m_2(s_j)]^2`` for every run (a row of ``signals``, or
    the one 1-D signal), continuing ``state``."""
    variances, fourth = _central_moments(np.atleast_2d(signals), 4)
    state = VarianceHistory() if state is None else state
    totals = np.cumsum(np.concatenate([[state.total], variances]))[1:]
    counts = state.runs + np.arange(1, variances.size + 1)
    mean_variance = totals / counts
    with np.errstate(invalid="ignore", divide="ignore"):
        values = np.where(mean_variance > 0, fourth / mean_variance**2, np.nan)
    return values, VarianceHistory(int(counts[-1]), float(totals[-1]))


def na4(
    residuals: ArrayLike, *, state: VarianceHistory | None = None
) -> tuple[FloatArray, VarianceHistory]:
    """NA4 (Zakrajsek 1993): residual kurtosis normalised by the run's average variance.

    ``NA4_M = m_4(r_M) / [(1/M) sum_{j=1}^{M} m_2(r_j)]^2`` with ``r_j`` the residual
    signal of run ``j`` (the current run is ``M``) and ``m_k`` the central moments. Equal to
    the kurtosis of the residual while its variance stays at the run's average; it grows
    when damage spreads and the variance rises.

    Parameters
    ----------
    residuals : array_like, shape (runs, samples_per_rev) or (samples_per_rev,)
        Residual signals (:func:`residual_signal`) of consecutive runs, oldest first; a 1-D
        array is one run.
    state : VarianceHistory, optional
        History of the earlier runs (returned by the previous call); default: none.

    Returns
    -------
    values : ndarray, shape (runs,)
        NA4 of each run (dimensionless; NaN while the average variance is zero).
    state : VarianceHistory
        History including these runs. Any chunking of the runs gives the same values.

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.gear_metrics import na4
    >>> r = np.random.default_rng(0).standard_normal((3, 512))
    >>> first, state = na4(r[:2])
    >>> last, state = na4(r[2], state=state)
    >>> bool(np.allclose(np.r_[first, last], na4(r)[0])), state.runs
    (True, 3)
    """
    return _history_kurtosis(_signal(residuals, "residuals", ndim=(1, 2)), state)


def nb4(
    envelopes: ArrayLike, *, state: VarianceHistory | None = None
) -> tuple[FloatArray, VarianceHistory]:
    """NB4 (Zakrajsek 1994): NA4 applied to the mesh-band envelope (:func:`mesh_envelope`).

    ``NB4_M = m_4(s_M) / [(1/M) sum_{j=1}^{M} m_2(s_j)]^2`` with ``s_j`` the envelope of
    the TSA band-passed around the mesh fundamental; sensitive to the transient load
    fluctuations a damaged tooth causes. Parameters and returns as :func:`na4`.
    """
    return _history_kurtosis(_signal(envelopes, "envelopes", ndim=(1, 2)), state)


def condition_indicators(
    tsa: ArrayLike,
    *,
    teeth: int,
    samples_per_rev: int,
    shaft_harmonics: int = DEFAULT_SHAFT_HARMONICS,
    sidebands: int = DEFAULT_SIDEBANDS,
    envelope_halfwidth: int | None = None,
    state: IndicatorState | None = None,
) -> tuple[dict[str, float], IndicatorState]:
    """The whole indicator set for one TSA (one run), continuing the NA4/NB4 history.

    Equal to the individual functions' results (to round-off), but the TSA is validated and
    transformed once: every signal and amplitude comes from one ``rfft``.

    Parameters
    ----------
    tsa : array_like, shape (samples_per_rev,)
        Time-synchronous average of the run (:func:`tsa`).
    teeth : int
        Number of teeth (mesh order).
    samples_per_rev : int
        Samples per revolution; must equal ``len(tsa)``.
    shaft_harmonics, sidebands
        As in :func:`difference_signal`.
    envelope_halfwidth : int, optional
        Band half-width of :func:`mesh_envelope` for NB4.
    state : IndicatorState, optional
        State returned for the previous run; default: start of a run history.

    Returns
    -------
    indicators : dict[str, float]
        ``rms`` (units of ``tsa``) and the dimensionless ``kurtosis``, ``crest_factor``,
        ``fm0``, ``fm4``, ``m6a``, ``m8a``, ``energy_ratio``, ``na4``, ``nb4``,
        ``sideband_level_factor`` (definitions in the module docstring).
    state : IndicatorState
        State to pass with the next run.

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.gear_metrics import condition_indicators
    >>> theta = 2 * np.pi * np.arange(512) / 512
    >>> ci, state = condition_indicators(np.cos(16 * theta), teeth=16, samples_per_rev=512)
    >>> round(ci["kurtosis"], 6), round(ci["crest_factor"] ** 2, 6), round(ci["fm0"], 6)
    (1.5, 2.0, 2.0)
    """
    x = _signal(tsa, "tsa")
    spr = _int_option("samples_per_rev", samples_per_rev, 1)
    if spr != x.size:
        raise ValueError(f"Parameter {samples_per_rev=} does not match len(tsa)={x.size}!")
    teeth = _teeth(teeth, spr)
    split = _split_weights(
        spr,
        teeth,
        _int_option("shaft_harmonics", shaft_harmonics, 0),
        _int_option("sidebands", sidebands, 0),
    )
    envelope_weights = _envelope_weights(spr, teeth, _halfwidth(envelope_halfwidth, teeth))
    state = IndicatorState() if state is None else state
    spectrum = sp_fft.rfft(x)
    regular, residual, difference = _order_filter(spectrum, split, spr)
    na4_values, na4_state = _history_kurtosis(residual, state.na4)
    nb4_values, nb4_state = _history_kurtosis(_envelope(spectrum, envelope_weights, spr), state.nb4)
    fm4_value, m6a_value, m8a_value = _normalised_moments(difference, 8)
    indicators = {
        "rms": _rms(x),
        "kurtosis": _normalised_moments(x, 4)[0],
        "crest_factor": _crest_factor(x),
        "fm0": _fm0(x, spectrum, teeth),
        "fm4": fm4_value,
        "m6a": m6a_value,
        "m8a": m8a_value,
        "energy_ratio": _energy_ratio(difference, regular),
        "na4": float(na4_values[0]),
        "nb4": float(nb4_values[0]),
        "sideband_level_factor": _sideband_level_factor(x, spectrum, teeth),
    }
    return indicators, IndicatorState(na4_state, nb4_state)
