"""One revolution of condition monitoring, bus-free: TFDs, indicators, tooth-fault evidence.

:func:`analyse_revolution` takes the mesh acceleration of one revolution (m/s², spr samples,
starting at shaft angle 0 of that revolution) and returns the time-frequency images (in shaft
angle × shaft order), the fault location and the indicators the monitor service publishes.

The TFDs (``meshguard.common.dsp.tfd``, eqs 5.3–5.8) run on the latest revolution extended by the
lag half-window on both sides, circularly within the window of whole revolutions — in steady state
a revolution repeats, so this removes the edge truncation of the lag — and only the columns
inside the revolution are kept. The residual (mesh harmonics and shaft orders 0–3 removed:
``meshguard.common.dsp.gear_metrics.residual_mask``, the condition indicators' residual too)
carries a tooth fault's ringing. The fault is located
(``meshguard.common.monitoring.fault_detection.locate``) from the
residual's pseudo-WVD time marginal — the local power |z[n]|² of its analytic signal, at
every sample — and, as a cross-check, from the SWT's energy in the band around the natural
frequency.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from meshguard.common.arrays import FloatArray
from meshguard.common.dsp import tfd
from meshguard.common.dsp.gear_metrics import residual_mask
from meshguard.common.monitoring import fault_detection as fd

Kernel = Literal["wvd", "pwvd", "spwvd", "choi_williams", "swt"]


@dataclass(frozen=True)
class RevolutionAnalysis:
    residual_rms: float  # m/s²
    location: fd.Location
    signal_pbr: float | None  # the whole signal's local power at the fault over its
    # median (None when that median is zero: a silent signal)
    swt_location: fd.Location | None  # from the residual's SWT, computed with the images
    images: dict[tuple[str, str], FloatArray]  # (kernel, signal) → (n_orders, n_angles)
    orders: FloatArray  # (n_orders,) shaft order of each image row


def periodic_analytic(spectrum: NDArray[np.complex128], n: int) -> NDArray[np.complex128]:
    """The analytic signal of one periodic revolution of n samples from its ``rfft`` — what
    ``scipy.signal.hilbert`` gives for those n samples, without transforming them again."""
    one_sided = np.zeros(n, dtype=np.complex128)
    half = (n + 1) // 2
    one_sided[0] = spectrum[0]
    one_sided[1:half] = 2.0 * spectrum[1:half]
    if n % 2 == 0:
        one_sided[n // 2] = spectrum[n // 2]
    z: NDArray[np.complex128] = np.fft.ifft(one_sided)
    return z


def _last_revolution_tfd(kernel: Kernel, z: NDArray[np.complex128], spr: int, *, hop: int,
                         fs: float) -> tuple[FloatArray, FloatArray]:
    """``kernel``'s TFD of the last revolution (spr samples) of a periodic analytic window
    ``z``, at columns 0, hop, … of that revolution; the lag reaches across its edges into
    the window (circularly: in steady state the window repeats)."""
    n_fbins = spr // 2  # one bin per shaft order: bin k is order k
    pad = hop * math.ceil((n_fbins // 8 + 1) / hop)  # ≥ the default lag half-window
    extended = np.take(z, np.arange(z.size - spr - pad, z.size + pad), mode="wrap")
    fn = {"wvd": tfd.wvd, "pwvd": tfd.pwvd, "spwvd": tfd.spwvd,
          "choi_williams": tfd.choi_williams, "swt": tfd.swt}[kernel]
    tfr, t, f = fn(extended, hop=hop, n_fbins=n_fbins, fs=fs)
    column = np.rint(t * fs)  # sample index of each column
    keep = (column >= pad) & (column < pad + spr)
    return tfr[:, keep], f


def analyse_revolution(window: FloatArray, *, samples_per_rev: int, teeth: int, fs_hz: float,
                       natural_rad_per_s: float, damping_ratio: float, hop_samples: int,
                       kernel: Kernel = "pwvd", images: bool = True) -> RevolutionAnalysis:
    """Residual rms, fault location and (with ``images``) the four TFD images of the latest
    revolution of mesh acceleration.

    Parameters
    ----------
    window : ndarray, shape (revs · samples_per_rev,)
        Mesh acceleration (m/s²) over whole revolutions ending with the latest, each starting
        at shaft angle 0. The residual rms and the located power are over the whole window —
        folded onto one revolution, which averages the noise like a time-synchronous
        average; the images are of the last revolution.
    samples_per_rev, teeth : int
        Samples per revolution; teeth of the gear (mesh order).
    fs_hz : float
        Sampling rate, Hz.
    natural_rad_per_s, damping_ratio : float
        The mesh's ω_n = √(k0/m) (rad/s) and ζ: the decay of a fault's ringing that the
        location undoes, and the band of the SWT cross-check.
    hop_samples : int
        TFD column step (the whole signal's images at twice that).
    kernel : {"wvd", "pwvd", "spwvd", "choi_williams"}
        The TFD of the images beside the SWT.
    images : bool
        Without it no TFD is computed at all, and neither is the SWT cross-check of the
        location (``swt_location`` is None): the located angle comes from the local power
        alone.
    """
    spr = samples_per_rev
    if window.ndim != 1 or window.size == 0 or window.size % spr:
        raise ValueError(f"Parameter window has shape {window.shape}, not whole revolutions "
                         f"of {samples_per_rev=}!")
    revs = window.size // spr
    spectrum = np.fft.rfft(window)
    whole = periodic_analytic(spectrum, window.size)
    residual = periodic_analytic(
        spectrum * residual_mask(spectrum.size, teeth=teeth, revs=revs), window.size)
    hop = hop_samples
    # the pseudo-WVD's time marginal is the local power |z[n]|², at every sample
    power = (residual.real**2 + residual.imag**2).reshape(revs, spr).mean(axis=0)
    decay = fd.ringing_decay(damping_ratio, natural_rad_per_s, 1.0 / fs_hz)
    location = fd.locate(fd.ringing_compensated(power, decay), 360.0 * np.arange(spr) / spr)
    orders = np.arange(spr // 2, dtype=np.float64)  # the TFD rows: one per shaft order
    tfrs: dict[tuple[str, str], FloatArray] = {}
    swt_location = None
    if images:
        # the residual at full hop (it carries the fault), the whole signal at half the rate
        for k in (kernel, "swt"):
            tfrs[k, "residual"], _ = _last_revolution_tfd(k, residual, spr, hop=hop, fs=fs_hz)
            tfrs[k, "torsional"], _ = _last_revolution_tfd(k, whole, spr, hop=2 * hop,
                                                           fs=fs_hz)
        shaft_hz = fs_hz / spr
        band = np.abs(orders - natural_rad_per_s / (2 * np.pi * shaft_hz)) < 30  # around ω_n
        swt_power = tfrs["swt", "residual"][band].sum(axis=0)
        swt_location = fd.locate(fd.ringing_compensated(swt_power, decay ** (2 * hop)),
                                 360.0 * np.arange(0, spr, hop) / spr)
    whole_power = (whole.real**2 + whole.imag**2).reshape(revs, spr).mean(axis=0)
    background = float(np.median(whole_power))
    signal_pbr = float(whole_power[location.peak_index]) / background if background > 0 \
        else None
    return RevolutionAnalysis(
        residual_rms=float(np.sqrt(np.mean(residual.real**2))), location=location,
        signal_pbr=signal_pbr, swt_location=swt_location, images=tfrs, orders=orders)


def defined_values(values: Mapping[str, float | None]) -> dict[str, float]:
    """The values that are defined: None (not computed) and NaN or infinite ones (a ratio
    over a silent signal) are left out, so that a metric is either meaningful or absent."""
    return {k: float(v) for k, v in values.items() if v is not None and math.isfinite(v)}


def image_db(tfr: FloatArray, *, n_orders: int, floor_db: float = -60.0) -> FloatArray:
    """A browser-sized image: rows averaged down to ``n_orders``, in dB re the maximum,
    clipped at ``floor_db`` (float32-ready)."""
    rows = tfr.shape[0] // n_orders * n_orders
    small = np.abs(tfr[:rows]).reshape(n_orders, -1, tfr.shape[1]).mean(axis=1)
    peak = small.max()
    if peak <= 0:
        return np.full(small.shape, floor_db)
    db: FloatArray = 10 * np.log10(np.maximum(small / peak, 10 ** (floor_db / 10)))
    return db
