"""The data and key numbers of the report's figures (Chen & Brennan), from the model in common/.

Each ``figure_*`` function returns :class:`Figure` objects: the arrays each panel plots (shaft
angle in degrees, shaft orders, the mesh-frequency ratio NΛ), axis labels with units, and the
numbers the figure shows next to what the report states about them. Nothing here draws or
writes files: ``services/figures.py`` renders the figures with matplotlib.

Sources of the numbers: the RK4 mesh model of eq. 2.10
(:func:`meshguard.common.model.simulation.simulate`),
the closed forms of section 2 (:mod:`meshguard.common.model.closed_forms`), the actuator allocation
of section 3 (:mod:`meshguard.common.control.allocation`), the harmonic controller's secondary-path
model (:mod:`meshguard.common.control.harmonic_control`) and the time-frequency distributions of
section 5 (:mod:`meshguard.common.dsp.tfd`). Default parameters are the report's (section 6: m = 12
kg, ζ =
0.03,
F = 500 N, k0 = 5·10⁸ N/m, N = 16, 600 RPM, 512 samples per revolution).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from meshguard.common.arrays import FloatArray
from meshguard.common.config import Config, override
from meshguard.common.control import allocation, harmonic_control
from meshguard.common.dsp import tfd
from meshguard.common.model import actuators, closed_forms
from meshguard.common.model.simulation import SimResult, order_amplitudes
from meshguard.common.sources.plant_config import simulate_config

PanelKind = Literal["curve", "spectrum", "image"]

ORDER_LIMIT = 160  # highest shaft order drawn: above the natural frequency (≈ 103 orders)
IMAGE_FLOOR_DB = -50.0  # TFD images: dB re their maximum, clipped here


@dataclass(frozen=True)
class Series:
    x: FloatArray
    y: FloatArray
    label: str = ""


@dataclass(frozen=True)
class Panel:
    """One axes: curves (``series``), a one-sided order spectrum (``series`` drawn as stems on
    a log scale) or an image (``image`` rows over ``y_edges``, columns over ``x_edges``)."""

    kind: PanelKind
    title: str
    xlabel: str
    ylabel: str
    series: tuple[Series, ...] = ()
    image: FloatArray | None = None  # (rows, columns), dB
    x_edges: tuple[float, float] = (0.0, 360.0)
    y_edges: tuple[float, float] = (0.0, float(ORDER_LIMIT))
    marks: tuple[float, ...] = ()  # x positions marked with a dashed line (fault angle, …)
    mark_label: str = ""
    log_y: bool = False


@dataclass(frozen=True)
class Number:
    """A number a figure shows, what the report says about it, and why they differ if so."""

    name: str
    value: float
    unit: str
    report: str
    expected: float | None = None  # a closed form or the report's own value, when there is one
    note: str = ""


@dataclass(frozen=True)
class Figure:
    id: str  # the report's figure number, e.g. "6.2b"
    caption: str
    panels: tuple[Panel, ...]
    numbers: tuple[Number, ...] = field(default=())


# --------------------------------------------------------------------------------------
# Shared pieces
# --------------------------------------------------------------------------------------
def _angles_deg(spr: int) -> FloatArray:
    return 360.0 * np.arange(spr) / spr


def _last_rev(signal: FloatArray, spr: int) -> FloatArray:
    return np.asarray(signal[-spr:], dtype=np.float64)


def _signal_and_spectrum(title: str, signal: FloatArray, spr: int, label: str,
                         unit: str) -> tuple[Panel, Panel]:
    """The last revolution of ``signal`` over shaft angle, and its order amplitudes."""
    last = _last_rev(signal, spr)
    amp = order_amplitudes(last, spr)
    orders = np.arange(amp.size, dtype=np.float64)
    keep = orders <= ORDER_LIMIT
    return (
        Panel("curve", f"{title}: one revolution", "shaft angle [deg]", f"{label} [{unit}]",
              (Series(_angles_deg(spr), last),)),
        Panel("spectrum", f"{title}: order spectrum", "shaft order", f"amplitude [{unit}]",
              (Series(orders[keep], amp[keep]),)),
    )


def _periodic_analytic(last: FloatArray) -> NDArray[np.complex128]:
    """The analytic signal of one periodic revolution (one-sided DFT)."""
    n = last.size
    spectrum = np.fft.fft(last)
    spectrum[1 : (n + 1) // 2] *= 2.0
    spectrum[(n + 2) // 2 :] = 0.0
    z: NDArray[np.complex128] = np.fft.ifft(spectrum)
    return z


def tfd_image(last: FloatArray, kernel: Literal["wvd", "swt"], *, hop: int
              ) -> tuple[FloatArray, FloatArray]:
    """``kernel``'s distribution of one periodic revolution (spr samples), rows = shaft orders
    0 … spr/2 − 1 (``n_fbins = spr/2``: bin k is order k), columns every ``hop`` samples, with
    the lag reaching circularly across the revolution's ends. Returns the image in dB re its
    maximum (clipped at :data:`IMAGE_FLOOR_DB`, rows up to :data:`ORDER_LIMIT`) and the
    linear distribution (all rows)."""
    spr = last.size
    n_fbins = spr // 2
    pad = n_fbins // 2  # the longest lag n_fbins // 2 allows
    z = _periodic_analytic(last)
    extended = np.take(z, np.arange(-pad, spr + pad), mode="wrap")
    fn = tfd.wvd if kernel == "wvd" else tfd.swt
    tfr, t, _ = fn(extended, hop=hop, n_fbins=n_fbins)
    column = np.rint(t).astype(int)
    linear = tfr[:, (column >= pad) & (column < pad + spr)]
    power = np.abs(linear[: ORDER_LIMIT + 1])
    db = 10 * np.log10(np.maximum(power / power.max(), 10 ** (IMAGE_FLOOR_DB / 10)))
    return db, linear


def _band_peak_angle(linear: FloatArray, *, hop: int, spr: int, low: float, high: float
                     ) -> float:
    """Shaft angle (deg) of the column with the most energy in the order band [low, high]."""
    orders = np.arange(linear.shape[0])
    band = (orders >= low) & (orders <= high)
    return float(360.0 * hop * np.argmax(np.abs(linear[band]).sum(axis=0)) / spr)


def _image_panel(title: str, db: FloatArray, marks: tuple[float, ...] = ()) -> Panel:
    return Panel("image", title, "shaft angle [deg]", "shaft order", image=db,
                 y_edges=(-0.5, db.shape[0] - 0.5), marks=marks,
                 mark_label="crack" if marks else "")


def _stiffness_panels(result: SimResult) -> tuple[Panel, Panel]:
    return _signal_and_spectrum("meshing stiffness", result.stiffness, result.samples_per_rev,
                                "k", "N/m")


def _accel_panels(result: SimResult, what: str = "acceleration",
                  natural_order: float | None = None) -> tuple[Panel, Panel]:
    """Acceleration panels; ``natural_order`` marks the natural frequency on the spectrum."""
    signal, spectrum = _signal_and_spectrum(what, result.accel, result.samples_per_rev, "x''",
                                            "m/s²")
    if natural_order is not None:
        spectrum = replace(spectrum, marks=(natural_order,),
                           mark_label=f"natural frequency {natural_order:.1f}")
    return signal, spectrum


def _amplitude(result: SimResult, name: str, order: int) -> float:
    return float(order_amplitudes(getattr(result, name), result.samples_per_rev)[order])


def _db(ratio: float) -> float:
    return 20.0 * math.log10(ratio) if ratio > 0 else math.inf


def _attenuation(without: SimResult, with_force: SimResult, order: int) -> Number:
    before, after = (_amplitude(r, "accel", order) for r in (without, with_force))
    floor = 1e-12 * max(before, 1e-300)  # round-off: report "> N dB" rather than infinity
    value = _db(before / max(after, floor))
    rounded = " (the round-off floor: exact cancellation)" if after <= floor else ""
    return Number(f"attenuation at order {order}", value, "dB",
                  "'the gear vibration is suppressed' (no figure given)",
                  note=f"order-{order} amplitude {before:.4g} → {after:.3g} m/s²{rounded}")


def _controller_force(result: SimResult, cfg: Config, orders: tuple[int, ...]
                      ) -> tuple[FloatArray, NDArray[np.complex128]]:
    """The secondary force from the acceleration's Fourier coefficients at the mesh orders
    (the report's second way, §6.1e): one full step of the harmonic controller,
    ``C_n = −E_n / G_n`` with the LTI secondary-path model (eqs 4.1–4.5, μ = 1)."""
    g = cfg.gear
    spr = g.samples_per_rev
    error = _last_rev(result.accel, spr)
    e = harmonic_control.revolution_coefficients(error, orders, spr=spr)
    path = harmonic_control.model_secondary_path(
        orders, mass_kg=g.mass_kg, damping_ratio=g.damping_ratio, k0_n_per_m=g.k0_n_per_m,
        shaft_hz=g.shaft_hz, fs=g.fs_hz, measurement="bandlimited")
    c = -np.asarray(e) / path
    theta = 2 * np.pi * np.arange(spr) / spr
    return allocation.harmonic_waveform(c, orders, theta), c


def _force_figure(fig_id: str, caption: str, free: SimResult, ideal: SimResult, cfg: Config,
                  alphas: tuple[float, ...], report: str) -> Figure:
    """The secondary force of eq. 2.22 (from the modulation indices) beside the one the
    harmonic controller takes from the acceleration's mesh-order coefficients."""
    g = cfg.gear
    spr = g.samples_per_rev
    orders = tuple(g.teeth * (p + 1) for p in range(3))
    from_coeffs, c = _controller_force(free, cfg, orders)
    eq222 = _last_rev(ideal.secondary_force, spr)
    angles = _angles_deg(spr)
    numbers = []
    for p, alpha in enumerate(alphas):
        order = g.teeth * (p + 1)
        amp = _amplitude(ideal, "secondary_force", order)
        numbers.append(Number(
            f"ΔF/F at order {order} (eq. 2.22)", amp / g.load_n, "", report,
            expected=closed_forms.force_ratio(alpha) if p == 0 else alpha,
            note=f"ΔF amplitude {amp:.4g} N for F = {g.load_n:g} N"))
        ratio = abs(c[p]) / amp if amp > 0 else math.nan
        numbers.append(Number(
            f"order-{order} force from the acceleration's coefficient / eq. 2.22", ratio, "",
            "'determined either from α or from the Fourier coefficient of the meshing "
            "frequency of the acceleration'", expected=1.0,
            note="one harmonic-controller step −E/G with the LTI path of eq. 2.19; it differs "
                 "from 1 by the stiffness modulation the LTI model neglects"))
    panel = Panel("curve", "secondary force ΔF over one revolution", "shaft angle [deg]",
                  "ΔF [N]", (Series(angles, eq222, "from α (eq. 2.22)"),
                             Series(angles, from_coeffs, "from the acceleration's "
                                    "mesh-order coefficients")))
    return Figure(fig_id, caption, (panel,), tuple(numbers))


# --------------------------------------------------------------------------------------
# Figure 2.3: peak-to-peak steady-state response of eq. 2.11 against NΛ
# --------------------------------------------------------------------------------------
def parametric_peak_to_peak(ratio: FloatArray, *, alpha: float, damping_ratio: float,
                            force_fraction: float | FloatArray, steps: int = 16384,
                            settle_tau: float | None = None, measure_periods: int = 3
                            ) -> FloatArray:
    """Peak-to-peak ``ξ_ss/f`` of eq. 2.11 with ``δ = 0``, ``ψ = cos Nθ`` and the secondary
    force ``f_a = force_fraction·α f cos Nθ`` (eq. 2.22 scaled), at each mesh-frequency
    ratio ``NΛ`` in ``ratio`` (``ratio`` and ``force_fraction`` broadcast together).

    Dimensionless: ``ξ'' + 2ζξ' + (1 + α cos NΛτ) ξ = f (1 + force_fraction·α cos NΛτ)``,
    integrated by classic RK4 from rest at ``ξ = 0`` (all ratios at once, ``steps`` steps
    each) for ``settle_tau`` (default ``20/ζ``: the free transient decays by ``e^-20``) plus
    ``measure_periods`` mesh periods, over which the peak-to-peak is taken. Where
    ``1 + α cos NΛτ`` is parametrically unstable (near ``NΛ = 2``) the response grows
    without bound and the value depends on the length of the run.
    """
    w, fraction = np.broadcast_arrays(np.asarray(ratio, dtype=np.float64),
                                      np.asarray(force_fraction, dtype=np.float64))
    settle = 20.0 / damping_ratio if settle_tau is None else settle_tau
    span = settle + measure_periods * 2 * np.pi / w
    dt = span / steps

    def rhs(tau: FloatArray, xi: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        c = np.cos(w * tau)
        return v, (1 + fraction * alpha * c) - 2 * damping_ratio * v - (
            1 + alpha * c) * xi

    xi, v = np.zeros_like(w), np.zeros_like(w)  # f = 1
    hi, lo = np.full_like(w, -np.inf), np.full_like(w, np.inf)
    for step in range(steps):
        tau = step * dt
        k1 = rhs(tau, xi, v)
        k2 = rhs(tau + dt / 2, xi + dt / 2 * k1[0], v + dt / 2 * k1[1])
        k3 = rhs(tau + dt / 2, xi + dt / 2 * k2[0], v + dt / 2 * k2[1])
        k4 = rhs(tau + dt, xi + dt * k3[0], v + dt * k3[1])
        xi = xi + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        measuring = (step + 1) * dt >= settle
        hi = np.where(measuring, np.maximum(hi, xi), hi)
        lo = np.where(measuring, np.minimum(lo, xi), lo)
    result: FloatArray = hi - lo
    return result


def figure_2_3(*, alpha: float = 0.2, damping_ratio: float = 0.03, points: int = 291,
               steps: int = 16384) -> Figure:
    ratio = np.linspace(0.1, 3.0, points)
    fractions = (0.0, 0.25, 0.5, 1.0)
    settle = 20.0 / damping_ratio
    rows = parametric_peak_to_peak(ratio, alpha=alpha, damping_ratio=damping_ratio,
                                   force_fraction=np.array(fractions)[:, None], steps=steps,
                                   settle_tau=settle)
    curves = dict(zip(fractions, rows, strict=True))
    full = curves[1.0]
    away = np.abs(ratio - 2.0) > 0.15
    near = ~away
    series = tuple(Series(ratio, np.maximum(curves[s], 1e-12),
                          "no secondary force" if s == 0 else f"{s:g} Δf, Δf = α f")
                   for s in fractions)
    numbers = (
        Number("force ratio Δf/f that zeroes C_1 (eq. 2.22)", closed_forms.force_ratio(alpha),
               "", "Δf/f = −2a_1/(2a_0 + a_2) = α", expected=alpha),
        Number("largest peak-to-peak ξ/f with Δf = α f, |NΛ − 2| > 0.15",
               float(full[away].max()), "", "zero everywhere except NΛ = 2", expected=0.0,
               note="ξ ≡ f is an exact solution; what is left is the start-up transient, "
                    "decayed by e^-20"),
        Number("peak-to-peak ξ/f with Δf = α f near NΛ = 2", float(full[near].max()), "",
               "non-zero at NΛ = 2: 'caused by the instability … determined by the damping'",
               note=f"the principal parametric resonance of 1 + α cos NΛτ (α = {alpha:g}, "
                    f"ζ = {damping_ratio:g}): unstable, so the value grows with the length of "
                    f"the run (here τ = {settle:.0f} from rest at ξ = 0)"),
        Number("peak-to-peak ξ/f without secondary force at NΛ = 1",
               float(np.interp(1.0, ratio, curves[0.0])), "", "resonance peak (read off "
               "the figure)"),
    )
    panel = Panel("curve", "peak-to-peak steady-state response of eq. 2.11",
                  "mesh frequency / natural frequency NΛ", "peak-to-peak ξ_ss / f", series,
                  log_y=True)
    return Figure("2.3", "Peak-to-peak amplitude of steady state responses ξ_ss/f with "
                  "different secondary forces (0, 0.25, 0.5 and 1 × Δf, Δf = α f); α = "
                  f"{alpha:g}, ζ = {damping_ratio:g}", (panel,), numbers)


# --------------------------------------------------------------------------------------
# Figure 3.2: the three actuator forces over one revolution
# --------------------------------------------------------------------------------------
def figure_3_2(*, r_m: float = 0.1, r0_m: float = 0.15, phi_deg: float = 20.0,
               p0_n: float = 100.0, teeth: int = 16, samples: int = 4096) -> Figure:
    theta = 2 * np.pi * np.arange(samples) / samples  # θ0 = 0, ω = 1: t = θ
    p0 = p0_n * np.cos(teeth * theta)
    phi = math.radians(phi_deg)
    forces = allocation.actuator_forces(p0, theta, r=r_m, r0=r0_m, phi=phi)
    unit = allocation.actuator_forces(1.0, theta, r=r_m, r0=r0_m, phi=phi)  # f_i / P0
    residual = actuators.equilibrium_residuals(forces, p0, theta, r=r_m, r0=r0_m, phi=phi)
    bound = actuators.max_force_ratio(r_m, r0_m, phi)
    angles = np.degrees(theta)
    series = tuple(Series(angles, forces[i], f"f{i + 1}") for i in range(3))
    numbers = (
        Number("max |f_i/P0| over the revolution (all three actuators)",
               float(np.abs(unit).max()), "", "(2 + (r0/r) cos φ)/3 (eq. 3.12)",
               expected=bound),
        Number("peak actuator force", float(np.abs(forces).max()), "N",
               "not stated (read off the figure)", note=f"P0 = {p0_n:g} cos({teeth}θ) N; "
               f"at most {bound * p0_n:.2f} N by eq. 3.12"),
        Number("largest equilibrium residual of eqs 3.1–3.3", float(np.abs(residual).max()),
               "N or N·m", "zero (the forces cancel P0 at O)", expected=0.0),
    )
    panel = Panel("curve", "actuator forces", "shaft angle θ = ωt [deg]", "force [N]",
                  (*series, Series(angles, p0, "P0")))
    return Figure("3.2", f"Forces required for the three actuators to cancel P0 = "
                  f"{p0_n:g} cos({teeth}θ) N over one revolution ({teeth} cycles, the report's "
                  f"'100 cos(2π·16t)'; θ0 = 0, ω = 1, φ = {phi_deg:g}°, r = {r_m:g} m, "
                  f"r0 = {r0_m:g} m)", (panel,), numbers)


# --------------------------------------------------------------------------------------
# Figures 6.1–6.4: the simulated gear
# --------------------------------------------------------------------------------------
def _dominant_order(result: SimResult) -> int:
    amp = order_amplitudes(result.accel, result.samples_per_rev)
    return int(np.argmax(amp[1:]) + 1)


def _mesh_amplitudes(result: SimResult, cfg: Config, report: str) -> tuple[Number, ...]:
    """Acceleration amplitudes at the first three mesh orders beside the LTI closed form
    (eq. 2.20a; exact only for the healthy k0(1 + α cos Nθ))."""
    g = cfg.gear
    spr = g.samples_per_rev
    t = np.arange(spr) / g.fs_hz
    _, lti = closed_forms.lti_steady_state(
        t, mass_kg=g.mass_kg, damping_ratio=g.damping_ratio, k0_n_per_m=g.k0_n_per_m,
        alpha=g.alpha, teeth=g.teeth, shaft_rad_per_s=2 * np.pi * g.shaft_hz, load_n=g.load_n)
    lti_amp = order_amplitudes(lti, spr)
    return tuple(
        Number(f"acceleration amplitude at order {o}", _amplitude(result, "accel", o), "m/s²",
               report, expected=float(lti_amp[o]),
               note="expected: the LTI approximation eq. 2.20a (eq. 2.19), which neglects the "
                    "parametric coupling")
        for o in (g.teeth, 2 * g.teeth, 3 * g.teeth))


def figure_6_1(*, revs: int = 10, hop: int = 4) -> list[Figure]:
    cfg = override(Config(), plant={"scenario": "healthy"})
    spr, teeth = cfg.gear.samples_per_rev, cfg.gear.teeth
    free, ideal = simulate_config(cfg, revs), simulate_config(cfg, revs, ideal_control=True)
    last = _last_rev(free.accel, spr)
    wvd_db, wvd_lin = tfd_image(last, "wvd", hop=hop)
    swt_db, swt_lin = tfd_image(last, "swt", hop=hop)
    dominant = _dominant_order(free)
    wvd_peak = int(np.argmax(np.abs(wvd_lin).sum(axis=1)))
    swt_peak = int(np.argmax(np.abs(swt_lin).sum(axis=1)))
    return [
        Figure("6.1a", "Meshing stiffness k = k0(1 + α cos Nθ), k0 = 5·10⁸ N/m, α = 0.2, and "
               "its order spectrum", _stiffness_panels(free),
               (Number("stiffness amplitude at order 16 / k0",
                       _amplitude(free, "stiffness", teeth) / cfg.gear.k0_n_per_m, "",
                       "α = 0.2", expected=cfg.gear.alpha),)),
        Figure("6.1b", "Acceleration of the healthy gear (steady state, last of "
               f"{revs} revolutions) and its order spectrum", _accel_panels(free),
               (Number("dominant order", dominant, "shaft orders",
                       "the meshing frequency, 16 shaft orders", expected=float(teeth)),
                *_mesh_amplitudes(free, cfg, "not stated (read off the figure)"))),
        Figure("6.1c", "Wigner-Ville distribution of the acceleration (dB re max)",
               (_image_panel("WVD of the acceleration", wvd_db),),
               (Number("order of the largest WVD time marginal", wvd_peak, "shaft orders",
                       "dominant frequency: the meshing frequency, 16 shaft orders",
                       expected=float(teeth)),)),
        Figure("6.1d", "Sliced Wigner trispectrum of the acceleration (dB re max)",
               (_image_panel("SWT of the acceleration", swt_db),),
               (Number("order of the largest SWT time marginal", swt_peak, "shaft orders",
                       "'the SWT enhances the distribution' (mesh order 16)",
                       expected=float(teeth)),)),
        _force_figure("6.1e", "Secondary force required to suppress the vibration: from α "
                      "(eq. 2.22) and from the acceleration's mesh-order coefficients",
                      free, ideal, cfg, (cfg.gear.alpha,), "Δf/f = α = 0.2 (eq. 2.22)"),
        Figure("6.1f", "Acceleration with the secondary force of eq. 2.22 applied",
               _accel_panels(ideal, "acceleration with ΔF"),
               (_attenuation(free, ideal, teeth), _attenuation(free, ideal, 2 * teeth))),
    ]


def figure_6_2(*, revs: int = 10, hop: int = 4) -> list[Figure]:
    cfg = override(Config(), gear={"alpha": 0.1}, plant={"scenario": "cracked"})
    g, st = cfg.gear, cfg.stiffness
    spr = g.samples_per_rev
    free, ideal = simulate_config(cfg, revs), simulate_config(cfg, revs, ideal_control=True)
    last = _last_rev(free.accel, spr)
    wvd_db, wvd_lin = tfd_image(last, "wvd", hop=hop)
    swt_db, swt_lin = tfd_image(last, "swt", hop=hop)
    natural = cfg.gear.natural_order
    band = (natural - 25.0, natural + 25.0)
    amp = order_amplitudes(free.accel, spr)
    orders = np.arange(amp.size)
    non_mesh = (orders % g.teeth != 0) & (orders > 2 * g.teeth)
    ringing_peak = int(orders[non_mesh][np.argmax(amp[non_mesh])])
    wvd_angle = _band_peak_angle(wvd_lin, hop=hop, spr=spr, low=band[0], high=band[1])
    swt_angle = _band_peak_angle(swt_lin, hop=hop, spr=spr, low=band[0], high=band[1])
    crack = f"{st.crack_start_deg:g}°–{st.crack_end_deg:g}°"
    fault = (st.crack_start_deg, st.crack_end_deg)
    ringing_free = float(np.sqrt(np.mean(_last_rev(free.accel, spr) ** 2)))
    ringing_ideal = float(np.sqrt(np.mean(_last_rev(ideal.accel, spr) ** 2)))
    decay_revs = 1 / (g.damping_ratio * 2 * np.pi * natural)  # e-folding time, revolutions
    angle_note = (f"the angle of the most energy within ±25 orders of the natural frequency; "
                  f"the step in k at {st.crack_start_deg:g}° and at {st.crack_end_deg:g}° each "
                  f"start a ringing that decays in ≈ {decay_revs:.2f} revolutions")
    return [
        Figure("6.2a", f"Meshing stiffness of the cracked gear: k0 = 5·10⁸ N/m, α = 0.1, "
               f"{st.crack_depth:g} of it lost over {crack} (step)", _stiffness_panels(free),
               (Number("stiffness amplitude at order 16 / k0",
                       _amplitude(free, "stiffness", g.teeth) / g.k0_n_per_m, "",
                       "α = 0.1", expected=g.alpha,
                       note="the crack's own order-16 content adds to α"),)),
        Figure("6.2b", "Acceleration of the cracked gear and its order spectrum",
               _accel_panels(free, natural_order=natural),
               (Number("natural frequency √(k0/m) in shaft orders", natural, "shaft orders",
                       "≈ 110 shaft orders (read off the figure)", expected=110.0,
                       note="from the report's own parameters: √(5·10⁸/12) rad/s / "
                            "(2π·10 Hz) = 102.7 orders; ≈ 110 is a reading of the figure"),
                Number("strongest non-mesh order above order 32 (the ringing)", ringing_peak,
                       "shaft orders", "the natural frequency, ≈ 110 orders",
                       expected=natural,
                       note="the ringing repeats every revolution, so it sits on integer "
                            "orders: the strongest is the one next to the damped natural "
                            "frequency √(1 − ζ²)·102.7 = 102.7 orders"),
                Number("dominant order", _dominant_order(free), "shaft orders",
                       "not stated; the natural frequency 'can be clearly seen'",
                       note="with α = 0.1 the crack's ringing outweighs the mesh order 16"))),
        Figure("6.2c", "Wigner-Ville distribution of the acceleration (dB re max), crack "
               f"{crack} marked; the band near order {(g.teeth + natural) / 2:.0f} is the "
               f"WVD's cross-term between the mesh order {g.teeth} and the ringing",
               (_image_panel("WVD of the acceleration", wvd_db, fault),),
               (Number("fault angle from the WVD", wvd_angle, "deg",
                       f"the crack at ≈ {crack}", note=angle_note),)),
        Figure("6.2d", "Sliced Wigner trispectrum of the acceleration (dB re max), crack "
               f"{crack} marked", (_image_panel("SWT of the acceleration", swt_db, fault),),
               (Number("fault angle from the SWT", swt_angle, "deg",
                       f"the crack at ≈ {crack}", note=angle_note),)),
        _force_figure("6.2e", "Secondary force for the cracked gear: from its mesh-harmonic "
                      "stiffness (eq. 2.22) and from the acceleration's mesh-order "
                      "coefficients", free, ideal, cfg, (g.alpha,), "Δf/f = α = 0.1 (eq. 2.22)"),
        Figure("6.2f", "Acceleration of the cracked gear with the secondary force applied",
               _accel_panels(ideal, "acceleration with ΔF"),
               (_attenuation(free, ideal, g.teeth),
                Number("rms acceleration with ΔF / without", ringing_ideal / ringing_free, "",
                       "suppressed 'except the vibration introduced by the defect'",
                       note="what remains is the crack's ringing near the natural frequency, "
                            "which the mesh-order force leaves intact; the crack's stiffness "
                            "outside the mesh orders also keeps order 16 from cancelling "
                            "exactly"),
                Number(f"amplitude at order {ringing_peak} (ringing) with ΔF / without",
                       _amplitude(ideal, "accel", ringing_peak)
                       / _amplitude(free, "accel", ringing_peak), "",
                       "the defect's vibration is not suppressed", expected=1.0))),
    ]


def figure_6_3(*, revs: int = 10) -> list[Figure]:
    cfg = override(Config(), plant={"scenario": "dalpiaz"})
    g = cfg.gear
    free = simulate_config(cfg, revs)
    amp = order_amplitudes(free.accel, g.samples_per_rev)
    dominant = _dominant_order(free)
    natural = cfg.gear.natural_order
    strongest = [int(o) for o in np.argsort(amp[1:])[::-1][:3] + 1]
    return [
        Figure("6.3a", "Stiffness function of Dalpiaz and Meneghetti (two half-sines per mesh "
               "period)", _stiffness_panels(free)),
        Figure("6.3b", "Acceleration excited by the Dalpiaz–Meneghetti stiffness",
               _accel_panels(free, natural_order=natural),
               (Number("dominant order", dominant, "shaft orders",
                       "the natural frequency of the oscillator (not a mesh harmonic)",
                       expected=natural,
                       note="a mesh harmonic next to the natural frequency (96 or 112) "
                            "dominates: the kinks of k(θ) excite every mesh harmonic and the "
                            "resonance amplifies those next to it"),
                Number("second strongest order", float(strongest[1]), "shaft orders",
                       "two clear sidebands (amplitude modulation at the meshing frequency)",
                       note="the three strongest orders: " + ", ".join(
                           f"{o} ({amp[o]:.3g} m/s²)" for o in strongest)
                       + f"; in steady state a mesh-periodic stiffness excites only mesh "
                       f"harmonics (multiples of {g.teeth}): the strongest is the one next to "
                       f"the natural frequency {natural:.1f}, with mesh harmonics "
                       f"{g.teeth} orders away beside it — the report's 'natural frequency "
                       f"with two sidebands'"))),
    ]


def figure_6_4(*, revs: int = 10) -> list[Figure]:
    cfg = override(Config(), plant={"scenario": "two-harmonic"})
    g, st = cfg.gear, cfg.stiffness
    free, ideal = simulate_config(cfg, revs), simulate_config(cfg, revs, ideal_control=True)
    return [
        Figure("6.4a", "Meshing stiffness k0(1 + α1 cos Nθ + α2 cos 2Nθ), α1 = 0.2, α2 = 0.05",
               _stiffness_panels(free),
               tuple(Number(f"stiffness amplitude at order {o} / k0",
                            _amplitude(free, "stiffness", o) / g.k0_n_per_m, "",
                            f"α{p + 1} = {a:g}", expected=a)
                     for p, (o, a) in enumerate(((g.teeth, g.alpha),
                                                 (2 * g.teeth, st.alpha2))))),
        Figure("6.4b", "Acceleration with the two-harmonic stiffness and its order spectrum",
               _accel_panels(free),
               (Number("dominant order", _dominant_order(free), "shaft orders",
                       "not stated (read off the figure)", expected=float(g.teeth)),
                Number("acceleration amplitude at order 32 / order 16",
                       _amplitude(free, "accel", 2 * g.teeth)
                       / _amplitude(free, "accel", g.teeth), "",
                       "not stated (read off the figure)"))),
        _force_figure("6.4c", "Secondary force determined by α1 and α2", free, ideal, cfg,
                      (g.alpha, st.alpha2), "ΔF = F(α1 cos Nθ + α2 cos 2Nθ)"),
        Figure("6.4d", "Acceleration with the secondary force applied",
               _accel_panels(ideal, "acceleration with ΔF"),
               (_attenuation(free, ideal, g.teeth), _attenuation(free, ideal, 2 * g.teeth))),
    ]


def all_figures(*, quick: bool = False) -> list[tuple[str, Callable[[], list[Figure]]]]:
    """The figure groups in the report's order, as ``(name, thunk)`` pairs for a progress
    bar. ``quick`` shortens the simulations and coarsens the sweeps (for tests)."""
    revs = 4 if quick else 10
    return [
        ("2.3", lambda: [figure_2_3(points=59 if quick else 291,
                                    steps=2048 if quick else 16384)]),
        ("3.2", lambda: [figure_3_2()]),
        ("6.1", lambda: figure_6_1(revs=revs)),
        ("6.2", lambda: figure_6_2(revs=revs)),
        ("6.3", lambda: figure_6_3(revs=revs)),
        ("6.4", lambda: figure_6_4(revs=revs)),
    ]
