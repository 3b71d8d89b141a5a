"""common/monitoring/monitor_signals.py (which signals the monitor analyses, their indicators and
metric names) and common/monitoring/monitor_baseline.py (which baseline it uses, from where)."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np
import pytest

from meshguard.common.dsp.gear_metrics import IndicatorState, condition_indicators
from meshguard.common.model.sensors import mesh_acceleration
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring import monitor_signals as ms
from meshguard.common.monitoring.monitor_baseline import LEARN, BaselineChoice, choose_baseline
from meshguard.common.wire.sensor_layout import LayoutError, SensorLayout
from tests.test_indicator_baseline import CH, SPR, TEETH, K, gear_revolutions

HOUSING = SensorLayout(("a1", "a2", "a3", "a4"), ("housing",) * 4, (0.0,) * 4)
GEOMETRY = ms.FusionGeometry(0.1, 0.15, 20.0)


@pytest.mark.parametrize(("layout", "configured", "names", "rows"), [
    (SensorLayout.report(), (), ("fused",), ((0, 1, 2),)),
    (HOUSING, (), ("a1", "a2", "a3", "a4"), ((0,), (1,), (2,), (3,))),
    (HOUSING, ("a3",), ("a3",), ((2,),)),
    (SensorLayout.report(), ("accel1", "fused"), ("fused", "accel1"), ((0, 1, 2), (1,))),
    (SensorLayout(("x",), ("housing",), (0.0,)), (), ("x",), ((0,),)),
])
def test_plan(layout: SensorLayout, configured: tuple[str, ...], names: tuple[str, ...],
              rows: tuple[tuple[int, ...], ...]) -> None:
    """Default: fused when there, else every channel; the primary (first) is fused when it
    is analysed, else the first configured channel."""
    plan = ms.plan_signals(layout, configured)
    assert (plan.names, plan.rows, plan.primary) == (names, rows, names[0])


@pytest.mark.parametrize(("layout", "configured", "words"), [
    (HOUSING, ("fused",), r"'fused'.*needs three gear_tangential.*a1 \(housing\)"),
    (HOUSING, ("a9",), r"'a9' is not in the sensor stream.*a1, a2, a3, a4"),
    (SensorLayout(("fused", "b"), ("housing",) * 2, (0.0, 0.0)), (), "rename it"),
])
def test_plan_refused(layout: SensorLayout, configured: tuple[str, ...], words: str) -> None:
    with pytest.raises(LayoutError, match=words):
        ms.plan_signals(layout, configured)


def test_extract_fuses_and_picks_rows() -> None:
    samples = np.random.default_rng(0).standard_normal((3, 64))
    plan = ms.plan_signals(SensorLayout.report(), ("fused", "accel2"))
    out = plan.extract(samples, GEOMETRY)
    assert np.array_equal(out[0], mesh_acceleration(
        samples, sensor_radius_m=0.1, pitch_radius_m=0.15, pressure_angle_deg=20.0))
    assert np.array_equal(out[1], samples[2])


def test_indicators_per_signal_running_then_frozen() -> None:
    revs = gear_revolutions(2 * K, seed=3)
    first = revs[:, :K]
    values, running = ib.signal_indicators(first, names=CH, teeth=TEETH, reference=None,
                                           running={})
    for row, name in enumerate(CH):
        expected, state = condition_indicators(first[row].mean(axis=0), teeth=TEETH,
                                               samples_per_rev=SPR)
        assert values[name] == {k: v for k, v in expected.items() if np.isfinite(v)}
        assert running[name] == state
    frozen = {"a1": IndicatorState()}
    _, after = ib.signal_indicators(first, names=CH, teeth=TEETH, reference=frozen,
                                    running=running)
    assert after["a1"] == running["a1"]  # a frozen reference does not advance a1's history
    assert after["a2"] != running["a2"]  # a2 has none in the reference: its own runs on


def test_metric_names_per_signal_and_primary_plain() -> None:
    values = ms.metric_values({"a1": {"rms": 1.0, "nb4": 3.0}, "a2": {"rms": 2.0}}, "a2")
    assert values == {"rms@a1": 1.0, "nb4@a1": 3.0, "rms@a2": 2.0, "rms": 2.0}


def test_only_loud_signals_are_judged() -> None:
    base = ib.Baseline(teeth=TEETH, samples_per_rev=SPR, tsa_revs=K, learned_revs=30,
                       indicators={"a1": {"rms": ib.IndicatorBaseline(1.0, 0.1)},
                                   "a2": {"rms": ib.IndicatorBaseline(1e-9, 0.0)}},
                       reference={})
    heard = ms.audible({"a1": {"rms": 0.5}, "a2": {"rms": 2.0}, "a3": {"rms": 1e-6}}, base,
                       floor=1e-3)
    assert set(heard) == {"a1"}  # a2's baseline is at round-off, a3 is now


# --------------------------------------------------------------------------------------
# which baseline
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def learned() -> ib.Baseline:
    return ib.learn_baseline(gear_revolutions(40, seed=1), channels=CH, teeth=TEETH,
                             tsa_revs=K)


def choose(**kw: Any) -> BaselineChoice:
    args: dict[str, Any] = {"fresh": False, "file": None, "file_text": None,
                               "stored_indicators": None, "stored_tooth": None,
                               "store": "var/alerts.sqlite", "teeth": TEETH,
                               "samples_per_rev": SPR, "tsa_revs": K}
    return choose_baseline(**{**args, **kw})


TOOTH = fd.Baseline(0.05, 0.002, 10)


def test_the_store_only_without_a_file(learned: ib.Baseline) -> None:
    c = choose(stored_indicators=learned, stored_tooth=TOOTH)
    assert (c.indicators, c.tooth, c.write_to) == (learned, TOOTH, None)
    assert "earlier run" in c.describe() and "--fresh-baseline" in c.describe()
    c = choose(stored_indicators=learned, stored_tooth=TOOTH, file="b.json")  # missing
    assert (c.indicators, c.tooth, c.write_to) == (None, None, "b.json")
    assert "written to b.json" in c.describe()


def test_fresh_ignores_everything_and_never_replaces_a_file(learned: ib.Baseline) -> None:
    c = choose(fresh=True, stored_indicators=learned, stored_tooth=TOOTH, file="b.json",
               file_text=learned.to_json())
    assert (c.indicators, c.tooth, c.write_to) == (None, None, None)
    assert "--fresh-baseline" in c.describe() and "left as it is" in c.describe()


def test_file_with_and_without_tooth_section(learned: ib.Baseline) -> None:
    c = choose(file="b.json", file_text=learned.to_json(), stored_tooth=TOOTH)
    assert c.indicators == learned and c.tooth is None
    assert f"tooth-fault baseline: {LEARN}" in c.describe()
    both = dataclasses.replace(learned, tooth_fault=ib.ToothFaultSection("a1", TOOTH))
    assert ib.Baseline.from_json(both.to_json()) == both  # the section round-trips
    c = choose(file="b.json", file_text=both.to_json())
    assert (c.tooth, c.tooth_signal) == (TOOTH, "a1")


@pytest.mark.parametrize(("text", "words"), [
    ("{", "not a baseline file"),
    (json.dumps({"median_m_per_s2": 0.05, "scaled_mad_m_per_s2": 0.01, "revs": 10}),
     "tooth-fault-only baseline of an earlier MeshGuard"),
])
def test_bad_file_is_one_line(text: str, words: str) -> None:
    with pytest.raises(ib.BaselineError, match=f"monitor.baseline_file = 'b.json': .*{words}"):
        choose(file="b.json", file_text=text)


def test_a_file_of_another_analysis_is_refused_a_stored_one_unused(learned: ib.Baseline
                                                                   ) -> None:
    with pytest.raises(ib.BaselineError, match=r"tsa_revs = 10, but monitor\.tsa_revs = 4"):
        choose(file="b.json", file_text=learned.to_json(), tsa_revs=4)
    c = choose(stored_indicators=learned, tsa_revs=4)
    assert c.indicators is None and "not used" in c.describe()
