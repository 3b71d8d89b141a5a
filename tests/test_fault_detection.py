"""Fault evidence, location, hysteresis and the alert store, without the bus."""

from __future__ import annotations

import json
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
