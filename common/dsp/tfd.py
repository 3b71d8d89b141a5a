r"""Quadratic and fourth-order time-frequency distributions (report section 5).

Public kernels: :func:`wvd` (eq. 5.1), :func:`pwvd` (eq. 5.3), :func:`spwvd`,
:func:`choi_williams` and :func:`swt`, the sliced Wigner trispectrum (eqs 5.4-5.8).
All are pure numpy/scipy, vectorised over time and lag, and share one lag-kernel/FFT core.

Discrete convention
-------------------
The input ``x`` (length ``N``) is made analytic with :func:`scipy.signal.hilbert` when it
is real; complex input is used as given. With ``z`` the analytic signal, ``Nf = n_fbins``
and ``h`` the lag window (normalised so that ``h[0] = 1``), every bilinear kernel here is

.. math::

    \mathrm{TFR}[k, n] = \sum_{|m| \le L_n} w_m\, h[m]\, R[n, m]\, e^{-j 2\pi k m / N_f},
    \qquad R[n, m] = z[n+m]\, z^*[n-m],

where ``L_n = min(n, N-1-n, Lh, Nf//2)`` (signal edges, lag-window half-length ``Lh``,
number of bins), and ``w_m = 1/2`` for the lag ``|m| = Nf/2`` (even ``Nf``) whose ``+m`` and
``-m`` terms share the Nyquist bin, ``w_m = 1`` otherwise. The lag step is two samples, so
bin ``k`` is the frequency ``f[k] = k fs / (2 Nf)``, ``k = 0 .. Nf-1``, covering
``[0, fs/2)``: a tone of frequency ``f0`` peaks at bin ``2 Nf f0 / fs``. ``R`` is Hermitian in
``m`` and ``h`` enters only through its even part ``(h[m] + h[-m]) / 2``, so the
distribution is real; it is computed from the lags ``m >= 0`` with a real FFT. This is
the convention of the Time-Frequency Toolbox (``tfrwv``, ``tfrpwv``, ``tfrspwv``,
``tfrcw``) and of its Python port ``tftb``, so results compare bin for bin with them
(``bench/tfd_speed.py`` does; tftb 0.2.0's ``smoothed_pseudo_wigner_ville`` has a lag
off-by-one error and the port has no ``tfrcw``). ``tfr`` is returned Fortran-ordered:
each time column is contiguous.

``hop`` computes only the columns ``n = 0, hop, 2 hop, ...``; the cost is proportional to
the number of columns, which is what a streaming monitor needs. The returned ``t`` is
``n / fs`` (seconds; sample indices for the default ``fs = 1``) and ``f`` is in Hz.

The columns are computed in blocks that fit a core's cache: a block's lag products (strided
views of the zero-padded signal, no index gathers) are formed only up to that block's
longest lag support ``max L_n`` -- short in the edge blocks -- then transformed and written
straight into their columns of the result. ``workers`` threads share the blocks.

Marginals of the discrete WVD
-----------------------------
* Frequency sum, every column: ``sum_k WVD[k, n] = Nf |z[n]|^2`` exactly (only the lag
  ``m = 0`` survives the sum over the ``Nf`` bins). The same holds for :func:`pwvd` and
  :func:`choi_williams`; for :func:`spwvd` ``|z|^2`` is replaced by its time-smoothed value.
* Time sum, every bin, provided no lag is cut by ``Nf`` (``n_fbins >= N`` suffices):
  ``sum_n WVD[k, n] = (|Z(f_k)|^2 + |Z(f_k + 1/2)|^2) / 2`` with ``Z`` the DTFT of ``z``
  and ``f_k = k / (2 Nf)`` cycles/sample, i.e. ``Z(f_k)`` is bin ``k`` of the length-``2 Nf``
  DFT of ``z``. The second term is the negative-frequency half of the spectrum, small for
  an analytic signal; it comes from the lag step of two samples (the sum over time gives
  the autocorrelation at even lags only).

References
----------
.. [1] T. A. C. M. Claasen and W. F. G. Mecklenbräuker, "The Wigner distribution - a tool
       for time-frequency signal analysis", Philips J. Res. 35, 1980.
.. [2] H.-I. Choi and W. J. Williams, "Improved time-frequency representation of
       multicomponent signals using exponential kernels", IEEE Trans. ASSP 37(6), 1989.
.. [3] F. Auger, P. Flandrin, P. Gonçalvès and O. Lemoine, Time-Frequency Toolbox for
       Matlab, CNRS / Rice University, 1996 (``tfrwv``, ``tfrpwv``, ``tfrspwv``, ``tfrcw``).
.. [4] J. R. Fonollosa and C. L. Nikias, "Wigner higher order moment spectra: definition,
       properties, computation and application to transient signal analysis", IEEE Trans.
       Signal Processing 41(1), 1993.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sp_fft

from meshguard.common.arrays import ComplexArray, FloatArray

__all__ = ["choi_williams", "pwvd", "spwvd", "swt", "wvd"]

IntArray = NDArray[np.intp]
TFRResult = tuple[FloatArray, FloatArray, FloatArray]


# --------------------------------------------------------------------------------------
# Argument validation
# --------------------------------------------------------------------------------------
def analytic(x: ArrayLike) -> ComplexArray:
    """Return ``x`` as a complex analytic signal (Hilbert transform of real input)."""
    arr = np.asarray(x)
    if arr.ndim != 1 or arr.size < 1:
        raise ValueError(f"Parameter x must be a non-empty 1-D array, got shape {arr.shape}!")
    if not (np.issubdtype(arr.dtype, np.number) and np.all(np.isfinite(arr))):
        raise ValueError("Parameter x must contain finite numbers only!")
    if np.iscomplexobj(arr):
        return arr.astype(np.complex128)
    # the FFT Hilbert transform (as scipy.signal.hilbert, without importing scipy.signal:
    # 0.7 s of every monitor's start-up): positive frequencies doubled, negative ones zeroed
    n = arr.size
    gain = np.zeros(n)
    gain[0] = 1.0
    gain[1:(n + 1) // 2] = 2.0
    if n % 2 == 0:
        gain[n // 2] = 1.0
    return np.asarray(sp_fft.ifft(sp_fft.fft(arr.astype(np.float64)) * gain),
                      dtype=np.complex128)


def _convolve_same(a: ComplexArray, kernel: FloatArray) -> ComplexArray:
    """``a`` (N, M) convolved with ``kernel`` (P, 1 or M) along axis 0, the central N rows
    (``scipy.signal.fftconvolve(a, kernel, mode="same", axes=0)``)."""
    n, p = a.shape[0], kernel.shape[0]
    size = sp_fft.next_fast_len(n + p - 1)
    full = sp_fft.ifft(sp_fft.fft(a, size, axis=0) * sp_fft.fft(kernel, size, axis=0), axis=0)
    start = (p - 1) // 2
    return np.asarray(full[start:start + n], dtype=np.complex128)


def _positive_int(name: str, value: object, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"Parameter {name}={value!r} is not an integer >= {minimum}!")
    return int(value)


def _common_options(
    n: int, hop: int, n_fbins: int | None, fs: float, workers: int
) -> tuple[int, int, float, IntArray, int]:
    """Validate the options; return ``(hop, Nf, fs, column sample indices, workers)``."""
    hop = _positive_int("hop", hop)
    nf = n if n_fbins is None else _positive_int("n_fbins", n_fbins)
    if not (isinstance(fs, int | float | np.floating) and np.isfinite(fs) and fs > 0):
        raise ValueError(f"Parameter {fs=} is not a finite number > 0!")
    workers = _positive_int("workers", workers)
    return hop, nf, float(fs), np.arange(0, n, hop, dtype=np.intp), workers


def _odd_window(name: str, window: int | ArrayLike | None, default_length: int) -> FloatArray:
    """Resolve a window spec: ``None`` (Hamming of the default length), an odd int length
    (symmetric Hamming), or an explicit real 1-D array of odd length."""
    if window is None:
        window = default_length + 1 - default_length % 2
    if isinstance(window, int | np.integer) and not isinstance(window, bool):
        if window < 1 or window % 2 == 0:
            raise ValueError(f"Parameter {name}={window!r} is not an odd integer >= 1!")
        return np.hamming(int(window))  # symmetric Hamming, same as scipy's sym=True
    arr = np.asarray(window)
    if arr.ndim != 1 or arr.size % 2 == 0 or np.iscomplexobj(arr):
        raise ValueError(
            f"Parameter {name} must be an odd int or a real 1-D array of odd length, "
            f"got shape {arr.shape} and dtype {arr.dtype}!"
        )
    if not (np.issubdtype(arr.dtype, np.number) and np.all(np.isfinite(arr))):
        raise ValueError(f"Parameter {name} must contain finite numbers only!")
    return arr.astype(np.float64)


def _time_window(window: int | ArrayLike | None, n_fbins: int) -> FloatArray:
    """Time-smoothing window ``g``: odd length, non-negative, positive sum."""
    g = _odd_window("time_window", window, n_fbins // 10)
    if np.any(g < 0) or g.sum() <= 0:
        raise ValueError("Parameter time_window must be non-negative with a positive sum!")
    return g


def _lag_half_window(window: int | ArrayLike | None, n_fbins: int) -> FloatArray:
    """Even part of the lag window for lags ``m = 0 .. Lh``, normalised to ``h[0] = 1``."""
    h = _odd_window("window", window, n_fbins // 4)
    lh = h.size // 2
    if h[lh] == 0:
        raise ValueError("Parameter window has a zero centre sample; it cannot be normalised!")
    return (h[lh:] + h[lh::-1]) / (2.0 * h[lh])


def _sigma(sigma: float) -> float:
    if not (isinstance(sigma, int | float | np.floating) and np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"Parameter {sigma=} is not a finite number > 0!")
    return float(sigma)


# --------------------------------------------------------------------------------------
# Shared lag-kernel / FFT core
# --------------------------------------------------------------------------------------
def _padded(z: ComplexArray, before: int, after: int) -> ComplexArray:
    """``z`` with ``before`` zeros in front and ``after`` zeros behind."""
    zp = np.zeros(before + z.size + after, dtype=np.complex128)
    zp[before : before + z.size] = z
    return zp


def _lag_products(
    zp: ComplexArray, zp_conj: ComplexArray, origin: int, first: int, step: int,
    out: ComplexArray,
) -> ComplexArray:
    """Fill ``out[c, t, m] = z[n - m] * conj(z[n + m])`` (that is ``R[n, -m]``) at
    ``n = first + c step - t``, where ``zp`` (and its conjugate ``zp_conj``) is ``z``
    zero-padded with ``z[0]`` at index ``origin``, far enough for every index to stay inside.

    Both factors are strided views of the padded signal (no gather), so writing ``out`` is
    the only pass over memory.
    """
    itemsize = zp.itemsize
    offset = (origin + first) * itemsize  # element n = first of z
    strides = (step * itemsize, -itemsize)
    ahead: ComplexArray = np.ndarray(  # conj(z[first + c step - t + m])
        out.shape, np.complex128, zp_conj, offset, (*strides, itemsize)
    )
    behind: ComplexArray = np.ndarray(  # z[first + c step - t - m]
        out.shape, np.complex128, zp, offset, (*strides, -itemsize)
    )
    return np.multiply(ahead, behind, out=out)


def _reversed_kernel(
    z: ComplexArray,
    first: int,
    step: int,
    max_lag: int,
    out: ComplexArray,
) -> ComplexArray:
    """:func:`_lag_products` of ``z`` into ``out`` of shape ``(columns, taps, max_lag + 1)``.

    Samples outside ``z`` count as zero, which enforces the edge limit on the lag.
    """
    count, taps = out.shape[0], out.shape[1]
    lowest, highest = first - (taps - 1), first + step * (count - 1)
    before = max_lag + max(0, -lowest)
    zp = _padded(z, before, max(0, highest + 1 - z.size) + max_lag)
    return _lag_products(zp, zp.conj(), before, first, step, out)


def _max_lag(half_window: FloatArray | None, n_fbins: int, n: int) -> int:
    """Largest lag that can contribute: window, number of bins and signal length."""
    window_limit = n if half_window is None else half_window.size - 1
    return min(window_limit, n_fbins // 2, (n - 1) // 2)


def _use_direct_smoothing(n_columns: int, n_taps: int, n_samples: int) -> bool:
    """Direct time smoothing of the requested columns is cheaper (and no larger in
    memory) than FFT-convolving every column when ``columns x taps <= samples``."""
    return n_columns * n_taps <= n_samples


def _smoothed_kernel(
    z: ComplexArray, hop: int, max_lag: int, kernel: FloatArray, out: ComplexArray
) -> None:
    r"""Fill ``out[c, m]`` with the time-smoothed kernel at lag ``-m``, ``n = c hop``:

    ``sum_p G[p, m] z[n-p-m] z*[n-p+m] / sum_{p valid} G[p, m]``,  ``|p| <= Lg``,

    renormalised over the taps ``p`` for which both samples lie inside ``z`` (zero where
    none is). ``kernel`` is ``G`` of shape ``(2 Lg + 1, 1 or max_lag + 1)``.
    """
    count, n_taps, lg = out.shape[0], kernel.shape[0], kernel.shape[0] // 2
    g = np.broadcast_to(kernel, (n_taps, max_lag + 1))
    if _use_direct_smoothing(count, n_taps, z.size):
        q = np.empty((count, n_taps, max_lag + 1), dtype=np.complex128)
        np.einsum("cpm,pm->cm", _reversed_kernel(z, lg, hop, max_lag, q), g, out=out)
    else:
        q = np.empty((z.size, 1, max_lag + 1), dtype=np.complex128)
        _reversed_kernel(z, 0, 1, max_lag, q)
        out[...] = _convolve_same(q[:, 0], kernel)[::hop]
    # Sum of G over the valid taps  p in [n + m - (N-1), n - m] ∩ [-Lg, Lg].
    centres = hop * np.arange(count)[:, None]
    lags = np.arange(max_lag + 1)
    hi = np.clip(centres - lags, -lg - 1, lg)
    lo = np.clip(centres + lags - (z.size - 1), -lg, lg + 1)
    cum = np.concatenate([np.zeros((1, max_lag + 1)), np.cumsum(g, axis=0)])
    den = np.where(hi >= lo, cum[hi + lg + 1, lags] - cum[lo + lg, lags], 0.0)
    out *= np.divide(1.0, den, out=np.zeros_like(den), where=den != 0)


# A block of columns is filled and transformed while it stays in a core's L2 cache (about
# 1 MiB here: the half spectrum, 16 B per lag, and the real column, 8 B per bin).
_BLOCK_BYTES = 1 << 20

# (first column, end column) -> (that block's lag spectrum R[n, -m] for m = 0 .. Nf/2,
# number of leading lags that may be non-zero; the rest must be zero)
BlockFill = Callable[[int, int], tuple[ComplexArray, int]]


def _column_blocks(count: int, n_fbins: int) -> list[tuple[int, int]]:
    size = max(1, _BLOCK_BYTES // (32 * (n_fbins // 2 + 1)))
    return [(c, min(c + size, count)) for c in range(0, count, size)]


@cache
def _executor(workers: int) -> ThreadPoolExecutor:
    """One pool per worker count, made on first use and kept for the process (numpy's
    products and scipy's FFTs release the GIL, so the blocks run in parallel)."""
    return ThreadPoolExecutor(workers, thread_name_prefix="tfd")


def _lag_fft(
    fill: BlockFill,
    count: int,
    half_window: FloatArray | None,
    n_fbins: int,
    workers: int,
) -> FloatArray:
    """Lag DFT of the columns ``spectrum[c, m] = R[n_c, -m]`` that ``fill`` gives block by
    block; returns ``(Nf, count)``, Fortran-ordered, each column written once in place.

    ``R`` is Hermitian in ``m``, so ``sum_m h[m] R[n, m] e^{-j 2 pi k m / Nf}`` is real and
    equals the unscaled inverse real FFT of ``h[m] R[n, -m]``, ``m >= 0``. The real FFT
    keeps only the real part of the Nyquist lag: the ``w_m = 1/2`` rule of the module
    docstring. The blocks' spectra are overwritten. With ``workers > 1`` the blocks are
    shared among that many threads.
    """
    tfr: FloatArray = np.empty((n_fbins, count), order="F")
    columns = tfr.T  # C-ordered view: row c is column c of tfr

    def transform(block: tuple[int, int]) -> None:
        spectrum, n_lags = fill(*block)
        if half_window is not None:
            spectrum[:, :n_lags] *= half_window[:n_lags]
        columns[block[0] : block[1]] = sp_fft.irfft(spectrum, n=n_fbins, axis=-1,
                                                    norm="forward")

    blocks = _column_blocks(count, n_fbins)
    if workers == 1 or len(blocks) == 1:
        for block in blocks:
            transform(block)
    else:
        for _ in _executor(workers).map(transform, blocks):
            pass  # re-raises a worker's exception here
    return tfr


def _wigner(
    z: ComplexArray,
    step: int,
    count: int,
    half_window: FloatArray | None,
    n_fbins: int,
    workers: int,
) -> FloatArray:
    """(Pseudo) Wigner-Ville columns of ``z`` at ``n = 0, step, 2 step, ...``.

    Each block of columns forms its lag products only up to its own longest lag support
    ``max L_n`` (short near the signal's edges); the lags beyond stay zero.
    """
    lag = _max_lag(half_window, n_fbins, z.size)
    highest = step * (count - 1)
    zp = _padded(z, lag, max(0, highest + 1 - z.size) + lag)
    zp_conj = zp.conj()
    centres = step * np.arange(count)
    support = np.minimum(np.minimum(centres, z.size - 1 - centres), lag)

    def fill(first: int, end: int) -> tuple[ComplexArray, int]:
        n_lags = int(support[first:end].max()) + 1
        spectrum = np.zeros((end - first, n_fbins // 2 + 1), dtype=np.complex128)
        _lag_products(zp, zp_conj, lag, step * first, step, spectrum[:, None, :n_lags])
        return spectrum, n_lags

    return _lag_fft(fill, count, half_window, n_fbins, workers)


def _axes(columns: IntArray, n_fbins: int, fs: float) -> tuple[FloatArray, FloatArray]:
    t: FloatArray = np.asarray(columns / fs, dtype=np.float64)
    f: FloatArray = np.arange(n_fbins, dtype=np.float64) * (fs / (2.0 * n_fbins))
    return t, f


def _smoothed(
    x: ArrayLike,
    window: int | ArrayLike | None,
    time_window: int | ArrayLike | None,
    sigma: float | None,
    hop: int,
    n_fbins: int | None,
    fs: float,
    workers: int,
) -> TFRResult:
    """Shared body of :func:`spwvd` (``sigma is None``) and :func:`choi_williams`."""
    sigma = None if sigma is None else _sigma(sigma)
    z = analytic(x)
    hop, nf, fs, cols, workers = _common_options(z.size, hop, n_fbins, fs, workers)
    h = _lag_half_window(window, nf)
    g = _time_window(time_window, nf)
    lag = _max_lag(h, nf, z.size)
    if sigma is None:
        kernel = g[:, None]
    else:
        taps = np.arange(g.size, dtype=np.float64) - g.size // 2
        lags = np.arange(1, lag + 1, dtype=np.float64)
        kernel = np.empty((g.size, lag + 1))
        kernel[:, 0] = taps == 0  # lag 0: the limit of the Gaussian is an impulse
        kernel[:, 1:] = g[:, None] * np.exp(-sigma * (taps[:, None] / (4.0 * lags)) ** 2)
    spectrum = np.zeros((cols.size, nf // 2 + 1), dtype=np.complex128)
    _smoothed_kernel(z, hop, lag, kernel, spectrum[:, : lag + 1])

    def fill(first: int, end: int) -> tuple[ComplexArray, int]:
        return spectrum[first:end], lag + 1

    return (_lag_fft(fill, cols.size, h, nf, workers), *_axes(cols, nf, fs))


# --------------------------------------------------------------------------------------
# Public kernels
# --------------------------------------------------------------------------------------
def wvd(
    x: ArrayLike,
    *,
    hop: int = 1,
    n_fbins: int | None = None,
    fs: float = 1.0,
    workers: int = 1,
) -> TFRResult:
    r"""Wigner-Ville distribution (eq. 5.1), discretised as in the module docstring.

    ``WVD[k, n] = sum_{|m| <= L_n} w_m z[n+m] z*[n-m] exp(-j 2 pi k m / Nf)`` with
    ``L_n = min(n, N-1-n, Nf//2)`` (no lag window), identical to tftb's
    ``WignerVilleDistribution`` for ``n_fbins = N``.

    Parameters
    ----------
    x : array_like, shape (N,)
        Signal, real (made analytic with :func:`scipy.signal.hilbert`) or analytic.
    hop : int, default 1
        Compute only the columns ``n = 0, hop, 2 hop, ...`` (cost proportional).
    n_fbins : int, optional
        Number of frequency bins ``Nf`` (lag-DFT length); default ``N``.
    fs : float, default 1.0
        Sampling frequency in Hz; sets the units of ``t`` (s) and ``f`` (Hz).
    workers : int, default 1
        Threads sharing the blocks of columns (products and FFTs release the GIL); the
        result does not depend on it.

    Returns
    -------
    tfr : ndarray, shape (Nf, ceil(N / hop))
        Real distribution, frequency x time, in units of ``|x|^2``.
    t : ndarray
        Column times ``n / fs`` in s.
    f : ndarray
        Bin frequencies ``k fs / (2 Nf)`` in Hz.

    Notes
    -----
    ``tfr.sum(axis=0) == Nf * |z|**2`` exactly; with ``hop = 1`` and ``n_fbins >= N``,
    ``tfr.sum(axis=1)`` is the spectrum at even lags (module docstring).

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.tfd import wvd
    >>> z = np.exp(2j * np.pi * 0.125 * np.arange(64))
    >>> tfr, t, f = wvd(z)
    >>> float(f[np.argmax(tfr[:, 32])])
    0.125
    """
    z = analytic(x)
    hop, nf, fs, cols, workers = _common_options(z.size, hop, n_fbins, fs, workers)
    return (_wigner(z, hop, cols.size, None, nf, workers), *_axes(cols, nf, fs))


def pwvd(
    x: ArrayLike,
    *,
    window: int | ArrayLike | None = None,
    hop: int = 1,
    n_fbins: int | None = None,
    fs: float = 1.0,
    workers: int = 1,
) -> TFRResult:
    r"""Pseudo Wigner-Ville distribution (eq. 5.3): the WVD with a lag window ``h``.

    ``PWVD[k, n] = sum_{|m| <= L_n} w_m h[m] z[n+m] z*[n-m] exp(-j 2 pi k m / Nf)``,
    ``L_n = min(n, N-1-n, Lh, Nf//2)``, as tftb's ``PseudoWignerVilleDistribution``.

    Parameters
    ----------
    x : array_like, shape (N,)
        Signal, real (made analytic) or analytic.
    window : int or array_like, optional
        Lag window ``h`` (called the frequency-smoothing window in tftb): an odd length
        for a symmetric Hamming window, or an odd-length real array centred on lag 0.
        Default: Hamming of length ``n_fbins // 4`` rounded up to odd (tftb's default). It
        is normalised to ``h[0] = 1`` and only its even part matters.
    hop, n_fbins, fs, workers
        As in :func:`wvd`.

    Returns
    -------
    tfr, t, f
        As in :func:`wvd`.

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.tfd import pwvd
    >>> tfr, t, f = pwvd(np.cos(2 * np.pi * 0.25 * np.arange(256)), hop=32)
    >>> tfr.shape, float(f[np.argmax(tfr[:, 4])])
    ((256, 8), 0.25)
    """
    z = analytic(x)
    hop, nf, fs, cols, workers = _common_options(z.size, hop, n_fbins, fs, workers)
    h = _lag_half_window(window, nf)
    return (_wigner(z, hop, cols.size, h, nf, workers), *_axes(cols, nf, fs))


def spwvd(
    x: ArrayLike,
    *,
    window: int | ArrayLike | None = None,
    time_window: int | ArrayLike | None = None,
    hop: int = 1,
    n_fbins: int | None = None,
    fs: float = 1.0,
    workers: int = 1,
) -> TFRResult:
    r"""Smoothed pseudo Wigner-Ville distribution (separable time and lag smoothing).

    The lag kernel of :func:`pwvd` is smoothed in time by ``g`` before the lag DFT,

    ``R[n, m] = sum_p g[p] z[n-p+m] z*[n-p-m] / sum_{p valid} g[p]``,  ``|p| <= Lg``,

    renormalised at every ``(n, m)`` over the taps ``p`` for which both samples lie inside
    the signal (tftb ``tfrspwv`` convention); ``R = 0`` when no tap is valid.

    Parameters
    ----------
    x : array_like, shape (N,)
        Signal, real (made analytic) or analytic.
    window : int or array_like, optional
        Lag window ``h``, as in :func:`pwvd` (default Hamming, ``n_fbins // 4`` -> odd).
    time_window : int or array_like, optional
        Time-smoothing window ``g`` (odd length, non-negative). Default: Hamming of length
        ``n_fbins // 10`` rounded up to odd (tftb's default). Its scale is irrelevant.
    hop, n_fbins, fs, workers
        As in :func:`wvd`.

    Returns
    -------
    tfr, t, f
        As in :func:`wvd`.

    Notes
    -----
    The Nyquist lag ``Nf/2`` is only reached when ``Lh >= Nf/2``; there tftb keeps it only
    in columns where the unsmoothed product exists, whereas here every valid tap counts
    (same for :func:`choi_williams`). Elsewhere the two agree to round-off.

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.tfd import spwvd
    >>> z = np.exp(2j * np.pi * 0.25 * np.arange(128))
    >>> tfr, t, f = spwvd(z, hop=16)
    >>> float(f[np.argmax(tfr[:, 4])])
    0.25
    """
    return _smoothed(x, window, time_window, None, hop, n_fbins, fs, workers)


def choi_williams(
    x: ArrayLike,
    *,
    sigma: float = 1.0,
    window: int | ArrayLike | None = None,
    time_window: int | ArrayLike | None = None,
    hop: int = 1,
    n_fbins: int | None = None,
    fs: float = 1.0,
    workers: int = 1,
) -> TFRResult:
    r"""Choi-Williams distribution [2]_ in the windowed form of tftb's ``tfrcw``.

    As :func:`spwvd`, but the time-smoothing kernel depends on the lag through the
    Choi-Williams exponential kernel ``exp(-sigma p^2 / (16 m^2))`` (continuous form
    ``sqrt(sigma / (4 pi)) / |tau| exp(-sigma mu^2 / (4 tau^2))`` with ``tau = 2m``):

    ``R[n, m] = sum_p G[p, m] z[n-p+m] z*[n-p-m] / sum_{p valid} G[p, m]``,
    ``G[p, m] = g[p] exp(-sigma p^2 / (16 m^2))``,

    renormalised over the valid taps at every ``(n, m)``; at ``m = 0`` the kernel is its
    limit, a unit impulse, so ``R[n, 0] = |z[n]|^2``. This matches the Time-Frequency
    Toolbox ``tfrcw`` (its C implementation ``cw.c``); tftb 0.2.0's Python port has no
    Choi-Williams distribution. Small ``sigma`` suppresses cross-terms more (and blurs).

    Parameters
    ----------
    x : array_like, shape (N,)
        Signal, real (made analytic) or analytic.
    sigma : float, default 1.0
        Kernel width parameter (dimensionless, > 0); ``sigma -> inf`` tends to :func:`spwvd`.
    window, time_window
        Lag window ``h`` and time window ``g``, as in :func:`spwvd`.
    hop, n_fbins, fs, workers
        As in :func:`wvd`.

    Returns
    -------
    tfr, t, f
        As in :func:`wvd`.

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.tfd import choi_williams
    >>> z = np.exp(2j * np.pi * 0.125 * np.arange(128))
    >>> tfr, t, f = choi_williams(z, sigma=0.5, hop=64)
    >>> float(f[np.argmax(tfr[:, 1])])
    0.125
    """
    return _smoothed(x, window, time_window, sigma, hop, n_fbins, fs, workers)


def swt(
    x: ArrayLike,
    *,
    window: int | ArrayLike | None = None,
    hop: int = 1,
    n_fbins: int | None = None,
    fs: float = 1.0,
    workers: int = 1,
) -> TFRResult:
    r"""Sliced Wigner trispectrum (eqs 5.4-5.8 on the slice ``w1 = -w2 = w3 = w``).

    Computed as the Wigner-Ville distribution of the linear self-convolution
    ``y = z * z`` (length ``2N - 1``) at the even time indices ``2n``:

    ``SWT[k, n] = sum_{|m| <= L_n} w_m h[m] y[2n+m] y*[2n-m] exp(-j 2 pi k m / Nf)``,

    ``L_n = min(2n, 2N-2-2n, Lh, Nf//2)``. A tone at ``f0`` peaks at ``f0`` (not ``2 f0``, as
    the different lag product ``z^2[n+m] z*^2[n-m]`` would give).

    Parameters
    ----------
    x : array_like, shape (N,)
        Signal, real (made analytic) or analytic.
    window : int or array_like, optional
        Lag window ``h`` on the lag ``m`` of ``y`` (odd int for Hamming, or an odd-length
        real array), normalised to ``h[0] = 1``. Default ``None``: no lag window, lags
        limited only by the signal and ``n_fbins`` -- the SWT of eq. 5.7 itself. The lags
        of ``y`` reach ``N - 1``, so the untruncated SWT needs ``n_fbins >= 2N - 1``.
    hop, n_fbins, fs, workers
        As in :func:`wvd`; column ``n`` is at time ``n / fs`` of ``x``.

    Returns
    -------
    tfr, t, f
        As in :func:`wvd`; ``tfr`` is in units of ``|x|^4``.

    Notes
    -----
    *Derivation.* With ``tau = (tau1 + tau2 + tau3) / 4`` (eqs 5.6, 5.8) the four arguments
    of eq. 5.7, ``u0 = t - tau``, ``ui = t - tau + taui``, satisfy ``u0 + u1 + u2 + u3 = 4t``,
    and on the slice the phase is ``w (tau1 - tau2 + tau3) = w (u1 + u3 - u0 - u2)``.
    Sampling eq. 5.7 on the lattice where all ``ui`` are integers (``taui`` integer,
    ``tau1 + tau2 + tau3 = 0 mod 4``; its constant Jacobian 4 is dropped) gives, at
    ``t = n``,

    ``SWT[n, w] = sum_{u1,u2,u3} z*[u0] z[u1] z*[u2] z[u3] exp(-j w (u1 + u3 - u0 - u2))``.

    Grouping the terms by ``u1 + u3 = 2n + m`` and ``u0 + u2 = 2n - m`` turns the sums over
    the pairs into self-convolutions, ``sum_{u1} z[u1] z[2n+m-u1] = y[2n+m]``, so

    ``SWT[n, w] = sum_m y[2n+m] y*[2n-m] exp(-j 2 w m)``,

    the discrete WVD of ``y`` at time ``2n``; ``2 w m = 2 pi k m / Nf`` puts bin ``k`` at
    ``k fs / (2 Nf)``, the axis of :func:`wvd`. In continuous time the same substitution
    gives ``SWT(t, w) = 2 W_y(2t, w)`` with ``Y = S^2`` (the classic HOSA-toolbox
    algorithm [4]_). Properties: time-shift covariant (``y`` shifts twice as far),
    ``SWT[a z] = |a|^4 SWT[z]``, and, without window and with ``n_fbins >= 2N - 1``, the
    time marginal is exactly

    ``sum_n SWT[k, n] = (|Y(f)|^2 + |Y(f+1/2)|^2 + 2 Re Y(f-1/4) Y*(f+1/4)) / 4``,

    ``f = k / (2 Nf)``, ``Y(f) = Z(f)^2``: for an analytic ``z`` (negligible energy at
    negative frequencies) this is ``|Z(f)|^4 / 4``, the fourth-order analogue of the
    WVD's ``|Z(f)|^2 / 2`` (the even time samples carry half of the WVD of ``y``).

    Examples
    --------
    >>> import numpy as np
    >>> from meshguard.common.dsp.tfd import swt
    >>> z = np.exp(2j * np.pi * 0.125 * np.arange(64))
    >>> tfr, t, f = swt(z, window=31)
    >>> float(f[np.argmax(tfr[:, 32])])
    0.125
    """
    z = analytic(x)
    hop, nf, fs, cols, workers = _common_options(z.size, hop, n_fbins, fs, workers)
    h = None if window is None else _lag_half_window(window, nf)
    n_fft = sp_fft.next_fast_len(2 * z.size - 1)
    y = sp_fft.ifft(sp_fft.fft(z, n_fft) ** 2)[: 2 * z.size - 1]  # linear z * z
    return (_wigner(y, 2 * hop, cols.size, h, nf, workers), *_axes(cols, nf, fs))
