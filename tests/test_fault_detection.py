"""Fault evidence, location, hysteresis and the alert store, without the bus."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from meshguard.common.config import Config, ConfigError, override
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring.analysis import RevolutionAnalysis, analyse_revolution
from meshguard.common.sources.plant_config import simulate_config as simulate
from meshguard.common.wire.messages import Alert
from meshguard.services.monitor.service import analysis_options
from meshguard.services.monitor.store import AlertStore

CRACKED = override(Config(), plant={"scenario": "cracked"})


def analyse(window: np.ndarray, cfg: Config, *, images: bool = True) -> RevolutionAnalysis:
    return analyse_revolution(window, images=images, **analysis_options(cfg))


@pytest.mark.parametrize("ideal_control", [False, True])
@pytest.mark.parametrize("profile", ["step", "smooth"])
def test_a_cracked_tooth_is_located_at_190_degrees(profile: str, ideal_control: bool) -> None:
    """The report's crack (10 % over 180°–200°) is located at 190° ± 5°, either profile,
    with or without the secondary force."""
    cfg = override(CRACKED, stiffness={"crack_profile": profile})
    accel = simulate(cfg, 3, ideal_control=ideal_control).accel[-512:]
    a = analyse(accel, cfg)
    assert a.location.angle_deg == pytest.approx(190.0, abs=5.0)
    if profile == "step":
        start, end = a.location.span_deg
        assert start == pytest.approx(180.0, abs=3) and end == pytest.approx(200.0, abs=3)
    assert fd.tooth_index(a.location.angle_deg, 16) == 8


def test_both_tfd_images_show_the_fault_angle() -> None:
    """Figs 6.2c–d: the residual's pseudo-WVD and SWT peak in angle at the crack (the SWT's
    energy trails it by the ringing)."""
    a = analyse(simulate(CRACKED, 3).accel[-512:], CRACKED)
    for kernel in ("pwvd", "swt"):
        image = a.images[kernel, "residual"]
        angles = 360.0 * np.arange(image.shape[1]) / image.shape[1]
        peak = angles[np.argmax(np.abs(image).sum(axis=0))]
        assert 180.0 <= peak <= 225.0, (kernel, peak)


@pytest.mark.parametrize(("profile", "gain"), [("step", 1.2), ("smooth", 3.0)])
def test_control_raises_the_faults_contrast(profile: str, gain: float) -> None:
    """With the mesh harmonics cancelled, the fault stands out of the whole signal (the
    report's SNR claim): more so for the gentler smooth crack, whose ringing is weaker."""
    cfg = override(CRACKED, stiffness={"crack_profile": profile})
    off = analyse(simulate(cfg, 3).accel[-512:], cfg)
    on = analyse(simulate(cfg, 3, ideal_control=True).accel[-512:], cfg)
    print(f"{profile}: peak-to-background {off.signal_pbr:.0f} → {on.signal_pbr:.0f}")
    assert on.signal_pbr > gain * off.signal_pbr


def test_healthy_residual_has_no_fault_signature() -> None:
    a = analyse(simulate(Config(), 3).accel[-512:], Config())
    assert a.residual_rms < 1e-6


def test_the_swt_cross_check_comes_with_the_images() -> None:
    """The SWT's location of the crack (its energy trails the crack by the ringing) is
    computed with the images, and not at all without them."""
    accel = simulate(CRACKED, 3).accel[-512:]
    a = analyse(accel, CRACKED)
    assert a.swt_location is not None and 180.0 <= a.swt_location.angle_deg <= 225.0
    assert fd.tooth_index(a.swt_location.angle_deg, 16) in (8, 9)
    np.testing.assert_array_equal(a.orders, np.arange(256.0))
    quick = analyse(accel, CRACKED, images=False)
    assert quick.swt_location is None and quick.images == {}
    assert quick.location == a.location


def test_locate_handles_wraparound() -> None:
    s = np.zeros(360)
    s[[355, 5]] = 1.0
    loc = fd.locate(s, np.arange(360.0))
    assert loc.span_deg == (355.0, 5.0)
    assert loc.angle_deg == pytest.approx(0.0)


def test_baseline_is_robust_to_a_transient() -> None:
    learner = fd.BaselineLearner()
    for value in [1.0, 1.1, 0.9, 1.0, 50.0, 1.05, 0.95]:
        learner = learner.add(value)
    base = learner.baseline()
    assert base.median_m_per_s2 == pytest.approx(1.0)
    assert base.scaled_mad_m_per_s2 < 0.2
    assert not base.exceeds(1.2, sigma=6, factor=1.5, floor=0.0)
    assert base.exceeds(3.0, sigma=6, factor=1.5, floor=0.0)
    assert not base.exceeds(3.0, sigma=6, factor=1.5, floor=5.0)


def test_learned_spread_of_gaussian_scatter_is_its_standard_deviation() -> None:
    # the spread is 1.4826·MAD: the standard deviation σ for Gaussian scatter (the MAD alone
    # would be 0.674 σ, and the alarm thresholds in σ would be a third too tight)
    sigma, centre = 0.02, 0.5
    learner = fd.BaselineLearner()
    for value in np.random.default_rng(4).normal(centre, sigma, 4001):
        learner = learner.add(float(value))
    # read through the baseline file's format: names with units, as the monitor stores it
    saved = json.loads(learner.baseline().to_json())
    assert saved["median_m_per_s2"] == pytest.approx(centre, abs=0.05 * sigma)
    assert saved["scaled_mad_m_per_s2"] == pytest.approx(sigma, rel=0.05)
    assert saved["revs"] == 4001


def test_a_baseline_file_round_trips_and_bad_ones_are_refused() -> None:
    base = fd.BaselineLearner().add(1.0).add(1.2).add(0.9).baseline()
    assert fd.Baseline.from_json(base.to_json()) == base
    good = json.loads(base.to_json())
    for bad in ["not json", "[]", json.dumps({**good, "revs": "many"}),
                json.dumps({k: v for k, v in good.items() if k != "scaled_mad_m_per_s2"}),
                json.dumps({**good, "median_m_per_s2": float("nan")}),
                json.dumps({**good, "median_m_per_s2": -1.0}),
                json.dumps({**good, "scaled_mad_m_per_s2": -0.1}),
                json.dumps({**good, "scaled_mad_m_per_s2": float("inf")}),
                json.dumps({**good, "revs": 0})]:
        with pytest.raises(ValueError, match="baseline"):
            fd.Baseline.from_json(bad)


def test_hysteresis_raises_once_and_clears_after_quiet_revolutions() -> None:
    h = fd.Hysteresis(clear_revs=3)
    changes = []
    for evidence in [False, True, True, False, True, False, False, False, False]:
        h, change = h.update(evidence)
        changes.append(change)
    assert changes == [None, "raise", None, None, None, None, None, "clear", None]


def alert(rev: int, kind: str = "tooth_fault", severity: str = "alarm",
          cleared: bool = False) -> Alert:
    return Alert(rig="rig1", seq=rev, id=f"rig1:{kind}:{rev}:{'clear' if cleared else 'raise'}",
                 kind=kind, severity=severity, rev=rev, message="m", evidence={"x": 1.0},
                 cleared=cleared)


def test_store_keeps_one_copy_and_survives_reopening(tmp_path: Path) -> None:
    path = tmp_path / "alerts.sqlite"
    store = AlertStore(path)
    assert store.add(alert(3)) and not store.add(alert(3))
    store.add(alert(5, "sensor_gap", "warning"))
    store.add(alert(9, cleared=True, severity="info"))
    store.save_baseline("rig1", fd.Baseline(0.1, 0.01, 10))
    store.close()
    again = AlertStore(path)
    assert [a.rev for a in again.query("rig1")] == [3, 5, 9]
    assert [a.rev for a in again.query("rig1", min_severity="alarm")] == [3]
    assert [a.rev for a in again.query("rig1", from_rev=4, to_rev=9)] == [5, 9]
    assert set(again.active_kinds("rig1")) == {"sensor_gap"}
    assert again.load_baseline("rig1") == fd.Baseline(0.1, 0.01, 10)
    assert again.load_baseline("other") is None


def test_a_window_of_several_revolutions_averages_the_noise() -> None:
    """A 4-revolution window folds the located power onto one revolution: the same angle,
    a cleaner peak than one noisy revolution gives."""
    cfg = override(CRACKED, stiffness={"crack_profile": "smooth"},
                   sensors={"noise_rms_m_per_s2": 0.0})
    accel = simulate(cfg, 6).accel
    noisy = accel + 0.02 * np.random.default_rng(3).standard_normal(accel.size)
    one = analyse(noisy[-512:], cfg)
    four = analyse(noisy[-4 * 512:], override(cfg, monitor={"window_samples": 2048}))
    assert four.location.angle_deg == pytest.approx(190.0, abs=5.0)
    assert four.location.peak_to_background > one.location.peak_to_background
    for key, image in four.images.items():
        assert image.shape == one.images[key].shape  # images are of the last revolution


def test_window_must_be_whole_revolutions() -> None:
    with pytest.raises(ConfigError, match="whole number of revolutions"):
        override(Config(), monitor={"window_samples": 700})


# --- closed forms and boundaries of the evidence ---------------------------------------------

@pytest.mark.parametrize("zeta", [0.0, 0.003, 0.03])
def test_step_ringing_rms_is_the_rms_of_the_decaying_ringing(zeta: float) -> None:
    """The closed form against the rms of x'' = (ΔF/m) e^{−ζω_n t} cos ω_d t sampled finely
    over one revolution (the report's mesh: m = 12 kg, ω_n = √(k0/m), 600 RPM)."""
    step, mass, revolution = 40.0, 12.0, 0.1
    omega_n = math.sqrt(5e8 / mass)
    t = np.linspace(0.0, revolution, 2_000_001)
    ringing = (step / mass * np.exp(-zeta * omega_n * t)
               * np.cos(omega_n * math.sqrt(1 - zeta**2) * t))
    numerical = math.sqrt(float(np.mean(ringing**2)))
    closed = fd.step_ringing_rms(step, mass_kg=mass, damping_ratio=zeta,
                                 natural_rad_per_s=omega_n, revolution_s=revolution)
    assert closed == pytest.approx(numerical, rel=0.03)


def test_step_ringing_rms_limits() -> None:
    # undamped: cos² averages to ½; well damped: (ΔF/m)² / (4ζω_n T)
    assert fd.step_ringing_rms(6.0, mass_kg=2.0, damping_ratio=0.0, natural_rad_per_s=1e3,
                               revolution_s=0.1) == pytest.approx(3.0 / math.sqrt(2), rel=1e-12)
    assert fd.step_ringing_rms(6.0, mass_kg=2.0, damping_ratio=0.5, natural_rad_per_s=1e3,
                               revolution_s=0.1) == pytest.approx(
                                   3.0 / math.sqrt(4 * 0.5 * 1e3 * 0.1), rel=1e-12)


def test_ringing_decay_is_the_power_decay_per_step() -> None:
    # power of e^{−ζω_n t} ringing: e^{−2ζω_n t}; after 1/(2ζω_n) it has fallen by e
    assert fd.ringing_decay(0.05, 200.0, 1 / (2 * 0.05 * 200.0)) == pytest.approx(math.exp(-1))
    assert fd.ringing_decay(0.0, 200.0, 1.0) == 1.0


def test_the_older_baseline_keys_are_read() -> None:
    old = json.dumps({"residual_rms_m_per_s2": 0.2, "spread_m_per_s2": 0.03, "revs": 7})
    assert fd.Baseline.from_json(old) == fd.Baseline(0.2, 0.03, 7)


def test_evidence_needs_each_threshold_strictly_exceeded() -> None:
    base = fd.Baseline(1.0, 0.25, 10)  # dyadic numbers: the thresholds are exact
    # expected + σ·spread = 1.5: reaching it is not enough, nor is 1.25 (expected − σ·spread
    # would be 0.5)
    assert not base.exceeds(1.5, sigma=2.0, factor=1.0, floor=0.0)
    assert not base.exceeds(1.25, sigma=2.0, factor=0.5, floor=0.0)
    assert base.exceeds(1.5 + 2**-20, sigma=2.0, factor=1.0, floor=0.0)
    # factor·expected = 2 (factor/expected would be 0.5)
    assert not base.exceeds(2.0, sigma=0.0, factor=2.0, floor=0.0)
    assert base.exceeds(2.0 + 2**-20, sigma=0.0, factor=2.0, floor=0.0)
    high = fd.Baseline(2.0, 0.0, 10)
    assert not high.exceeds(2.5, sigma=0.0, factor=1.5, floor=0.0)  # 2.5 < 1.5·2
    # the floor
    assert not base.exceeds(3.0, sigma=0.0, factor=1.0, floor=3.0)
    assert base.exceeds(3.0, sigma=0.0, factor=1.0, floor=3.0 - 2**-20)


def test_a_known_vibration_adds_in_quadrature() -> None:
    base = fd.Baseline(3.0, 0.0, 10)
    # expected = hypot(3, 4) = 5 with a known 4 m/s² rms, 3 without (the default)
    assert base.exceeds(4.0, sigma=0.0, factor=1.0, floor=0.0)
    assert not base.exceeds(4.0, sigma=0.0, factor=1.0, floor=0.0, known_rms=4.0)
    assert not base.exceeds(5.0, sigma=0.0, factor=1.0, floor=0.0, known_rms=4.0)
    assert base.exceeds(5.0 + 2**-20, sigma=0.0, factor=1.0, floor=0.0, known_rms=4.0)
    quiet = fd.Baseline(0.0, 0.0, 10)
    assert quiet.exceeds(0.5, sigma=0.0, factor=0.0, floor=0.0)  # default: no known vibration


def test_hysteresis_clears_back_to_the_initial_state_and_raises_again() -> None:
    h = fd.Hysteresis(clear_revs=2)
    h, _ = h.update(True)
    h, _ = h.update(False)
    assert h == fd.Hysteresis(clear_revs=2, active=True, quiet=1)
    h, change = h.update(False)
    assert change == "clear"
    assert h == fd.Hysteresis(clear_revs=2)  # the explicit state is the fresh one again
    h, change = h.update(False)
    assert change is None and h == fd.Hysteresis(clear_revs=2)
    h, change = h.update(True)
    assert change == "raise"


def test_ringing_compensation_turns_a_decay_back_into_its_kick() -> None:
    # e[n] = a^(n − k) from a kick at k, periodic over the revolution: s = e[n] − a·e[n−1]
    # is the kick alone (to the wrap-around term a^n, negligible here)
    n, k, a = 360, 100, 0.8
    power = a ** ((np.arange(n) - k) % n)
    s = fd.ringing_compensated(power, a)
    expected = np.zeros(n)
    expected[k] = 1.0 - a**n
    np.testing.assert_allclose(s, expected, atol=1e-15)


@pytest.mark.parametrize("n", [360, 720])
def test_locate_reaches_max_span_and_half_the_peak(n: int) -> None:
    step = 360.0 / n
    angles = step * np.arange(n)
    s = np.zeros(n)
    peak, edge = int(100 / step), int(145 / step)  # 45° apart: the default max_span_deg
    s[peak], s[edge] = 1.0, 0.5  # exactly half the peak counts
    loc = fd.locate(s, angles)
    assert loc.span_deg == (100.0, 145.0) and loc.peak_index == peak
    assert loc.angle_deg == pytest.approx(122.5)
    s[edge], s[edge + 1] = 0.0, 0.9  # 45° + one sample away: out of reach
    assert fd.locate(s, angles).span_deg == (100.0, 100.0)
    assert fd.locate(s, angles, max_span_deg=45.0 + step).span_deg == (100.0, 145.0 + step)
    s[edge + 1], s[edge - 1] = 0.0, 0.5  # just inside
    assert fd.locate(s, angles).span_deg == (100.0, 145.0 - step)


def test_tooth_index_boundaries() -> None:
    # tooth i spans [i, i+1)·22.5° for 16 teeth, periodic in the angle
    assert [fd.tooth_index(a, 16) for a in (0.0, 22.5 - 1e-9, 22.5, 337.5, 359.99)] == [
        0, 0, 1, 15, 15]
    assert fd.tooth_index(-1.0, 16) == 15 and fd.tooth_index(360.0 + 23.0, 16) == 1


def test_a_perfectly_quiet_one_revolution_baseline_is_valid() -> None:
    base = fd.Baseline(0.0, 0.0, 1)
    assert fd.Baseline.from_json(base.to_json()) == base
