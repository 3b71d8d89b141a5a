"""Indicator baseline and excursion judgement: synthetic gears (a tooth fault raises and
clears an excursion, one bad revolution does not), the baseline file, and the real check on
the GFD recordings: a baseline learned on the first half of the healthy h30hz0 raises nothing
on its second half and an indicator_excursion on the broken-tooth b30hz0.

``python -m tests.test_indicator_baseline`` prints the GFD separation table."""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest

from meshguard.common.dsp.order_tracking import order_track
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.sources.recordings import read_recording
from tests.conftest import GFD, needs_gfd

SPR = 256
TEETH = 16
K = 10
GFD_HALF_S = 88832 / 12800 / 2


def gear_revolutions(revs: int, *, seed: int, fault_from: int | None = None,
                     fault_until: int | None = None, channels: int = 2) -> np.ndarray:
    """(channels, revs, SPR) angle-domain revolutions: mesh harmonics and noise; from
    ``fault_from`` to ``fault_until`` channel 1 gets a once-per-revolution tooth impact."""
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * np.arange(SPR) / SPR
    clean = np.cos(TEETH * theta) + 0.4 * np.cos(2 * TEETH * theta + 0.3)
    out = clean + 0.3 * rng.standard_normal((channels, revs, SPR))
    impact = np.zeros(SPR)
    impact[40:48] = 1.5 * np.exp(-np.arange(8) / 2.0) * np.cos(2 * np.pi * np.arange(8) / 3)
    if fault_from is not None:
        out[1, fault_from:fault_until] += impact
    return out


def judge_run(baseline: ib.Baseline, revolutions: np.ndarray, channels: tuple[str, ...],
              policy: ib.ExcursionPolicy | None = None
              ) -> tuple[list[ib.ExcursionEvent], list[ib.ChannelIndicators]]:
    """Every TSA of ``K`` revolutions (one ending at each revolution) through the judge."""
    judge = ib.ExcursionJudge(baseline, policy or ib.ExcursionPolicy())
    events, values = [], []
    for rev in range(baseline.tsa_revs, revolutions.shape[1] + 1):
        window = revolutions[:, rev - baseline.tsa_revs:rev]
        indicators = ib.window_indicators(window, channels=channels, teeth=baseline.teeth,
                                          reference=baseline.reference)
        judge, new = judge.update(indicators, rev=rev - 1)
        events += new
        values.append(indicators)
    return events, values


CH = ("a1", "a2")


@pytest.fixture(scope="module")
def synthetic_baseline() -> ib.Baseline:
    return ib.learn_baseline(gear_revolutions(80, seed=1), channels=CH, teeth=TEETH,
                             tsa_revs=K)


def test_healthy_gear_raises_nothing(synthetic_baseline: ib.Baseline) -> None:
    events, _ = judge_run(synthetic_baseline, gear_revolutions(150, seed=2), CH)
    assert events == []


def test_tooth_fault_raises_and_clears(synthetic_baseline: ib.Baseline) -> None:
    policy = ib.ExcursionPolicy()
    revs = gear_revolutions(160, seed=3, fault_from=40, fault_until=100)
    events, _ = judge_run(synthetic_baseline, revs, CH, policy)
    raised = [e for e in events if e.type == "indicator_excursion"]
    cleared = [e for e in events if e.type == "indicator_excursion_cleared"]
    assert raised and {e.channel for e in raised} == {"a2"}, events
    first = min(e.rev for e in raised)
    assert 40 + policy.raise_revs - 1 <= first < 40 + policy.raise_revs + K, first
    event = raised[0]
    base = synthetic_baseline.indicators["a2"][event.indicator]
    assert (event.baseline_median, event.baseline_scale) == (base.median, base.scale)
    assert abs(event.scale_units) > policy.scale_units
    assert math.isclose(event.scale_units, (event.value - base.median) / base.scale)
    assert {(e.channel, e.indicator) for e in cleared} == {(e.channel, e.indicator)
                                                           for e in raised}
    assert all(c.rev >= 100 + policy.clear_revs - 1 for c in cleared)


def test_one_bad_revolution_raises_nothing(synthetic_baseline: ib.Baseline) -> None:
    """An impact in one revolution sits in K consecutive TSAs: raise_revs > K ignores it;
    with raise_revs < K the same revolution would raise (the hysteresis is what helps)."""
    revs = gear_revolutions(100, seed=4, fault_from=50, fault_until=51)
    revs[1, 50] *= 4.0
    assert judge_run(synthetic_baseline, revs, CH)[0] == []
    hasty = ib.ExcursionPolicy(raise_revs=K // 2)
    assert judge_run(synthetic_baseline, revs, CH, hasty)[0] != []


def test_na4_reference_is_the_healthy_gear(synthetic_baseline: ib.Baseline) -> None:
    """NA4 of a monitor started on a faulty gear: against the healthy reference it is high;
    with its own (faulty) history it would look normal."""
    faulty = gear_revolutions(K, seed=5, fault_from=0)
    healthy_ref = ib.window_indicators(faulty, channels=CH, teeth=TEETH,
                                       reference=synthetic_baseline.reference)
    own_history = ib.window_indicators(faulty, channels=CH, teeth=TEETH, reference={})
    base = synthetic_baseline.indicators["a2"]["na4"]
    assert healthy_ref["a2"]["na4"] > base.median + 6 * base.scale
    assert own_history["a2"]["na4"] < healthy_ref["a2"]["na4"] / 2


def test_undefined_indicator_is_left_out() -> None:
    revs = gear_revolutions(40, seed=6)
    revs[0] = 0.0  # a dead channel: kurtosis, fm0, ... undefined
    baseline = ib.learn_baseline(revs, channels=CH, teeth=TEETH, tsa_revs=K)
    assert "kurtosis" not in baseline.indicators["a1"]
    assert set(baseline.indicators["a2"]) == set(ib.INDICATORS)
    values = ib.window_indicators(revs[:, :K], channels=CH, teeth=TEETH,
                                  reference=baseline.reference)
    assert all(math.isfinite(v) for ch in values.values() for v in ch.values())
    assert judge_run(baseline, revs, CH)[0] == []


def test_baseline_file_round_trip(synthetic_baseline: ib.Baseline) -> None:
    text = synthetic_baseline.to_json()
    assert ib.Baseline.from_json(text) == synthetic_baseline
    data = json.loads(text)
    assert data["format"] == ib.FORMAT and data["channels"]["a1"]["reference"]["na4"][
        "runs"] == 80 - K + 1


def _edit(path: tuple[str, ...], value: object):  # type: ignore[no-untyped-def]
    def apply(data: dict) -> None:  # type: ignore[type-arg]
        for key in path[:-1]:
            data = data[key]
        if value is _DELETE:
            del data[path[-1]]
        else:
            data[path[-1]] = value
    return apply


_DELETE = object()
BAD_FILES = [
    ("format", _edit(("format",), "other"), "not a meshguard.indicator_baseline"),
    ("version", _edit(("version",), 2), "version 1"),
    ("teeth", _edit(("teeth",), 0), "teeth=0"),
    ("NaN median", _edit(("channels", "a1", "indicators", "rms", "median"), float("nan")),
     "a1.rms.median"),
    ("negative scale", _edit(("channels", "a1", "indicators", "rms", "scale"), -1.0),
     "a1.rms.scale"),
    ("unknown indicator", _edit(("channels", "a1", "indicators", "zz"),
                                {"median": 1.0, "scale": 1.0}), "unknown indicator 'zz'"),
    ("no reference", _edit(("channels", "a1", "reference"), _DELETE), "reference"),
    ("zero runs", _edit(("channels", "a2", "reference", "nb4", "runs"), 0), "runs"),
    ("no channels", _edit(("channels",), {}), "channels"),
    ("string", _edit(("tsa_revs",), "10"), "tsa_revs"),
]


@pytest.mark.parametrize(("edit", "words"), [b[1:] for b in BAD_FILES],
                         ids=[b[0] for b in BAD_FILES])
def test_bad_baseline_file(synthetic_baseline: ib.Baseline, edit, words: str  # type: ignore[no-untyped-def]
                           ) -> None:
    data = json.loads(synthetic_baseline.to_json())
    edit(data)
    with pytest.raises(ib.BaselineError, match=None) as info:
        ib.Baseline.from_json(json.dumps(data))
    assert words in str(info.value)


@pytest.mark.parametrize("text", ["", "[]", "{", "null", '"x"'])
def test_not_json_at_all(text: str) -> None:
    with pytest.raises(ib.BaselineError):
        ib.Baseline.from_json(text)


def test_too_few_revolutions() -> None:
    with pytest.raises(ib.BaselineError, match="at least 20"):
        ib.learn_baseline(gear_revolutions(25, seed=7), channels=CH, teeth=TEETH, tsa_revs=K)
    with pytest.raises(ib.BaselineError, match="revs=90"):
        ib.learn_baseline(gear_revolutions(60, seed=7), channels=CH, teeth=TEETH, revs=90)


@pytest.mark.parametrize("options", [{"scale_units": 0.0}, {"min_ratio": 0.5},
                                     {"raise_revs": 0}, {"clear_scale_units": 7.0}])
def test_bad_policy(options: dict[str, float]) -> None:
    with pytest.raises(ib.BaselineError):
        ib.ExcursionPolicy(**options)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------
# The real gearbox
# --------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def gfd_revolutions(name: str, start_s: float | None = None, end_s: float | None = None
                    ) -> tuple[tuple[str, ...], np.ndarray]:
    rec = read_recording(f"csv:{GFD / f'{name}.csv.gz'}", fs_hz=12800, start_s=start_s,
                         end_s=end_s)
    domain = order_track(rec.samples, fs_hz=rec.fs_hz, samples_per_rev=512, mode="mesh",
                         mesh_order=32, nominal_speed_rpm=29.75 * 60)
    return rec.channels, domain.by_revolution()


def gfd_check() -> tuple[ib.Baseline, tuple[str, ...], dict[str, tuple[list[ib.ExcursionEvent],
                                                                      list[ib.ChannelIndicators]]]]:
    channels, learn = gfd_revolutions("h30hz0", None, GFD_HALF_S)
    baseline = ib.learn_baseline(learn, channels=channels, teeth=32, tsa_revs=K)
    runs = {"h30hz0 second half": judge_run(baseline, gfd_revolutions(
                "h30hz0", GFD_HALF_S, None)[1], channels),
            "b30hz0": judge_run(baseline, gfd_revolutions("b30hz0")[1], channels)}
    return baseline, channels, runs


@needs_gfd
def test_real_gearbox_baseline_separates_broken_tooth() -> None:
    baseline, _, runs = gfd_check()
    assert baseline.learned_revs > 90
    healthy_events, _ = runs["h30hz0 second half"]
    assert healthy_events == [], healthy_events
    broken_events, _ = runs["b30hz0"]
    raised = {(e.channel, e.indicator) for e in broken_events if e.type == "indicator_excursion"}
    assert {("a1", "nb4"), ("a1", "sideband_level_factor")} <= raised, raised


def separation_table() -> str:
    """Baseline median ± scale, and the medians over each judged file with ratio and z."""
    baseline, channels, runs = gfd_check()
    lines = [f"{'channel':7} {'indicator':22} {'baseline median ± scale':>26} "
             + " ".join(f"{name:>28}" for name in runs)]
    for channel in channels:
        for name, base in baseline.indicators[channel].items():
            cells = []
            for _, values in runs.values():
                v = float(np.median([x[channel][name] for x in values]))
                z = (v - base.median) / base.scale
                cells.append(f"{v:10.4g} ×{v / base.median:5.2f} z{z:7.1f}")
            lines.append(f"{channel:7} {name:22} {base.median:12.4g} ± {base.scale:<11.3g} "
                         + " ".join(f"{c:>28}" for c in cells))
    return "\n".join(lines)


if __name__ == "__main__":
    print(separation_table())
