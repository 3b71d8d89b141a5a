"""One revolution of monitoring (common/monitoring/analysis.py) on degenerate input: a silent sensor
stream gives no NaN and no crash, only the values that are defined."""

from __future__ import annotations

import math

import numpy as np
import pytest

from meshguard.common.config import Config
from meshguard.common.dsp import gear_metrics
from meshguard.common.monitoring.analysis import analyse_revolution, defined_values
from meshguard.services.monitor.service import analysis_options

OPTIONS = analysis_options(Config())


@pytest.mark.parametrize("images", [False, True])
def test_a_silent_revolution_leaves_undefined_values_out(images: bool) -> None:
    a = analyse_revolution(np.zeros(512), images=images, **OPTIONS)
    assert a.residual_rms == 0.0
    assert a.signal_pbr is None  # 0/0: undefined, not NaN
    assert math.isfinite(a.location.peak_to_background)
    assert all(np.all(np.isfinite(tfr)) for tfr in a.images.values())
    indicators, _ = gear_metrics.condition_indicators(np.zeros(512), teeth=16,
                                                      samples_per_rev=512)
    values = defined_values({**indicators, "signal_peak_to_background": a.signal_pbr,
                             "residual_rms_m_per_s2": a.residual_rms})
    assert all(math.isfinite(v) for v in values.values())
    assert "signal_peak_to_background" not in values and "kurtosis" not in values
    assert values["residual_rms_m_per_s2"] == 0.0 and values["rms"] == 0.0


def test_a_constant_revolution_has_a_defined_contrast_only_where_it_is() -> None:
    a = analyse_revolution(np.full(512, 3.0), **OPTIONS)  # DC only: the residual is silent
    assert a.residual_rms == pytest.approx(0.0, abs=1e-12)
    assert a.signal_pbr == pytest.approx(1.0)


def test_defined_values_drops_none_nan_and_infinities() -> None:
    assert defined_values({"a": 1.0, "b": None, "c": math.nan, "d": math.inf, "e": -0.0}) == \
        {"a": 1.0, "e": 0.0}


@pytest.mark.parametrize("size", [0, 511, 513])
def test_a_window_of_partial_revolutions_is_refused(size: int) -> None:
    with pytest.raises(ValueError, match="whole revolutions"):
        analyse_revolution(np.zeros(size), **OPTIONS)


def test_the_monitors_residual_is_the_indicators_residual() -> None:
    """One meaning of "residual": the monitor's residual rms is the rms of
    gear_metrics.residual_signal (mesh harmonics and shaft orders 0–3 removed), so shaft
    order 3 is out of both and order 4 in both."""
    theta = 2 * np.pi * np.arange(512) / 512
    rng = np.random.default_rng(5)
    x = (2.0 + 5 * np.cos(16 * theta) + 3 * np.cos(3 * theta + 0.4) + 0.5 * np.cos(4 * theta)
         + 0.1 * rng.standard_normal(512))
    a = analyse_revolution(x, images=False, **OPTIONS)
    r = gear_metrics.residual_signal(x, teeth=16)
    assert a.residual_rms == pytest.approx(gear_metrics.rms(r), rel=1e-12)
    tone3 = analyse_revolution(np.cos(3 * theta), images=False, **OPTIONS)
    tone4 = analyse_revolution(np.cos(4 * theta), images=False, **OPTIONS)
    assert tone3.residual_rms < 1e-12 and tone4.residual_rms == pytest.approx(np.sqrt(0.5))


def test_the_residual_of_a_window_of_revolutions_removes_the_same_orders() -> None:
    """Over 4 revolutions, bin b is order b/4: orders up to 3 (incl. non-synchronous 2.75)
    and the mesh harmonics go, order 3.25 and 4 stay."""
    mask = gear_metrics.residual_mask(1025, teeth=16, revs=4)
    assert not mask[:13].any() and mask[13] == 1.0 and mask[16] == 1.0
    assert mask[64] == 0.0 and mask[65] == 1.0 and mask[128] == 0.0
