"""The monitor's tooth-fault judgement (common/monitoring/tooth_fault_policy.py) and flag hysteresis
(common/monitoring/alert_flags.py), without a bus: learning gate, control-transient allowance,
evidence and alarm thresholds, hysteresis, and the command history the ringing comes from."""

from __future__ import annotations

import math

import numpy as np
import pytest

from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring.alert_flags import AlertFlags
from meshguard.common.monitoring.tooth_fault_policy import (
    CommandHistory,
    ToothFaultPolicy,
    ToothFaultState,
    ToothVerdict,
)

# the report's mesh: m = 12 kg, ζ = 0.03, ω_n = √(5e8/12), 600 RPM
MESH = {"mass_kg": 12.0, "damping_ratio": 0.03, "natural_rad_per_s": math.sqrt(5e8 / 12),
        "revolution_s": 0.1}
POLICY = ToothFaultPolicy(floor_m_per_s2=0.01, baseline_revs=5, **MESH)
# the force step (N) whose ringing has an rms of 1 m/s² over a revolution
ONE_MS2_STEP_N = 1.0 / POLICY.ringing_rms(1.0)


def feed(state: ToothFaultState, residuals: list[float], *, first_rev: int = POLICY.skip_revs,
         steps: list[float] | None = None, policy: ToothFaultPolicy = POLICY
         ) -> tuple[ToothFaultState, list[ToothVerdict]]:
    verdicts = []
    for i, value in enumerate(residuals):
        step = 0.0 if steps is None else steps[i]
        state, verdict = policy.update(state, rev=first_rev + i, residual_rms_m_per_s2=value,
                                       command_step_n=step)
        verdicts.append(verdict)
    return state, verdicts


def learned(median: float = 1.0, mad: float = 0.05) -> ToothFaultState:
    return POLICY.initial_state(fd.Baseline(median, mad, 10))


def test_the_baseline_is_learned_after_the_start_up_revolution_over_baseline_revs() -> None:
    """Rev 0 (the start-up ringing, 100 m/s² here) is never learned from; revs 1–5 are,
    and the baseline completes on rev 5 with their median."""
    state, verdicts = feed(POLICY.initial_state(), [100.0, 1.0, 1.2, 0.8, 1.1, 0.9, 50.0],
                           first_rev=0)
    assert [v.learned is not None for v in verdicts] == [False] * 5 + [True, False]
    base = verdicts[5].learned
    assert base is not None and base.revs == 5
    assert base.median_m_per_s2 == pytest.approx(1.0)
    assert base.scaled_mad_m_per_s2 == pytest.approx(1.4826 * 0.1)
    assert state.baseline == base
    # judged from the revolution that completed it: 50 m/s² is evidence
    assert verdicts[5].change is None and verdicts[6].change == "raise"


def test_no_judgement_before_a_baseline() -> None:
    state, verdicts = feed(POLICY.initial_state(), [0.0, 5.0, 5.0, 5.0], first_rev=0)
    assert all(v.change is None and not v.evidence and v.ratio is None for v in verdicts)
    assert state.alert == fd.Hysteresis(POLICY.clear_revs)


def test_revolutions_with_a_large_command_step_are_not_learned_from() -> None:
    """A step whose ringing (rms) exceeds the revolution's own residual rms is a control
    transient for learning; one below it is learned."""
    residuals = [9.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7]
    steps = [0.0, 0.0, 1.5 * ONE_MS2_STEP_N, 1.2 * ONE_MS2_STEP_N, 0, 0, 0, 0]
    state, verdicts = feed(POLICY.initial_state(), residuals, steps=steps, first_rev=0)
    assert verdicts[2].ringing_rms_m_per_s2 == pytest.approx(1.5)
    assert state.learner.values == (1.1, 1.3, 1.4, 1.5, 1.6)  # rev 2 skipped, rev 3 not
    assert [v.learned is not None for v in verdicts].index(True) == 6


def test_large_transients_are_counted_and_not_judged_small_ones_judged_above_the_ringing(
        ) -> None:
    """Beyond 3× the healthy level a transient is not judged at all; below it, the ringing
    adds to the expected residual in quadrature, so a residual that the ringing explains is
    not evidence, and a fault's on top of it is."""
    state, verdicts = feed(learned(), [10.0, 2.8, 4.0], steps=[
        3.5 * ONE_MS2_STEP_N, 2.5 * ONE_MS2_STEP_N, 2.5 * ONE_MS2_STEP_N])
    assert [v.transient for v in verdicts] == [True, False, False]
    assert state.transients == 1
    assert verdicts[0].change is None and not verdicts[0].evidence  # 10 m/s² unjudged
    # expected √(1 + 2.5²) = 2.69; threshold 2.69 + 6·0.05 = 2.99 (and 1.5 × 2.69 = 4.04)
    assert not verdicts[1].evidence
    assert not verdicts[2].evidence  # 4.0 < 4.04: the factor binds
    state, verdicts = feed(state, [4.1], steps=[2.5 * ONE_MS2_STEP_N])
    assert verdicts[0].evidence and verdicts[0].change == "raise"


def test_before_a_baseline_transients_are_judged_against_the_floor() -> None:
    state, verdicts = feed(POLICY.initial_state(), [1.0],
                           steps=[0.031 / POLICY.ringing_rms(1.0)])
    assert verdicts[0].transient and state.transients == 1
    state, verdicts = feed(POLICY.initial_state(), [1.0],
                           steps=[0.029 / POLICY.ringing_rms(1.0)])
    assert not verdicts[0].transient


@pytest.mark.parametrize(("residual", "evidence"), [
    (1.29, False), (1.31, False), (1.49, False), (1.51, True)])
def test_evidence_needs_sigma_spreads_and_the_factor(residual: float, evidence: bool) -> None:
    """Median 1, scaled MAD 0.05: 6 spreads give 1.3, the factor 1.5 binds."""
    _, verdicts = feed(learned(), [residual])
    assert verdicts[0].evidence is evidence


def test_evidence_with_a_wide_spread_needs_the_spreads() -> None:
    _, verdicts = feed(learned(mad=0.2), [2.1, 2.3])  # 1 + 6·0.2 = 2.2
    assert [v.evidence for v in verdicts] == [False, True]


def test_the_floor_and_the_healthy_level() -> None:
    """A noise-free baseline is round-off: evidence needs the floor, and the ratio is over
    the floor, not over the round-off."""
    state = POLICY.initial_state(fd.Baseline(1e-9, 1e-10, 10))
    _, verdicts = feed(state, [0.009, 0.02, 0.031])
    assert [v.evidence for v in verdicts] == [False, True, True]
    assert verdicts[1].ratio == pytest.approx(2.0)
    assert [v.severity for v in verdicts[1:]] == ["warning", "alarm"]  # 3.1× the floor
    assert POLICY.threshold_ratio(fd.Baseline(1e-9, 1e-10, 10)) == pytest.approx(1.0)
    assert POLICY.threshold_ratio(fd.Baseline(1.0, 0.1, 10)) == pytest.approx(1.6)


def test_alarm_from_three_times_the_healthy_level() -> None:
    _, warn = feed(learned(), [2.9])
    _, alarm = feed(learned(), [3.0])
    assert warn[0].change == alarm[0].change == "raise"
    assert (warn[0].severity, alarm[0].severity) == ("warning", "alarm")
    assert alarm[0].ratio == pytest.approx(3.0)


def test_hysteresis_raises_once_and_clears_after_five_quiet_judged_revolutions() -> None:
    """Unjudged (transient) revolutions neither count as quiet nor as evidence."""
    big = 3.5 * ONE_MS2_STEP_N
    state, verdicts = feed(learned(), [2.0, 2.0, 1.0, 1.0, 9.0, 1.0, 1.0, 1.0, 1.0, 1.0],
                           steps=[0, 0, 0, 0, big, 0, 0, 0, 0, 0])
    assert [v.change for v in verdicts] == ["raise"] + [None] * 6 + ["clear", None, None]
    assert not state.alert.active


def test_an_alert_restored_as_active_is_not_raised_again_and_can_clear() -> None:
    state = POLICY.initial_state(fd.Baseline(1.0, 0.05, 10), active=True)
    state, verdicts = feed(state, [2.0] + [1.0] * 5)
    assert [v.change for v in verdicts] == [None] * 5 + ["clear"]


def test_a_zero_healthy_level_never_divides_by_zero() -> None:
    policy = ToothFaultPolicy(floor_m_per_s2=0.0, baseline_revs=1, **MESH)
    state = policy.initial_state(fd.Baseline(0.0, 0.0, 3))
    _, verdicts = feed(state, [0.0, 1e-6], policy=policy)
    assert verdicts[0].ratio is None and not verdicts[0].evidence
    assert verdicts[1].evidence and verdicts[1].severity == "alarm"
    assert policy.threshold_ratio(fd.Baseline(0.0, 0.0, 3)) is None


def test_a_non_finite_residual_is_neither_learned_nor_judged() -> None:
    state, verdicts = feed(POLICY.initial_state(), [1.0, math.nan, 1.0], first_rev=1)
    assert state.learner.values == (1.0, 1.0)
    state, verdicts = feed(learned(), [math.nan, math.inf])
    assert not any(v.evidence for v in verdicts) and not state.alert.active


def test_ringing_of_a_step_has_the_closed_form_rms() -> None:
    """(ΔF/m)·e^{−ζω_n t}·cos ω_d t sampled finely over a revolution has the predicted rms
    (the cos² averages to ½ over the many ringing periods)."""
    t = np.linspace(0.0, 0.1, 2_000_001)
    wn = MESH["natural_rad_per_s"]
    for zeta in (0.03, 0.0005):  # well damped within a revolution, and barely
        x = 100.0 / 12.0 * np.exp(-zeta * wn * t) * np.cos(wn * math.sqrt(1 - zeta**2) * t)
        policy = ToothFaultPolicy(floor_m_per_s2=0.01, baseline_revs=5,
                                  **{**MESH, "damping_ratio": zeta})
        assert policy.ringing_rms(100.0) == pytest.approx(math.sqrt(np.mean(x**2)), rel=2e-2)
    undamped = ToothFaultPolicy(floor_m_per_s2=0.01, baseline_revs=5,
                                **{**MESH, "damping_ratio": 0.0})
    assert undamped.ringing_rms(12.0) == pytest.approx(math.sqrt(0.5))


def test_command_history_steps_the_applied_commands_with_the_delay() -> None:
    """With delay 1 the command computed after rev i applies from rev i + 2: the step at the
    start of rev 12 is between the commands computed after revs 10 and 9."""
    h = CommandHistory(delay_revs=1)
    for rev, c in [(8, [0, 0]), (9, [1 + 1j, 0]), (10, [4 + 1j, 2j]), (11, [9, 9])]:
        h = h.add(rev, np.array(c, dtype=complex))
    assert h.step_n(12) == pytest.approx(3.0 + 2.0)
    assert h.step_n(11) == pytest.approx(math.sqrt(2))
    assert h.step_n(10) == 0.0  # the command applied in 9 (computed after 7) is unknown
    assert h.effort_n(10) == pytest.approx(math.sqrt(17 + 4))
    assert h.effort_n(99) == 0.0
    assert CommandHistory(delay_revs=0).add(3, [1]).add(4, [3]).step_n(5) == 2.0


def test_command_history_forgets_old_revolutions() -> None:
    h = CommandHistory(delay_revs=0, memory_revs=4)
    for rev in range(10):
        h = h.add(rev, [rev])
    assert sorted(h.commands) == [5, 6, 7, 8, 9]
    assert h.add(3, [0]).commands.keys() >= {5, 9}  # a late old one does not evict newer


def test_alert_flags_raise_clear_and_restore() -> None:
    flags = AlertFlags(clear_revs=2)
    changes = []
    for kind, flagged in [("watchdog", True), ("actuator_saturation", False),
                          ("watchdog", True), ("watchdog", False), ("actuator_saturation", True),
                          ("watchdog", False), ("watchdog", False)]:
        flags, change = flags.update(kind, flagged)
        changes.append(change)
    assert changes == ["raise", None, None, None, "raise", "clear", None]
    assert flags.active("actuator_saturation") and not flags.active("watchdog")
    restored = AlertFlags.restored(["watchdog"], clear_revs=2)
    restored, change = restored.update("watchdog", True)
    assert change is None
    restored, _ = restored.update("watchdog", False)
    assert restored.update("watchdog", False)[1] == "clear"


def test_alert_flags_on_a_count_flag_its_growth() -> None:
    flags = AlertFlags(clear_revs=2)
    out = []
    for total in [0, 0, 3, 3, 5, 5, 5]:
        flags, change, grown = flags.update_count("sensor_gap", total)
        out.append((change, grown))
    assert out == [(None, 0), (None, 0), ("raise", 3), (None, 0), (None, 2), (None, 0),
                   ("clear", 0)]


@pytest.mark.parametrize(("kw", "match"), [
    ({"floor_m_per_s2": -1.0}, "floor"), ({"baseline_revs": 0}, "baseline_revs"),
    ({"evidence_factor": 0.5}, "evidence_factor"), ({"mass_kg": 0.0}, "mass_kg"),
    ({"damping_ratio": math.nan}, "damping_ratio"), ({"clear_revs": 0}, "clear_revs")])
def test_bad_parameters_are_refused(kw: dict[str, float], match: str) -> None:
    params: dict[str, float] = {"floor_m_per_s2": 0.01, "baseline_revs": 5, **MESH, **kw}
    with pytest.raises(ValueError, match=match):
        ToothFaultPolicy(**params)  # type: ignore[arg-type]


def test_a_given_baseline_does_not_judge_the_start_up_revolution() -> None:
    """A stream's revolution 0 rings from rest; with a baseline from a file or an earlier run
    it used to be judged at once (a false ALARM "around 0°"). From ``skip_revs`` on it is."""
    _, verdicts = feed(learned(), [80.0, 1.0, 80.0], first_rev=0)
    assert [v.change for v in verdicts] == [None, None, "raise"]
    assert not verdicts[0].evidence and verdicts[2].evidence


def test_the_first_computed_command_steps_from_the_zero_start_up_commands() -> None:
    """Revolutions 0 … delay_revs run on the controller's zero start-up commands: the first
    command computed (after revolution 0, applied from 1 + delay_revs) is a step from zero,
    not an unknown one (which hid that revolution's ringing and raised a false ALARM)."""
    h = CommandHistory(delay_revs=1).add(0, [3 + 4j])
    assert h.step_n(2) == 5.0
    assert h.step_n(4) == 0.0  # later unknowns stay unknown
