r"""Order tracking: resampling time-domain samples to the angle domain.

Every output revolution holds exactly ``samples_per_rev`` samples, sample ``k`` of revolution
``r`` at shaft angle ``θ = r + k / samples_per_rev`` (in revolutions), whatever the speed.
Three ways to know the shaft angle ``θ(t)``:

``tacho`` -- computed order tracking (Fyfe & Munck 1997)
    Rising edges of a tachometer channel through a Schmitt trigger, each edge time
    interpolated linearly between the two samples that straddle the threshold (sub-sample).
    Edge ``i`` is at ``θ = i / pulses_per_rev``; between edges the time ``t(θ)`` is a cubic
    spline through the edges. The pulse intervals are checked before anything is resampled:
    an interval far from the median of its neighbours is a missing pulse (too long) or an
    extra one (too short) -- a :class:`TachoPulseError` naming the time, never a silent shift
    of the angle -- and a speed outside ``[min_speed_rpm, max_speed_rpm]`` is a
    :class:`SpeedRangeError`.
``mesh`` -- tacho-less, from the gear's own vibration (Bonnardot, Randall & Antoni 2005)
    The reference channel is band-passed around the mesh order ``N`` at the nominal speed
    ``f0`` (positive frequencies ``N f0 ± bandwidth_orders · f0`` with raised-cosine edges,
    in one FFT of the whole signal, which gives the analytic signal directly); its unwrapped
    phase ``φ(t)`` is ``2π N θ(t)``. The reference channel is the one whose mesh-band
    envelope fades least (:func:`mesh_reference_channel`). The angle's zero is arbitrary
    (the mesh phase at the start); ``⌈2 / bandwidth_orders⌉`` revolutions at each end are
    dropped (the band-pass's ringing). A second pass (the residual phase of order ``N`` in
    the resampled signal) was tried and left out: it did not lower the angle error (0.084°
    rms before, 0.086° after, on the ±2 % wander of the tests). When the mesh line leaves
    the band or fades (analytic-signal envelope below ``min_envelope_ratio`` of its median,
    or the instantaneous frequency averaged over one revolution outside the band's flat
    part, ``N f0 ± 0.8 bandwidth_orders f0``) the
    tracker has lost
    the line: :class:`TrackingLostError` with the time.
``none`` -- constant nominal speed, ``θ = f0 t``.

Anti-aliasing. Resampling to ``samples_per_rev`` per revolution samples at
``samples_per_rev · f`` in time. When the slowest measured revolution makes that rate lower
than ``fs``, a linear-phase FIR low-pass (Kaiser, 60 dB, centred so it adds no delay) with
its stop band at ``samples_per_rev · f_min / 2`` (pass band to 80 % of it) runs before the
resampling; at a speed ``f`` the orders up to ``0.4 samples_per_rev · f_min / f`` pass
untouched. In ``mesh`` mode the same low-pass is a raised-cosine gain on the spectrum the
tracker has already computed (circular, harmless because the ends are dropped). The samples
between are read by 4-point (cubic) Lagrange interpolation.

Precision. In ``mesh`` mode the FFTs run in single precision (about twice as fast): the
round-off of the angle is below 10⁻⁸ rad and that of the low-passed samples 2·10⁻⁷ of
their rms (−134 dB, about a 22-bit ADC's quantisation).

Limits (measured with ``tests/test_order_tracking.py``'s signals: fs 6.4 kHz, 512 samples
per revolution, mesh order 16, noise at 30 % of the mesh amplitude):

* ``tacho``: the speed range is the caller's (at least 4 samples per pulse); a pulse interval
  more than ``max_pulse_change`` (20 %) off the median of the 5 around it is an error, so the
  speed may change by up to about 10 % from one pulse to the next. At 1 pulse/rev, a run-up
  from 300 to 900 rpm in 20 s (30 rpm/s) gives an angle error below 0.001°, per-revolution
  speeds within 3·10⁻⁶ and order 16 at 16.00 with phase coherence 0.9999 over 50
  revolutions; the same run-up in 2 s (300 rpm/s, 20 % per pulse at the start) still
  gives an angle error below 0.19°.
* ``mesh``: the revolution-averaged mesh frequency must stay in the band's flat part:
  ``N δ <= 0.8 bandwidth_orders`` for a speed deviation ``δ`` (fraction of ``f0``), i.e.
  ±2.5 % at N = 16 and ±1.25 % at N = 32 with the default 0.5-order band. Measured at
  N = 16, 600 rpm, a wander at 0.5 Hz: ±2 % → angle error ≤ 0.27°, coherence 0.9998;
  ±2.4 % → 0.61°, 0.998; ±2.6 % and beyond → :class:`TrackingLostError`. The wander may be
  fast: ±1 % at 1–4 Hz (0.1–0.4 orders) → ≤ 0.27°, ±0.2 % at 8 Hz → 0.37°. The real GFD
  gearbox (N = 32, 29.75 Hz; per-revolution speeds 1771–1797 rpm) puts its strongest line
  in orders 20–40 at 32.00 on every channel.
* Processing here is of whole signals (the mesh band-pass is one FFT of the recording; the
  tacho spline and the anti-alias filter see the whole signal): a replay computes the angle
  domain once and publishes it block by block. A live stream goes through
  :mod:`meshguard.common.dsp.order_stream`, which runs these functions on overlapping windows and
  carries the angle from one to the next. Throughput: ``bench/daq_speed.py``.

Exceptions::

    OrderTrackingError (ValueError)   bad parameters or a signal too short to track
    ├── TachoPulseError               missing or extra tacho pulses, no pulses at all
    ├── SpeedRangeError               a measured speed outside the tracker's range
    └── TrackingLostError             mesh tracking lost the mesh line

References
----------
.. [1] K. R. Fyfe and E. D. S. Munck, "Analysis of computed order tracking", Mechanical
       Systems and Signal Processing 11(2), 187–205, 1997.
.. [2] F. Bonnardot, M. El Badaoui, R. B. Randall, J. Danière and F. Guillet, "Use of the
       acceleration signal of a gearbox in order to perform angular resampling (with
       limited speed fluctuation)", Mechanical Systems and Signal Processing 19(4),
       766–785, 2005.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sp_fft
from scipy import signal as sp_signal
from scipy.interpolate import CubicSpline
from scipy.ndimage import median_filter

from meshguard.common.arrays import FloatArray
from meshguard.common.errors import MeshGuardError

__all__ = [
    "AngleDomain",
    "OrderTrackingError",
    "ShaftAngle",
    "SpeedRangeError",
    "TachoPulseError",
    "TrackingLostError",
    "angle_constant",
    "angle_from_mesh",
    "angle_from_tacho",
    "check_speeds",
    "mesh_reference_channel",
    "order_track",
    "read_revolutions",
    "resample_to_angle",
    "tacho_edges",
]

ComplexArray = NDArray[np.complexfloating[Any, Any]]  # complex64 or complex128
Mode = Literal["tacho", "mesh", "none"]
MODES: tuple[Mode, ...] = ("tacho", "mesh", "none")


class OrderTrackingError(MeshGuardError, ValueError):
    """A signal that cannot be brought to the angle domain as asked."""


class TachoPulseError(OrderTrackingError):
    """Missing or extra tachometer pulses (or none at all)."""


class SpeedRangeError(OrderTrackingError):
    """A measured shaft speed outside the tracker's range."""


class TrackingLostError(OrderTrackingError):
    """Mesh tracking lost the mesh line (it left the band or faded)."""


@dataclass(frozen=True)
class ShaftAngle:
    """Shaft angle as knots ``θ(t_i)``, both strictly increasing.

    Attributes
    ----------
    times_s : ndarray, shape (K,)
        Knot times from the first sample of the signal, s.
    angles_rev : ndarray, shape (K,)
        Shaft angle at the knots, revolutions.
    interpolation : {"linear", "cubic"}
        How ``t(θ)`` runs between knots (dense knots: linear; tacho edges: cubic spline).
    """

    times_s: FloatArray
    angles_rev: FloatArray
    interpolation: Literal["linear", "cubic"] = "linear"

    def times_at(self, angles_rev: FloatArray) -> FloatArray:
        """Times (s) at which the shaft is at ``angles_rev`` (within the knots' span)."""
        if self.interpolation == "cubic":
            out: FloatArray = CubicSpline(self.angles_rev, self.times_s)(angles_rev)
            return out
        return np.interp(angles_rev, self.angles_rev, self.times_s)


@dataclass(frozen=True)
class AngleDomain:
    """Angle-domain samples: whole revolutions of ``samples_per_rev`` samples.

    Attributes
    ----------
    samples : ndarray, shape (C, R * samples_per_rev)
        Resampled channels, units of the input; sample ``k`` of revolution ``r`` is at shaft
        angle ``first_rev + r + k / samples_per_rev`` revolutions.
    samples_per_rev : int
    speed_rpm : ndarray, shape (R,)
        Mean shaft speed over each revolution, rpm.
    start_s : ndarray, shape (R,)
        Time of each revolution's first sample, s from the input's first sample.
    first_rev : int
        Shaft angle (whole revolutions) of the first output revolution.
    """

    samples: FloatArray
    samples_per_rev: int
    speed_rpm: FloatArray
    start_s: FloatArray
    first_rev: int

    @property
    def revolutions(self) -> int:
        """Number of whole revolutions ``R``."""
        return int(self.speed_rpm.size)

    def by_revolution(self) -> FloatArray:
        """The samples as ``(C, R, samples_per_rev)`` (a view)."""
        c = self.samples.shape[0]
        out: FloatArray = self.samples.reshape(c, self.revolutions, self.samples_per_rev)
        return out


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------
def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not (math.isfinite(value) and value > 0):
        raise OrderTrackingError(f"Parameter {name}={value!r} is not a finite number > 0!")
    return float(value)


def _int_at_least(name: str, value: int, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise OrderTrackingError(f"Parameter {name}={value!r} is not an integer >= {minimum}!")
    return int(value)


def _samples(x: ArrayLike, ndim: int) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != ndim or arr.shape[-1] < 8:
        raise OrderTrackingError(f"samples must be a {ndim}-D array of at least 8 samples, "
                                 f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise OrderTrackingError("samples contain NaN or infinity")
    return arr


def check_speeds(rpm: FloatArray, times_s: FloatArray, min_rpm: float | None,
                 max_rpm: float | None) -> None:
    """Raise :class:`SpeedRangeError` naming the first speed ``rpm[i]`` (at ``times_s[i]``,
    s) outside ``[min_rpm, max_rpm]`` (None: unbounded on that side)."""
    low = np.flatnonzero(rpm < min_rpm) if min_rpm is not None else np.empty(0, int)
    high = np.flatnonzero(rpm > max_rpm) if max_rpm is not None else np.empty(0, int)
    for where, what, limit in ((low, "below", min_rpm), (high, "above", max_rpm)):
        if where.size:
            i = where[0]
            raise SpeedRangeError(
                f"shaft speed {rpm[i]:.1f} rpm at t = {times_s[i]:.4f} s is {what} the "
                f"tracker's range ({limit:g} rpm); {where.size} interval(s) outside")


# --------------------------------------------------------------------------------------
# Shaft angle: tacho, mesh, constant
# --------------------------------------------------------------------------------------
def tacho_edges(tacho: ArrayLike, *, fs_hz: float, threshold: float | None = None,
                hysteresis: float = 0.2) -> FloatArray:
    """Times of the rising edges of a tachometer signal, s (sub-sample).

    Parameters
    ----------
    tacho : array_like, shape (N,)
        Tachometer samples (any unit).
    fs_hz : float
        Sample rate, Hz.
    threshold : float, optional
        Edge level; default halfway between the 1st and 99th percentiles.
    hysteresis : float
        Schmitt-trigger half-width as a fraction of that percentile range: a new edge needs
        the signal below ``threshold - hysteresis · range`` first (noise near the level makes
        no extra edges).

    Returns
    -------
    ndarray, shape (E,)
        Edge times from the first sample, s: where the line between the two samples that
        straddle ``threshold`` crosses it.
    """
    x = _samples(tacho, 1)
    fs = _positive("fs_hz", fs_hz)
    low_level, high_level = np.percentile(x, [1.0, 99.0])
    span = high_level - low_level
    if span <= 0:
        raise TachoPulseError("the tacho channel is constant: no pulses")
    level = 0.5 * (low_level + high_level) if threshold is None else float(threshold)
    hi, lo = level + hysteresis * span, level - hysteresis * span
    state = np.where(x >= hi, 1, np.where(x <= lo, 0, -1))
    known = np.flatnonzero(state >= 0)
    if known.size == 0:
        return np.empty(0)
    steps = np.flatnonzero(np.diff(state[known]) == 1) + 1
    rises = known[steps]  # first sample at or above hi after one at or below lo
    crossings = np.flatnonzero((x[:-1] < level) & (x[1:] >= level))
    idx = crossings[np.searchsorted(crossings, rises) - 1]
    frac = (level - x[idx]) / (x[idx + 1] - x[idx])
    out: FloatArray = (idx + frac) / fs
    return out


def angle_from_tacho(
    tacho: ArrayLike,
    *,
    fs_hz: float,
    pulses_per_rev: int = 1,
    min_speed_rpm: float,
    max_speed_rpm: float,
    max_pulse_change: float = 0.2,
    threshold: float | None = None,
) -> ShaftAngle:
    """Shaft angle from tachometer edges, checked for missing and extra pulses.

    Parameters
    ----------
    tacho : array_like, shape (N,)
        Tachometer channel.
    fs_hz : float
        Sample rate, Hz.
    pulses_per_rev : int
        Equally spaced pulses per shaft revolution.
    min_speed_rpm, max_speed_rpm : float
        The tracker's speed range, rpm; a pulse interval outside it raises
        :class:`SpeedRangeError`.
    max_pulse_change : float
        Largest relative difference of a pulse interval from the median of the 5 around it;
        beyond it the interval is reported as a missing (longer) or extra (shorter) pulse.
    threshold : float, optional
        Edge level (see :func:`tacho_edges`).

    Returns
    -------
    ShaftAngle
        Cubic knots: edge ``i`` at ``i / pulses_per_rev`` revolutions.
    """
    fs = _positive("fs_hz", fs_hz)
    ppr = _int_at_least("pulses_per_rev", pulses_per_rev, 1)
    _positive("min_speed_rpm", min_speed_rpm)
    if not max_speed_rpm > min_speed_rpm:
        raise OrderTrackingError(f"Parameter {max_speed_rpm=} is not > {min_speed_rpm=}!")
    if not 0 < max_pulse_change < 1:
        raise OrderTrackingError(f"Parameter {max_pulse_change=} is not in (0, 1)!")
    if 60 * fs / (max_speed_rpm * ppr) < 4:
        raise OrderTrackingError(
            f"at {max_speed_rpm:g} rpm and {ppr} pulses/rev a pulse lasts under 4 samples at "
            f"{fs:g} Hz: lower max_speed_rpm or pulses_per_rev")
    edges = tacho_edges(tacho, fs_hz=fs, threshold=threshold)
    if edges.size < 4:
        raise TachoPulseError(f"{edges.size} tacho edges: too few to track (at least 4)")
    intervals = np.diff(edges)
    typical = median_filter(intervals, size=5, mode="nearest")
    ratio = intervals / typical
    bad = np.flatnonzero(np.abs(ratio - 1) > max_pulse_change)
    if bad.size:
        i = bad[0]
        what = ("missing pulse(s)" if ratio[i] > 1 else "extra pulse")
        raise TachoPulseError(
            f"tacho: {what} near t = {edges[i]:.4f} s (interval {intervals[i] * 1e3:.3f} ms, "
            f"{ratio[i]:.2f}× its neighbours'); {bad.size} bad interval(s) -- check the "
            "sensor, the threshold and pulses_per_rev, or the speed changes faster than "
            f"{max_pulse_change:.0%} per pulse")
    check_speeds(60.0 / (ppr * intervals), edges[:-1], min_speed_rpm, max_speed_rpm)
    return ShaftAngle(times_s=edges, angles_rev=np.arange(edges.size) / ppr,
                      interpolation="cubic")


KNOTS_PER_REV = 64  # mesh tracking: angle knots per revolution (the phase is smooth)
MIN_ENVELOPE_RATIO = 0.05  # mesh tracking: the line is lost below this share of its median


@dataclass(frozen=True)
class _MeshBand:
    """The analytic signal of the mesh band, demodulated and decimated: at times
    ``times_s`` it is ``envelope · exp(j phase)``."""

    times_s: FloatArray
    phase: FloatArray  # unwrapped, rad
    envelope: FloatArray  # relative units


def _mesh_band(spectrum: ComplexArray, n: int, fs: float, centre: float,
               half: float, knot_rate: float) -> _MeshBand:
    """The band ``centre ± half`` Hz (raised-cosine edges over its outer fifth) of a signal of
    ``n`` samples from its ``rfft``, evaluated at about ``knot_rate`` points per second.

    The band's bins ``k`` go to a short array at ``(k - k0) mod L`` (``k0`` the centre bin);
    its inverse FFT times ``exp(2πj k0 m / L)`` is the analytic signal at ``t_m = m n / (L
    fs)``: the carrier is put back exactly in the phase (no full-length inverse FFT, no
    unwrapping of the fast carrier)."""
    k = np.arange(math.floor((centre - half) * n / fs), math.ceil((centre + half) * n / fs) + 1)
    k = k[(k > 0) & (k < spectrum.size)]
    taper = np.clip((1.0 - np.abs(k * fs / n - centre) / half) / 0.2, 0.0, 1.0)
    k0 = round(centre * n / fs)
    length = min(n, 1 << max(4, math.ceil(math.log2(max(n / fs * knot_rate, 4.0 * k.size)))))
    baseband = np.zeros(length, dtype=np.complex128)
    baseband[(k - k0) % length] = spectrum[k] * np.sin(0.5 * np.pi * taper) ** 2
    b = sp_fft.ifft(baseband)
    m = np.arange(length, dtype=np.float64)
    phase = 2 * np.pi * k0 * m / length + np.unwrap(np.angle(b))
    return _MeshBand(times_s=m * (n / (length * fs)), phase=np.asarray(phase, np.float64),
                     envelope=np.abs(b))


def angle_from_mesh(
    x: ArrayLike,
    *,
    fs_hz: float,
    mesh_order: int,
    nominal_speed_rpm: float,
    bandwidth_orders: float = 0.5,
    min_envelope_ratio: float = MIN_ENVELOPE_RATIO,
) -> ShaftAngle:
    """Shaft angle from the phase of the gear-mesh harmonic (no tachometer).

    Parameters
    ----------
    x : array_like, shape (N,)
        Reference channel: a vibration signal with a clear mesh line.
    fs_hz : float
        Sample rate, Hz.
    mesh_order : int
        Teeth of the gear on the tracked shaft (the mesh order ``N``).
    nominal_speed_rpm : float
        Nominal shaft speed, rpm: centre of the band.
    bandwidth_orders : float
        Band half-width in shaft orders (< 1: the shaft sidebands at ± 1 order stay out).
    min_envelope_ratio : float
        The mesh line counts as lost where its envelope falls below this fraction of its
        median.

    Returns
    -------
    ShaftAngle
        Linear knots at the samples (ends trimmed), angle zero at the mesh phase's zero.
    """
    arr = _samples(x, 1)
    fs = _positive("fs_hz", fs_hz)
    teeth = _int_at_least("mesh_order", mesh_order, 1)
    f0 = _positive("nominal_speed_rpm", nominal_speed_rpm) / 60.0
    _check_mesh(arr.size, fs=fs, teeth=teeth, f0=f0, bandwidth_orders=bandwidth_orders)
    return _mesh_angle(sp_fft.rfft(arr), arr.size, fs=fs, teeth=teeth, f0=f0,
                       bandwidth_orders=bandwidth_orders, min_envelope_ratio=min_envelope_ratio)


def _check_mesh(n: int, *, fs: float, teeth: int, f0: float, bandwidth_orders: float) -> None:
    if not 0 < bandwidth_orders < 1:
        raise OrderTrackingError(f"Parameter {bandwidth_orders=} is not in (0, 1)!")
    if (teeth + bandwidth_orders) * f0 >= fs / 2:
        raise OrderTrackingError(f"the mesh band {teeth * f0:g} Hz is above the Nyquist "
                                 f"frequency {fs / 2:g} Hz")
    if n <= 2 * math.ceil(2.0 / bandwidth_orders) * fs / f0 + 8:
        raise OrderTrackingError(f"{n} samples are too few for mesh tracking: it drops "
                                 f"{math.ceil(2.0 / bandwidth_orders)} revolutions at each end")


def _mesh_angle(spectrum: ComplexArray, n: int, *, fs: float, teeth: int, f0: float,
                bandwidth_orders: float, min_envelope_ratio: float) -> ShaftAngle:
    """:func:`angle_from_mesh` from the validated signal's ``rfft``."""
    centre, half = teeth * f0, bandwidth_orders * f0
    band = _mesh_band(spectrum, n, fs, centre, half, KNOTS_PER_REV * f0)
    trim_s = math.ceil(2.0 / bandwidth_orders) / f0
    keep = (band.times_s >= trim_s) & (band.times_s <= (n - 1) / fs - trim_s)
    times, phase, envelope = band.times_s[keep], band.phase[keep], band.envelope[keep]
    faded = np.flatnonzero(envelope < min_envelope_ratio * np.median(envelope))
    period = max(1, round(1.0 / (f0 * (times[1] - times[0]))))  # knots per revolution
    inst_hz = (phase[period:] - phase[:-period]) / (2 * np.pi * (times[period] - times[0]))
    astray = np.flatnonzero(np.abs(inst_hz - centre) > 0.8 * half)  # the band's flat part
    for where, why in ((faded, "the mesh line faded"), (astray, "the mesh frequency left the "
                                                        "band")):
        if where.size:
            raise TrackingLostError(
                f"mesh tracking lost at t = {times[where[0]]:.4f} s: {why} "
                f"({centre:g} ± {0.8 * half:g} Hz); the speed is outside {f0 * 60:g} "
                f"rpm × (1 ± {0.8 * bandwidth_orders / teeth:.2%}) or the channel has no mesh "
                "line")
    return ShaftAngle(times_s=times, angles_rev=phase / (2 * np.pi * teeth))


def angle_constant(n_samples: int, *, fs_hz: float, nominal_speed_rpm: float) -> ShaftAngle:
    """Shaft angle at a constant speed, ``θ = f0 t``, over ``n_samples`` samples."""
    fs = _positive("fs_hz", fs_hz)
    n = _int_at_least("n_samples", n_samples, 2)
    f0 = _positive("nominal_speed_rpm", nominal_speed_rpm) / 60.0
    end = (n - 1) / fs
    return ShaftAngle(times_s=np.array([0.0, end]), angles_rev=np.array([0.0, f0 * end]))


# --------------------------------------------------------------------------------------
# Resampling
# --------------------------------------------------------------------------------------
def _lowpass(samples: FloatArray, fs: float, stop_hz: float) -> FloatArray:
    """Zero-delay linear-phase FIR low-pass: pass to 0.8·stop_hz, 60 dB from stop_hz."""
    nyq = fs / 2
    taps, beta = sp_signal.kaiserord(60.0, 0.2 * stop_hz / nyq)
    taps |= 1  # odd: the centre tap is the zero delay of mode="same"
    h = sp_signal.firwin(taps, 0.9 * stop_hz, window=("kaiser", beta), fs=fs)
    out: FloatArray = sp_signal.oaconvolve(samples, h[None, :], mode="same", axes=-1)
    return out


def _fft_lowpass(spectra: ComplexArray, n: int, fs: float, stop_hz: float
                 ) -> FloatArray:
    """Zero-phase circular low-pass from the rows' ``rfft``: 1 to 0.8·stop_hz, a
    raised-cosine to 0 at stop_hz (its impulse response lasts about 5 / stop_hz)."""
    bins = min(spectra.shape[1], math.ceil(stop_hz * n / fs) + 1)
    f = np.arange(bins) * (fs / n)
    gain = np.cos(0.5 * np.pi * np.clip((f / stop_hz - 0.8) / 0.2, 0.0, 1.0)) ** 2
    out: FloatArray = sp_fft.irfft(spectra[:, :bins] * gain.astype(np.float32), n=n, axis=1)
    return out


def _cubic_read(samples: FloatArray, positions: FloatArray) -> FloatArray:
    """4-point Lagrange interpolation of every row at fractional sample positions (each in
    ``[1, N - 2)``)."""
    i = np.floor(positions).astype(np.intp)
    u = positions - i
    um1, up1, um2 = u - 1.0, u + 1.0, u - 2.0
    out: FloatArray = (samples[:, i - 1] * (-u * um1 * um2 / 6.0)
                       + samples[:, i] * (up1 * um1 * um2 / 2.0)
                       + samples[:, i + 1] * (-up1 * u * um2 / 2.0)
                       + samples[:, i + 2] * (up1 * u * um1 / 6.0))
    return out.astype(np.float64, copy=False)


def resample_to_angle(
    samples: ArrayLike,
    angle: ShaftAngle,
    *,
    fs_hz: float,
    samples_per_rev: int,
    anti_alias: bool = True,
) -> AngleDomain:
    """Resample channels to whole revolutions of ``samples_per_rev`` samples.

    Parameters
    ----------
    samples : array_like, shape (C, N)
        Time-domain channels at ``fs_hz``.
    angle : ShaftAngle
        The shaft angle (:func:`angle_from_tacho`, :func:`angle_from_mesh`,
        :func:`angle_constant`).
    fs_hz : float
        Sample rate, Hz.
    samples_per_rev : int
        Output samples per revolution (>= 8).
    anti_alias : bool
        Low-pass before resampling when the slowest revolution would alias (module
        docstring).

    Returns
    -------
    AngleDomain
        The whole revolutions inside the angle's span and the signal.
    """
    return _resample(_samples(samples, 2), angle, fs=_positive("fs_hz", fs_hz),
                     spr=_int_at_least("samples_per_rev", samples_per_rev, 8),
                     anti_alias=anti_alias)


def _resample(x: FloatArray, angle: ShaftAngle, *, fs: float, spr: int, anti_alias: bool,
              spectra: ComplexArray | None = None) -> AngleDomain:
    """:func:`resample_to_angle` of validated samples. With ``spectra`` (the ``rfft`` of
    ``x``) the low-pass runs in the frequency domain -- circular, so only where the angle
    leaves out the ends of the signal (mesh tracking)."""
    n = x.shape[1]
    begin_s, end_s = max(angle.times_s[0], 1.0 / fs), min(angle.times_s[-1], (n - 3) / fs)
    if end_s <= begin_s:
        raise OrderTrackingError("the shaft angle does not overlap the samples")
    begin, end = np.interp([begin_s, end_s], angle.times_s, angle.angles_rev)
    first, last = math.ceil(begin), math.floor(end)
    if last - first < 1:
        raise OrderTrackingError(f"the signal spans {end - begin:.3g} revolutions: no whole one")
    return read_revolutions(x, angle, fs=fs, spr=spr, first=first, last=last,
                            anti_alias=anti_alias, spectra=spectra)


def read_revolutions(x: FloatArray, angle: ShaftAngle, *, fs: float, spr: int, first: int,
                     last: int, anti_alias: bool, spectra: ComplexArray | None = None
                     ) -> AngleDomain:
    """Revolutions ``first … last - 1`` of validated samples ``x`` (C, N) read at the angle
    ``angle`` (times from ``x``'s first sample; the caller keeps them inside the signal):
    the anti-alias low-pass of the module docstring over ``x`` (from ``spectra``, its
    ``rfft``, when given), then cubic reads. The streaming tracker
    (:mod:`meshguard.common.dsp.order_stream`) calls it on each window."""
    n = x.shape[1]
    grid = first + np.arange((last - first) * spr + 1) / spr
    times = angle.times_at(grid)
    bounds = times[::spr]
    periods = np.diff(bounds)
    if not np.all(periods > 0):
        raise OrderTrackingError("the shaft angle is not increasing")
    if anti_alias and spr / periods.max() < fs:
        stop_hz = 0.5 * spr / periods.max()
        x = _lowpass(x, fs, stop_hz) if spectra is None else _fft_lowpass(spectra, n, fs,
                                                                          stop_hz)
    out = _cubic_read(x, np.clip(times[:-1] * fs, 1.0, n - 2.0 - 1e-9))
    return AngleDomain(samples=out, samples_per_rev=spr, speed_rpm=60.0 / periods,
                       start_s=bounds[:-1], first_rev=first)


def order_track(
    samples: ArrayLike,
    *,
    fs_hz: float,
    samples_per_rev: int,
    mode: Mode,
    nominal_speed_rpm: float | None = None,
    mesh_order: int | None = None,
    reference_channel: int | None = None,
    bandwidth_orders: float = 0.5,
    tacho_channel: int | None = None,
    pulses_per_rev: int = 1,
    min_speed_rpm: float | None = None,
    max_speed_rpm: float | None = None,
) -> AngleDomain:
    """Bring a multi-channel recording to the angle domain (the three modes in one call).

    Parameters
    ----------
    samples : array_like, shape (C, N)
        Channels at ``fs_hz`` (with the tacho row for ``mode="tacho"``).
    fs_hz : float
        Sample rate, Hz.
    samples_per_rev : int
        Output samples per revolution.
    mode : {"tacho", "mesh", "none"}
        Where the shaft angle comes from (module docstring).
    nominal_speed_rpm : float
        Required for ``mesh`` and ``none``, rpm.
    mesh_order : int
        Required for ``mesh``: teeth of the gear on the tracked shaft.
    reference_channel : int, optional
        ``mesh``: the row whose mesh line is tracked; default
        :func:`mesh_reference_channel`.
    bandwidth_orders : float
        ``mesh``: band half-width, shaft orders.
    tacho_channel : int
        Required for ``tacho``: the tacho row (left out of the output).
    pulses_per_rev : int
        ``tacho``: pulses per revolution.
    min_speed_rpm, max_speed_rpm : float, optional
        Speed range; required for ``tacho``, checked on the per-revolution speeds otherwise.

    Returns
    -------
    AngleDomain
    """
    x = _samples(samples, 2)
    fs = _positive("fs_hz", fs_hz)
    spectra: ComplexArray | None = None
    if mode == "tacho":
        if tacho_channel is None or not 0 <= tacho_channel < x.shape[0]:
            raise OrderTrackingError(f"mode 'tacho' needs a tacho_channel in 0..{x.shape[0] - 1}"
                                     f", got {tacho_channel!r}")
        if min_speed_rpm is None or max_speed_rpm is None:
            raise OrderTrackingError("mode 'tacho' needs min_speed_rpm and max_speed_rpm")
        angle = angle_from_tacho(x[tacho_channel], fs_hz=fs, pulses_per_rev=pulses_per_rev,
                                 min_speed_rpm=min_speed_rpm, max_speed_rpm=max_speed_rpm)
        x = np.delete(x, tacho_channel, axis=0)
        if x.shape[0] == 0:
            raise OrderTrackingError("the tacho is the only channel: nothing to resample")
    elif mode == "mesh":
        if mesh_order is None or nominal_speed_rpm is None:
            raise OrderTrackingError("mode 'mesh' needs mesh_order and nominal_speed_rpm")
        teeth = _int_at_least("mesh_order", mesh_order, 1)
        f0 = _positive("nominal_speed_rpm", nominal_speed_rpm) / 60.0
        if reference_channel is not None and not 0 <= reference_channel < x.shape[0]:
            raise OrderTrackingError(f"reference_channel={reference_channel!r} is not in "
                                     f"0..{x.shape[0] - 1}")
        _check_mesh(x.shape[1], fs=fs, teeth=teeth, f0=f0, bandwidth_orders=bandwidth_orders)
        spectra = sp_fft.rfft(x.astype(np.float32), axis=1)  # single precision: module doc
        if reference_channel is None:
            reference_channel = _reference_row(spectra, x.shape[1], fs=fs, centre=teeth * f0,
                                               half=bandwidth_orders * f0, f0=f0)
        angle = _mesh_angle(spectra[reference_channel], x.shape[1], fs=fs, teeth=teeth, f0=f0,
                            bandwidth_orders=bandwidth_orders,
                            min_envelope_ratio=MIN_ENVELOPE_RATIO)
    elif mode == "none":
        if nominal_speed_rpm is None:
            raise OrderTrackingError("mode 'none' needs nominal_speed_rpm")
        angle = angle_constant(x.shape[1], fs_hz=fs, nominal_speed_rpm=nominal_speed_rpm)
    else:
        raise OrderTrackingError(f"Parameter {mode=} is not one of {', '.join(MODES)}!")
    domain = _resample(x, angle, fs=fs, spr=_int_at_least("samples_per_rev", samples_per_rev, 8),
                       anti_alias=True, spectra=spectra)
    if mode != "tacho":
        check_speeds(domain.speed_rpm, domain.start_s, min_speed_rpm, max_speed_rpm)
    return domain


def mesh_reference_channel(samples: ArrayLike, *, fs_hz: float, mesh_order: int,
                           nominal_speed_rpm: float, bandwidth_orders: float = 0.5) -> int:
    """The row whose mesh line fades least: the largest ratio of the 1st percentile of the
    mesh band's envelope to its median (where the envelope dips, the phase is noise; the
    impacts of a damaged tooth make it dip)."""
    x = _samples(samples, 2)
    f0 = _positive("nominal_speed_rpm", nominal_speed_rpm) / 60.0
    return _reference_row(sp_fft.rfft(x, axis=1), x.shape[1], fs=_positive("fs_hz", fs_hz),
                          centre=mesh_order * f0, half=bandwidth_orders * f0, f0=f0)


def _reference_row(spectra: ComplexArray, n: int, *, fs: float, centre: float,
                   half: float, f0: float) -> int:
    depth = []
    for spectrum in spectra:
        envelope = _mesh_band(spectrum, n, fs, centre, half, KNOTS_PER_REV * f0).envelope
        depth.append(np.percentile(envelope, 1.0) / max(float(np.median(envelope)), 1e-300))
    return int(np.argmax(depth))
