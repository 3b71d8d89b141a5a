"""The monitor's judgement without a bus (common/monitoring/pipeline.py): the layout of a
stream asked for with back-off (skipped and counted until known, a new stream described
afresh), the learning gates, and the alerts it decides -- raised once, cleared after quiet
revolutions, worded once (common/monitoring/alert_wording.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from meshguard.common.config import Config, override
from meshguard.common.dsp.revolution import Revolution
from meshguard.common.monitoring import alert_wording as wording
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring import indicator_baseline as ib
from meshguard.common.monitoring.monitor_baseline import BaselineChoice
from meshguard.common.monitoring.pipeline import (
    LayoutRetry,
    MonitorPipeline,
    MonitorState,
    Output,
)
from meshguard.common.wire.messages import AllocatorState, ControllerState
from meshguard.common.wire.sensor_layout import SensorLayout
from meshguard.services.monitor.service import monitor_pipeline

SPR, TEETH = 512, 16
CFG = override(Config(), monitor={"tsa_revs": 2})
PIPE = replace(monitor_pipeline(CFG), layout_retry=LayoutRetry(1.0, 8.0))
LEARN = CFG.monitor.learn_revs  # 21 revolutions with TSAs of 2
ONE = SensorLayout(("ch0",), ("housing",), (0.0,))
LEARNED = BaselineChoice(None, None, None, "learned", "learned", None)
THETA = 2 * np.pi * np.arange(SPR) / SPR


def layout(*names: str) -> SensorLayout:
    return SensorLayout(names, ("housing",) * len(names), (0.0,) * len(names))


def described(state: MonitorState | None = None, where: SensorLayout = ONE, epoch: int = 1
              ) -> MonitorState:
    """``state`` (default: a fresh start) on stream ``epoch``, described as ``where``."""
    state, ask = PIPE.on_stream(state or PIPE.start(LEARNED), epoch, now_s=0.0)
    assert ask
    state, _ = PIPE.on_layout(state, where)
    return state


class Feed:
    """Revolutions of a healthy gear (mesh order 16 plus noise) into the pipeline, with an
    impact on a row where asked; every output kept by revolution."""

    def __init__(self, state: MonitorState) -> None:
        self.state = state
        self.rng = np.random.default_rng(0)
        self.rev = 0
        self.outputs: dict[int, Output] = {}

    def revs(self, n: int, *, rows: int = 1, impact: bool = False, lost: int = 0,
             command: float | None = None) -> Feed:
        for _ in range(n):
            samples = np.cos(TEETH * THETA) + 0.05 * self.rng.standard_normal((rows, SPR))
            if impact:
                samples[-1, 40:48] += 3.0 * np.exp(-np.arange(8) / 2.0)
            if command is not None:
                self.state, _ = PIPE.on_controller(self.state, controller(self.rev, command))
            self.state, out = PIPE.on_revolution(self.state, Revolution(self.rev, samples, 0.0),
                                                 lost=lost, rejected=0)
            self.outputs[self.rev] = out
            self.rev += 1
        return self

    def alerts(self, kind: str) -> list[wording.AlertDecision]:
        return [a for out in self.outputs.values() for a in out.alerts if a.kind == kind]

    def first(self, part: str) -> int | None:
        """The first revolution whose output has ``part`` (a field of Output)."""
        return min((r for r, out in self.outputs.items() if getattr(out, part) is not None),
                   default=None)


def controller(rev: int, command: float = 0.0, *, diverged: bool = False) -> ControllerState:
    return ControllerState(
        rig="rig1", seq=rev, rev=rev, mode="adaptive", cost=2.0, orders=(16,),
        error_amplitude=np.zeros(1), command_w=np.array([command]), command_v=np.zeros(1),
        path_re=np.zeros(1), path_im=np.zeros(1), late=0, rejected=0, gaps=0, clipped=False,
        watchdog=False, diverged=diverged)


def allocator(rev: int, *, clipped: bool = False, watchdog: bool = False) -> AllocatorState:
    return AllocatorState(rig="rig1", seq=rev, rev=rev, peak_force_n=123.4, max_residual=0.0,
                          clipped=clipped, watchdog=watchdog, rejected=0, stale=0)


# -- the stream's layout -----------------------------------------------------------------------


def test_no_question_before_a_block_and_one_at_the_first() -> None:
    state, ask = PIPE.on_stream(PIPE.start(LEARNED), None, now_s=0.0)
    assert not ask
    assert PIPE.on_stream(state, 5, now_s=0.0)[1]


def test_an_undescribed_stream_is_asked_about_again_with_back_off() -> None:
    """Asked at once, then after 1, 2, 4, 8, 8 … s (first_s 1, max_s 8)."""
    state, asked = PIPE.start(LEARNED), []
    for tenth in range(400):
        state, ask = PIPE.on_stream(state, 1, now_s=tenth / 10)
        if ask:
            asked.append(tenth / 10)
            state, _ = PIPE.on_layout(state, None)
    assert asked == [0.0, 1.0, 3.0, 7.0, 15.0, 23.0, 31.0, 39.0]


def test_an_undescribed_stream_is_skipped_counted_and_warned_about_once() -> None:
    state, ask = PIPE.on_stream(PIPE.start(LEARNED), 1, now_s=0.0)
    state, first = PIPE.on_layout(state, None)
    state, ask = PIPE.on_stream(state, 1, now_s=5.0)
    state, again = PIPE.on_layout(state, None)
    assert ask and [n.level for n in first.notes] == ["warning"] and again.notes == ()
    assert "sensor/info" in first.notes[0].text
    feed = Feed(state).revs(4)
    assert all(out == Output() for out in feed.outputs.values())
    assert feed.state.layout_unknown_revs == 4
    state, _ = PIPE.on_layout(feed.state, ONE)  # described at last: analysed, still counted
    metrics = Feed(state).revs(1).outputs[0].metrics
    assert metrics is not None and metrics.values["layout_unknown_revs"] == 4
    assert not PIPE.on_stream(state, 1, now_s=100.0)[1]  # known: never asked again


def test_a_stream_that_cannot_be_analysed_is_skipped_with_the_reason() -> None:
    pipe = replace(PIPE, channels=("mic",))
    state, _ = pipe.on_stream(pipe.start(LEARNED), 1, now_s=0.0)
    state, out = pipe.on_layout(state, layout("a1", "a2"))
    assert state.stream.plan is None and "'mic' is not in the sensor stream" in out.notes[0].text


def test_a_new_stream_is_described_afresh() -> None:
    feed = Feed(described(where=layout("a1", "a2", "a3", "a4"))).revs(3, rows=4)
    state, ask = PIPE.on_stream(feed.state, 2, now_s=0.0)  # the sensor node restarted
    assert ask and state.stream.plan is None and state.history == ()
    assert PIPE.on_revolution(state, Revolution(0, np.zeros((1, SPR)), 0.0), lost=0,
                              rejected=0)[0].layout_unknown_revs == 1
    state, out = PIPE.on_layout(state, layout("mic"))
    assert "analysing mic, primary mic" in out.notes[0].text
    metrics = Feed(state).revs(2).outputs[1].metrics  # a TSA of 2: indicators from rev 1
    assert metrics is not None and "kurtosis@mic" in metrics.values
    assert "kurtosis@a3" not in metrics.values


@pytest.mark.parametrize(("names", "goes_on"), [(("ch0",), True), (("other",), False)])
def test_a_restarted_stream_of_the_same_signals_goes_on_learning(
        names: tuple[str, ...], goes_on: bool) -> None:
    feed = Feed(described()).revs(10)
    feed.state = described(feed.state, layout(*names), epoch=2)
    feed.revs(LEARN - 10)
    assert (feed.state.judge is not None) == goes_on


# -- learning gates ---------------------------------------------------------------------------


def test_both_baselines_are_learned_once_and_the_file_handed_out_when_both_are_known() -> None:
    choice = replace(LEARNED, write_to="baseline.json")
    feed = Feed(described(PIPE.start(choice))).revs(LEARN + 10)
    tooth, indicators = feed.first("tooth_baseline"), feed.first("indicator_baseline")
    assert tooth == CFG.monitor.baseline_revs  # revolutions 1…10: the start-up skipped
    assert indicators == LEARN - 1
    assert [r for r, o in feed.outputs.items() if o.tooth_baseline or o.indicator_baseline
            ] == [tooth, indicators]
    [file] = [o.baseline_file for o in feed.outputs.values() if o.baseline_file]
    assert feed.first("baseline_file") == max(tooth, indicators)
    assert file.path == "baseline.json" and file.baseline.channels == ("ch0",)
    assert file.baseline.tooth_fault == ib.ToothFaultSection("ch0", feed.state.tooth.baseline)


def test_no_baseline_file_without_write_to() -> None:
    assert Feed(described()).revs(LEARN + 10).first("baseline_file") is None


def test_a_command_step_restarts_the_indicator_learning() -> None:
    """The controller's first command is a step from zero at revolution 1 + delay; a later
    one at 10 + 1 + delay: each starts the learning again."""
    delay = CFG.controller.delay_revs
    steady = Feed(described()).revs(LEARN + 40, command=1.0)
    assert steady.first("indicator_baseline") == 1 + delay + LEARN
    stepped = Feed(described()).revs(10, command=1.0).revs(LEARN + 40, command=2.0)
    assert stepped.first("indicator_baseline") == 10 + 1 + delay + LEARN
    unsteady = Feed(described())
    for i in range(LEARN + 40):
        unsteady.revs(1, command=1.0 + (i % 2))  # a converging controller, say
    assert unsteady.first("indicator_baseline") is None


def test_a_given_baseline_is_not_learned_again() -> None:
    learned = Feed(described()).revs(LEARN)
    assert learned.state.judge is not None and learned.state.tooth.baseline is not None
    choice = replace(LEARNED, indicators=learned.state.judge.baseline,
                     tooth=learned.state.tooth.baseline)
    again = Feed(described(PIPE.start(choice))).revs(LEARN + 5)
    assert again.first("indicator_baseline") is None and again.first("tooth_baseline") is None
    metrics = again.outputs[LEARN].metrics
    assert metrics is not None and metrics.values["indicators_judged"] > 0


# -- alerts -----------------------------------------------------------------------------------


def test_a_tooth_fault_is_raised_located_worded_and_cleared() -> None:
    feed = Feed(described()).revs(30).revs(5, impact=True).revs(10)
    raised, cleared = feed.alerts("tooth_fault")
    assert (raised.rev, raised.severity, raised.cleared) == (30, "alarm", False)
    assert raised.location is not None and raised.tooth == fd.tooth_index(
        raised.location.angle_deg, TEETH)
    assert raised.message.startswith(f"Tooth {raised.tooth} (around "
                                     f"{raised.location.angle_deg:.0f}° of shaft angle")
    assert 20 <= raised.location.angle_deg <= 40  # the impact at samples 40–48 (28°–34°)
    assert raised.evidence["residual_ratio"] > raised.evidence["threshold_ratio"]
    assert cleared.rev == 35 + PIPE.tooth.clear_revs - 1 and cleared.severity == "info"
    assert cleared.cleared and cleared.location is None and cleared.tooth is None
    assert "has gone" in cleared.message


def test_an_indicator_excursion_is_raised_per_signal_and_named() -> None:
    feed = Feed(described(where=layout("a1", "a2"))).revs(LEARN, rows=2)
    feed.revs(20, rows=2, impact=True)
    raised = feed.alerts("indicator_excursion")
    assert raised and all(a.severity == "alarm" and not a.cleared for a in raised)
    for a in raised:
        [key] = [k for k in a.evidence if "@" in k]
        indicator, _, signal = key.partition("@")
        assert signal == "a2" and a.message.startswith(f"Indicator {indicator} of a2 = ")
        assert {"baseline_median", "baseline_scale", "scale_units"} <= a.evidence.keys()


def test_control_flags_raise_once_and_clear_after_quiet_reports() -> None:
    state = PIPE.start(LEARNED)
    decisions = []
    for rev, diverged in enumerate([False, True, True] + [False] * PIPE.tooth.clear_revs):
        state, out = PIPE.on_controller(state, controller(rev, diverged=diverged))
        decisions += out.alerts
    raised, cleared = decisions
    assert (raised.kind, raised.rev, raised.severity) == ("control_diverged", 1, "alarm")
    assert "safe state" in raised.message and raised.evidence == {"cost_m2_per_s4": 2.0}
    assert (cleared.rev, cleared.severity, cleared.cleared) == (2 + PIPE.tooth.clear_revs,
                                                                "info", True)


def test_clipping_and_the_watchdog_are_two_alerts() -> None:
    _, out = PIPE.on_allocator(PIPE.start(LEARNED), allocator(3, clipped=True, watchdog=True))
    assert [(a.kind, a.severity) for a in out.alerts] == [("actuator_saturation", "warning"),
                                                          ("watchdog", "warning")]
    assert "peak 123 N" in out.alerts[0].message


def test_alerts_an_earlier_run_left_raised_are_not_raised_again_but_cleared() -> None:
    state = PIPE.start(LEARNED, active_kinds={"watchdog", "sensor_gap"})
    state, out = PIPE.on_allocator(state, allocator(1, watchdog=True))
    assert out.alerts == ()
    for rev in range(2, 2 + PIPE.tooth.clear_revs):
        state, out = PIPE.on_allocator(state, allocator(rev))
    assert [(a.kind, a.cleared) for a in out.alerts] == [("watchdog", True)]


def test_lost_samples_raise_a_sensor_gap_until_the_stream_is_complete() -> None:
    feed = Feed(described()).revs(3).revs(1, lost=2).revs(PIPE.tooth.clear_revs, lost=2)
    raised, cleared = feed.alerts("sensor_gap")
    assert (raised.rev, raised.evidence) == (3, {"gaps": 2.0})
    assert "(2 revolution(s) or blocks)" in raised.message
    assert cleared.rev == 3 + PIPE.tooth.clear_revs and cleared.cleared


def test_metrics_every_revolution_and_images_every_tfd_every_revs() -> None:
    feed = Feed(described()).revs(21)
    assert all(out.metrics is not None for out in feed.outputs.values())
    framed = [r for r, out in feed.outputs.items() if out.frames]
    assert framed == [0, 10, 20]
    frame = feed.outputs[10].frames[0]
    assert frame.image.dtype == np.float32 and frame.image.shape[0] == PIPE.image_orders


def test_a_clearing_is_info_and_evidence_keeps_finite_values_only() -> None:
    raised = wording.decide("watchdog", "raise", 4, "alarm", "up", "down",
                            {"a": 1.0, "b": math.nan, "c": None, "d": math.inf})
    cleared = wording.decide("watchdog", "clear", 5, "alarm", "up", "down", {"a": 1.0})
    assert (raised.severity, raised.message, dict(raised.evidence)) == ("alarm", "up",
                                                                        {"a": 1.0})
    assert (cleared.severity, cleared.message, cleared.cleared) == ("info", "down", True)


def test_excursion_wording_names_the_indicator_the_signal_and_the_ratio() -> None:
    policy = ib.ExcursionPolicy()
    event = ib.ExcursionEvent(type="indicator_excursion", channel="a1", indicator="nb4",
                              value=6.0, baseline_median=3.0, baseline_scale=0.25,
                              scale_units=12.0, rev=7)
    raised = wording.indicator_excursion(event, policy)
    assert raised.message == ("Indicator nb4 of a1 = 6 is off its healthy baseline 3 ± 0.25 "
                              "(+12.0 scales, ×2.00) for 12 revolutions: the gear's condition "
                              "has changed; inspect it.")
    assert raised.evidence == {"nb4@a1": 6.0, "baseline_median": 3.0, "baseline_scale": 0.25,
                               "scale_units": 12.0}
    cleared = wording.indicator_excursion(replace(event, type="indicator_excursion_cleared",
                                                  value=3.1, scale_units=0.4), policy)
    assert cleared.cleared and cleared.message == ("Indicator nb4 of a1 = 3.1 is back within 3 "
                                                   "scales of its baseline 3 ± 0.25.")


def test_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="window_revs=0"):
        replace(PIPE, window_revs=0)
    with pytest.raises(ValueError, match="first_s"):
        LayoutRetry(5.0, 1.0)
    assert isinstance(PIPE, MonitorPipeline)
