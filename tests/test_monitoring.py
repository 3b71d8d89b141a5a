"""One revolution of monitoring (common/monitoring.py) on degenerate input: a silent sensor
stream gives no NaN and no crash, only the values that are defined."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common import gear_metrics
from common.config import Config
from common.monitoring import analyse_revolution, defined_values
from services.monitor.service import analysis_options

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
