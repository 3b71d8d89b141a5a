"""The mesh model against the report's closed forms, an independent integrator and its figures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from meshguard.common.config import Config, override
from meshguard.common.model import closed_forms as cf
from meshguard.common.model import stiffness
from meshguard.common.model.rk4 import (
    BlockOperator,
    MeshParameters,
    RevolutionMaps,
    bandlimited_nodes,
    node_fractions,
)
from meshguard.common.model.rk4_reference import rk4_reference
from meshguard.common.model.simulation import order_amplitudes
from meshguard.common.sources.plant_config import simulate_config as simulate

CFG = Config()
G = CFG.gear
MESH = (16, 32, 48)


def params(substeps: int) -> MeshParameters:
    return MeshParameters(G.mass_kg, G.damping_n_s_per_m, G.load_n, 2 * math.pi * G.shaft_hz,
                          G.samples_per_rev, substeps)


def node_angles(p: MeshParameters) -> np.ndarray:
    """Shaft angle at every RK4 node of one revolution, (spr, 2K + 1)."""
    frac = node_fractions(p.substeps)
    return (2 * np.pi * (np.arange(p.samples_per_rev)[:, None] + frac[None, :])
            / p.samples_per_rev)


def run_revs(p: MeshParameters, k: stiffness.Stiffness, nodes: np.ndarray, revs: int
             ) -> np.ndarray:
    """States over ``revs`` revolutions under the force ``nodes`` (N, at the RK4 nodes)."""
    maps = RevolutionMaps.build(p, k)
    op = BlockOperator.build(maps, 0, p.samples_per_rev)
    offsets = maps.offsets(0.0, nodes)
    s = np.array([G.load_n / G.k0_n_per_m, 0.0])
    for _ in range(revs):
        states = op.propagate(s, offsets)
        s = states[-1]
    return states  # type: ignore[no-any-return]


@pytest.mark.parametrize("alpha", [0.0, 0.05, 0.2, 0.5, 0.9])
def test_compliance_coefficients_match_fourier_series(alpha: float) -> None:
    """Eq. 2.18 against the numerical Fourier series of 1/(1 + α cos θ) (eq. 2.17)."""
    theta = 2 * np.pi * np.arange(4096) / 4096
    spectrum = np.fft.rfft(1.0 / (1.0 + alpha * np.cos(theta))) / theta.size
    numeric = np.concatenate([[spectrum[0].real], 2 * spectrum[1:9].real])
    assert np.allclose(cf.compliance_coefficients(alpha, 8), numeric, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("alpha", [1.0, -0.1, math.nan])
def test_compliance_coefficients_need_alpha_in_0_1(alpha: float) -> None:
    with pytest.raises(ValueError, match="alpha"):
        cf.compliance_coefficients(alpha, 4)


def test_harmonic_coefficients_do_not_depend_on_how_many_are_asked_for() -> None:
    c = cf.harmonic_coefficients(0.3, 1.0, 0.2, 6)
    for n_max in range(4):
        np.testing.assert_allclose(cf.harmonic_coefficients(0.3, 1.0, 0.2, n_max),
                                   c[:n_max + 1], rtol=1e-14)


def test_lti_steady_state_with_the_cancelling_force_is_the_static_deflection() -> None:
    """Eq. 2.22's ΔF = α F cos Nθ leaves x = F/k0 (no vibration at all, eq. 2.21)."""
    alpha = 0.2
    t = np.arange(512) / 5120.0
    x, acc = cf.lti_steady_state(t, mass_kg=G.mass_kg, damping_ratio=G.damping_ratio,
                                 k0_n_per_m=G.k0_n_per_m, alpha=alpha, teeth=G.teeth,
                                 shaft_rad_per_s=2 * math.pi * G.shaft_hz, load_n=G.load_n,
                                 delta_f_n=cf.force_ratio(alpha) * G.load_n)
    np.testing.assert_allclose(x, G.load_n / G.k0_n_per_m, rtol=1e-12)
    assert np.abs(acc).max() < 1e-9 * G.load_n / G.mass_kg


@pytest.mark.parametrize("alpha", [0.01, 0.2, 0.6])
def test_force_ratio_is_alpha_and_zeroes_c1(alpha: float) -> None:
    """Eq. 2.22: Δf/f = −2a1/(2a0 + a2) = α, and with it C1 … C5 vanish, C0 = f (eq. 2.21)."""
    assert cf.force_ratio(alpha) == pytest.approx(alpha, rel=1e-12)
    c = cf.harmonic_coefficients(alpha, 1.0, alpha, 5)
    assert c[0] == pytest.approx(1.0, rel=1e-12)
    assert np.allclose(c[1:], 0.0, atol=1e-12)


def dop853_acceleration(k: stiffness.Stiffness, force: float, revs: int) -> np.ndarray:
    """x'' sampled at 512/rev by solve_ivp (DOP853, rtol 1e-10): the independent method."""
    m, c, w = G.mass_kg, G.damping_n_s_per_m, 2 * math.pi * G.shaft_hz
    t = np.arange(revs * G.samples_per_rev) / G.fs_hz

    def rhs(time: float, s: np.ndarray) -> list[float]:
        return [s[1], (force - c * s[1] - float(k(np.array([w * time]))[0]) * s[0]) / m]

    sol = solve_ivp(rhs, (0, t[-1]), [force / G.k0_n_per_m, 0.0], method="DOP853",
                    rtol=1e-10, atol=1e-16, t_eval=t)
    x, v = sol.y
    return (force - c * v - k(w * t) * x) / m  # type: ignore[no-any-return]


def test_default_rk4_agrees_with_dop853_to_1e_4() -> None:
    """The default substeps keep orders 16/32/48 within 1·10⁻⁴ of DOP853, the README's figure
    to its one significant digit (measured: 1.01·10⁻⁴ at order 16 with 4 steps per sample,
    3.2·10⁻⁴ with 3, 2.4 % with one: that is why the default is 4)."""
    k = stiffness.healthy(G.k0_n_per_m, G.alpha, G.teeth)
    reference = order_amplitudes(dop853_acceleration(k, G.load_n, 3), G.samples_per_rev)

    def error(cfg: Config) -> np.ndarray:
        ours = order_amplitudes(simulate(cfg, 3).accel, G.samples_per_rev)
        return np.abs(ours[list(MESH)] / reference[list(MESH)] - 1)

    tolerance = 1.1e-4  # 1·10⁻⁴ to one significant digit
    rel = error(CFG)
    assert np.all(rel <= tolerance), rel
    # the tolerance tells the default from one substep fewer
    assert error(override(CFG, integrator={"substeps_per_sample": 3}))[0] > 2 * tolerance
    assert error(override(CFG, integrator={"substeps_per_sample": 1}))[0] > 0.02


def test_block_operator_equals_plain_rk4() -> None:
    """The folded affine operator is the same RK4 as stepping sample by sample, here with a
    force held over each sample."""
    p = params(2)
    k = stiffness.cracked(stiffness.healthy(G.k0_n_per_m, G.alpha, G.teeth), 0.1, 180, 200,
                          "smooth")
    rng = np.random.default_rng(1)
    u = G.load_n + 50 * rng.standard_normal(G.samples_per_rev)
    maps = RevolutionMaps.build(p, k)
    s0 = np.array([G.load_n / G.k0_n_per_m, 1e-4])
    offsets = maps.offsets(0.0, np.repeat(u[:, None], 2 * p.substeps + 1, axis=1))
    ours = BlockOperator.build(maps, 0, 200).propagate(s0, offsets[:200])
    ref = rk4_reference(p, k, lambda t, n: float(u[n]), s0, 200)
    assert np.allclose(ours, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max(axis=0))


def test_lti_steady_state_where_it_holds() -> None:
    """For small α the parametric model approaches the LTI steady state (eqs 2.19–2.20)."""
    alpha = 0.01
    cfg = override(CFG, gear={"alpha": alpha})
    sim = simulate(cfg, 3)
    t = sim.t[-G.samples_per_rev:]
    _, acc = cf.lti_steady_state(t, mass_kg=G.mass_kg, damping_ratio=G.damping_ratio,
                                 k0_n_per_m=G.k0_n_per_m, alpha=alpha, teeth=G.teeth,
                                 shaft_rad_per_s=2 * math.pi * G.shaft_hz, load_n=G.load_n)
    ours = order_amplitudes(sim.accel, G.samples_per_rev)[16]
    lti = order_amplitudes(acc, G.samples_per_rev)[16]
    assert ours == pytest.approx(lti, rel=2 * alpha)
    # and in phase: the complex order-16 coefficients of the last revolution
    ours_c, lti_c = (np.fft.rfft(a[-G.samples_per_rev:])[16] for a in (sim.accel, acc))
    assert abs(ours_c - lti_c) < 2 * alpha * abs(lti_c)
    # the LTI first-harmonic phase agrees too
    p1 = np.angle(np.fft.rfft(sim.accel[-G.samples_per_rev:])[16])
    p2 = np.angle(np.fft.rfft(acc)[16])
    assert abs(np.angle(np.exp(1j * (p1 - p2)))) < 0.02


def test_sign_of_eq_2_22_in_phase_cancels_opposite_doubles() -> None:
    """ΔF = +αF cos Nθ cancels; −αF cos Nθ roughly doubles the order-16 amplitude."""
    k = stiffness.healthy(G.k0_n_per_m, G.alpha, G.teeth)
    p = params(4)
    base = order_amplitudes(simulate(CFG, 3).accel, G.samples_per_rev)[16]
    theta = node_angles(p)
    results = {}
    for sign in (+1, -1):
        force = sign * G.alpha * G.load_n * np.cos(G.teeth * theta)
        states = run_revs(p, k, G.load_n + force, 3)
        x, v = states[:-1, 0], states[:-1, 1]
        th = theta[:, 0]
        acc = (G.load_n + force[:, 0] - G.damping_n_s_per_m * v - k(th) * x) / G.mass_kg
        results[sign] = order_amplitudes(acc, G.samples_per_rev)[16]
    assert results[+1] < 1e-9 * base
    assert results[-1] == pytest.approx(2 * base, rel=0.1)


def test_healthy_is_dominated_by_the_mesh_frequency() -> None:
    """Fig. 6.1b: the healthy gear's acceleration peaks at 16 shaft orders."""
    amp = order_amplitudes(simulate(CFG, 3).accel, G.samples_per_rev)
    assert int(np.argmax(amp[1:]) + 1) == 16


@pytest.mark.parametrize("scenario", ["healthy", "two-harmonic"])
def test_ideal_secondary_force_removes_the_mesh_harmonics(scenario: str) -> None:
    """Fig. 6.1f / 6.4d: with ΔF of eq. 2.22 the mesh harmonics vanish."""
    cfg = override(CFG, plant={"scenario": scenario})
    off = order_amplitudes(simulate(cfg, 3).accel, G.samples_per_rev)
    on = order_amplitudes(simulate(cfg, 3, ideal_control=True).accel, G.samples_per_rev)
    for order in MESH:
        assert on[order] < 1e-9 * off[order]


def test_two_harmonic_ideal_force_carries_both_indices() -> None:
    """Fig. 6.4c: the secondary force has α1 F at order 16 and α2 F at order 32."""
    cfg = override(CFG, plant={"scenario": "two-harmonic"})
    amp = order_amplitudes(simulate(cfg, 2, ideal_control=True).secondary_force,
                           G.samples_per_rev)
    assert amp[16] == pytest.approx(G.alpha * G.load_n, rel=1e-9)
    assert amp[32] == pytest.approx(CFG.stiffness.alpha2 * G.load_n, rel=1e-9)


def test_natural_frequency_in_shaft_orders() -> None:
    """√(k0/m) at 600 RPM is 102.7 shaft orders (the report reads "≈ 110" off fig. 6.2b)."""
    assert G.natural_order == pytest.approx(102.734, abs=1e-3)


def test_cracked_tooth_rings_at_the_natural_frequency() -> None:
    """Fig. 6.2b: away from the mesh harmonics, the spectrum peaks at the natural frequency."""
    cfg = override(CFG, plant={"scenario": "cracked"})
    amp = order_amplitudes(simulate(cfg, 3).accel, G.samples_per_rev)
    residual = amp.copy()
    residual[::16] = 0.0
    peak = int(np.argmax(residual))
    assert abs(peak - G.natural_order) < 3
    assert int(np.argmax(amp[1:]) + 1) == peak  # it even dominates the mesh harmonics


def test_cracked_ideal_control_leaves_the_defect() -> None:
    """Fig. 6.2f: the mesh harmonics fall, the defect's vibration remains."""
    cfg = override(CFG, plant={"scenario": "cracked"})
    off = simulate(cfg, 3)
    on = simulate(cfg, 3, ideal_control=True)
    a_off = order_amplitudes(off.accel, G.samples_per_rev)
    a_on = order_amplitudes(on.accel, G.samples_per_rev)
    assert a_on[16] < 0.1 * a_off[16]
    near_fn = slice(95, 110)
    assert a_on[near_fn].max() > 0.5 * a_off[near_fn].max()


def test_dalpiaz_is_dominated_by_the_natural_frequency_with_mesh_sidebands() -> None:
    """Fig. 6.3b: the response is periodic in the mesh, so its lines sit at multiples of 16;
    the dominant one flanks the natural frequency (102.7 orders), far above the mesh
    fundamental, and the lines around the natural frequency hold most of the energy."""
    cfg = override(CFG, plant={"scenario": "dalpiaz"})
    amp = order_amplitudes(simulate(cfg, 3).accel, G.samples_per_rev)
    dominant = int(np.argmax(amp[1:]) + 1)
    assert dominant in (96, 112)
    assert amp[dominant] > 10 * amp[16]
    orders = np.arange(amp.size)
    near = np.abs(orders - G.natural_order) < 32
    assert np.sum(amp[near] ** 2) > 0.5 * np.sum(amp[1:] ** 2)


def test_fault_onset_switches_the_stiffness() -> None:
    cfg = override(CFG, plant={"scenario": "cracked", "fault_onset_rev": 2})
    sim = simulate(cfg, 4)
    spr = G.samples_per_rev
    healthy = stiffness.healthy(G.k0_n_per_m, G.alpha, G.teeth)(sim.theta)
    assert np.allclose(sim.stiffness[: 2 * spr], healthy[: 2 * spr], rtol=1e-12)
    assert sim.stiffness[2 * spr:].min() < healthy[2 * spr:].min()


def test_node_force_equals_plain_rk4() -> None:
    """A continuous force given at the RK4 nodes equals RK4 evaluating it itself."""
    p = params(3)
    k = stiffness.healthy(G.k0_n_per_m, G.alpha, G.teeth)
    w = 2 * math.pi * G.shaft_hz

    def force(theta: np.ndarray) -> np.ndarray:
        return 80.0 * np.cos(G.teeth * theta) + 20.0 * np.sin(3 * theta)

    maps = RevolutionMaps.build(p, k)
    s0 = np.array([G.load_n / G.k0_n_per_m, 0.0])
    offsets = maps.offsets(G.load_n, force(node_angles(p)))
    ours = BlockOperator.build(maps, 0, 128).propagate(s0, offsets[:128])
    ref = rk4_reference(p, k, lambda t, n: G.load_n + float(force(np.array([w * t]))[0]), s0,
                        128)
    assert np.allclose(ours, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max(axis=0))


def test_bandlimited_nodes_reconstruct_a_harmonic_drive_exactly() -> None:
    """Samples of a harmonic waveform below Nyquist interpolate back to the waveform itself."""
    p = params(4)
    theta = node_angles(p)
    wave = 30 * np.cos(16 * theta) - 7 * np.sin(48 * theta + 0.3) + 2 * np.cos(255 * theta)
    nodes = bandlimited_nodes(wave[:, 0], p.substeps)
    assert np.allclose(nodes, wave, atol=1e-9)


def test_tabulated_stiffness_reproduces_the_function_it_samples(tmp_path: Path) -> None:
    """A k(θ) table sampled finely from the healthy function gives the healthy response."""
    deg = np.arange(0, 360, 0.01)
    k = stiffness.healthy(G.k0_n_per_m, G.alpha, G.teeth)(np.radians(deg))
    table = tmp_path / "k.txt"
    np.savetxt(table, np.column_stack([deg, k]), header="theta_deg k_n_per_m")
    cfg = override(CFG, plant={"scenario": "table"}, stiffness={"table_file": str(table)})
    ours = order_amplitudes(simulate(cfg, 3).accel, G.samples_per_rev)
    ref = order_amplitudes(simulate(CFG, 3).accel, G.samples_per_rev)
    assert np.allclose(ours[list(MESH)], ref[list(MESH)], rtol=1e-3)


@pytest.mark.parametrize(("text", "message"), [
    ("0 1e8\n", "need ≥ 2 rows"), ("0 1e8\n10 -1\n", "finite and > 0"),
    ("10 1e8\n5 1e8\n", "angles must increase")])
def test_bad_stiffness_table_is_a_config_error(tmp_path: Path, text: str, message: str) -> None:
    table = tmp_path / "k.txt"
    table.write_text(text)
    with pytest.raises(ValueError, match=message):
        stiffness.tabulated(table)
