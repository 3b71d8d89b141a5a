"""When the monitor does not judge tooth faults, without a bus (issue 15, items 2 and 3):
two live sensor streams (one ``sensor_conflict`` alarm, raised and cleared), a drive the
allocator clipped (``actuator_saturation``), each with a few settling revolutions after, and
command steps read from what the allocator drove, whoever commanded it
(common/monitoring/tooth_fault_policy.py, pipeline.py, alert_wording.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from meshguard.common.dsp.revolution import Revolution
from meshguard.common.model.actuators import max_force_ratio
from meshguard.common.monitoring import alert_wording as wording
from meshguard.common.monitoring import fault_detection as fd
from meshguard.common.monitoring.pipeline import MonitorState, Output
from meshguard.common.monitoring.tooth_fault_policy import DriveHistory, ToothFaultPolicy
from meshguard.common.wire.messages import AllocatorState
from tests.test_monitor_pipeline import PIPE, SPR, TEETH, THETA, described

MESH = {"mass_kg": 12.0, "damping_ratio": 0.03, "natural_rad_per_s": math.sqrt(5e8 / 12),
        "revolution_s": 0.1}
POLICY = ToothFaultPolicy(floor_m_per_s2=0.01, baseline_revs=5, settle_revs=2, **MESH)
EPOCH = 7


# -- DriveHistory -------------------------------------------------------------------------------


def test_a_drive_step_is_the_peak_force_change_over_the_force_ratio() -> None:
    h = DriveHistory(force_ratio=0.5).add(EPOCH, 3, peak_force_n=10.0, clipped=False)
    assert h.step_n(EPOCH, 3) == 0.0  # the drive before is unknown
    h = h.add(EPOCH, 4, peak_force_n=1000.0, clipped=True)
    assert h.step_n(EPOCH, 4) == pytest.approx(990.0 / 0.5)
    assert h.clipped(EPOCH, 4) and not h.clipped(EPOCH, 3) and not h.clipped(EPOCH, 5)


def test_a_watchdog_ramp_is_a_step_of_the_whole_drive_held() -> None:
    """The allocator's watchdog ramps the held drive to zero within one revolution, whose peak
    is still the held drive's: its step is that drive, not the (near zero) change of peak."""
    h = (DriveHistory(force_ratio=0.5).add(EPOCH, 3, peak_force_n=120.0, clipped=False)
         .add(EPOCH, 4, peak_force_n=120.0, clipped=False, ramped=True)
         .add(EPOCH, 5, peak_force_n=0.0, clipped=False, ramped=True))
    assert h.step_n(EPOCH, 4) == pytest.approx(120.0 / 0.5)
    assert h.step_n(EPOCH, 5) == pytest.approx(120.0 / 0.5)  # from the ramp's held peak
    h = h.add(EPOCH, 6, peak_force_n=0.0, clipped=False, ramped=True)
    assert h.step_n(EPOCH, 6) == 0.0  # zero held: nothing moves
    alone = DriveHistory(force_ratio=1.0).add(EPOCH, 9, peak_force_n=7.0, clipped=False,
                                               ramped=True)
    assert alone.step_n(EPOCH, 9) == 7.0  # the revolution before unknown


def test_drives_count_in_their_own_stream_or_the_one_not_yet_named() -> None:
    h = (DriveHistory(force_ratio=1.0).add(0, 0, peak_force_n=0.0, clipped=False)
         .add(EPOCH, 1, peak_force_n=5.0, clipped=False)
         .add(EPOCH + 1, 1, peak_force_n=500.0, clipped=True))  # another stream's rev 1
    assert h.step_n(EPOCH, 1) == 5.0  # from the start-up drive (stream 0) to its own
    assert not h.clipped(EPOCH, 1) and h.clipped(EPOCH + 1, 1)
    assert h.at(None, 0) is not None and h.at(EPOCH, 2) is None


def test_the_drive_history_forgets_the_oldest_beyond_its_memory() -> None:
    h = DriveHistory(force_ratio=1.0, memory_revs=3)
    for rev in range(5):
        h = h.add(EPOCH, rev, peak_force_n=float(rev), clipped=False)
    assert [h.at(EPOCH, r) is not None for r in range(5)] == [False, False, True, True, True]
    with pytest.raises(ValueError, match="force_ratio"):
        DriveHistory(force_ratio=0.0)


# -- ToothFaultPolicy: suspensions -------------------------------------------------------------


def test_a_suspended_revolution_and_the_settling_ones_are_neither_learned_nor_judged() -> None:
    state = POLICY.initial_state(fd.Baseline(1.0, 0.05, 10))
    reasons = [None, "actuator_saturation", "actuator_saturation", None, None, None, None]
    verdicts = []
    for rev, reason in enumerate(reasons, start=5):
        state, v = POLICY.update(state, rev=rev, residual_rms_m_per_s2=1000.0, suspend=reason)
        verdicts.append(v)
    # rev 5 judged (raised); 6–7 suspended, 8–9 settling; judged again from 10
    assert [v.suspended for v in verdicts] == [None] + ["actuator_saturation"] * 4 + [None] * 2
    assert [v.change for v in verdicts] == ["raise"] + [None] * 6  # still raised, not again
    assert not any(v.evidence for v in verdicts[1:5]) and verdicts[5].evidence
    assert state.suspended_revs == 4 and state.alert.active


def test_no_baseline_is_learned_while_suspended() -> None:
    state = POLICY.initial_state()
    for rev in range(1, 20):
        state, _ = POLICY.update(state, rev=rev, residual_rms_m_per_s2=1.0,
                                 suspend="sensor_conflict")
    assert state.baseline is None and state.learner.n == 0


def test_a_suspension_does_not_reach_back_into_a_restarted_stream() -> None:
    state = POLICY.initial_state(fd.Baseline(1.0, 0.05, 10))
    state, _ = POLICY.update(state, rev=500, residual_rms_m_per_s2=1.0,
                             suspend="sensor_conflict")
    assert POLICY.suspension(state, 3, None)[1] is None  # rev 3 of a new stream
    assert POLICY.suspension(state, 502, None)[1] == "sensor_conflict"
    assert POLICY.suspension(state, 503, None)[1] is None
    with pytest.raises(ValueError, match="settle_revs"):
        ToothFaultPolicy(floor_m_per_s2=0.01, baseline_revs=5, settle_revs=-1, **MESH)


# -- the pipeline --------------------------------------------------------------------------------


class Run:
    """Revolutions of a healthy gear into the pipeline on stream ``EPOCH``; an impact (a
    tooth-fault's ringing) where asked; the stream clock's conflict flag and the allocator's
    drives as told."""

    def __init__(self) -> None:
        self.state: MonitorState = described(epoch=EPOCH)
        self.rng = np.random.default_rng(1)
        self.rev = 0
        self.outputs: dict[int, Output] = {}
        self.states: list[Output] = []  # of the allocator's states

    def revs(self, n: int, *, conflict: bool = False, impact: bool = False,
             drive_n: float | None = None, clipped: bool = False) -> Run:
        for _ in range(n):
            if drive_n is not None:
                self.state, out = PIPE.on_allocator(self.state, AllocatorState(
                    rig="rig1", seq=self.rev, rev=self.rev, peak_force_n=drive_n,
                    max_residual=0.0, clipped=clipped, watchdog=False, rejected=0, stale=0,
                    stream_epoch=EPOCH))
                self.states.append(out)
            samples = (np.cos(TEETH * THETA) + 0.05 * self.rng.standard_normal((1, SPR)))
            if impact:
                samples[0, 40:48] += 3.0 * np.exp(-np.arange(8) / 2.0)
            self.state, out = PIPE.on_revolution(
                self.state, Revolution(self.rev, samples, 0.0), lost=0, rejected=0,
                conflict=conflict)
            self.outputs[self.rev] = out
            self.rev += 1
        return self

    def alerts(self, kind: str) -> list[wording.AlertDecision]:
        return [a for out in (*self.states, *self.outputs.values()) for a in out.alerts
                if a.kind == kind]

    def metric(self, rev: int, name: str) -> float:
        metrics = self.outputs[rev].metrics
        assert metrics is not None
        return metrics.values[name]


def test_two_live_streams_raise_one_sensor_conflict_alarm_and_suspend_tooth_faults() -> None:
    """A conflict that flickers (the clock's flag off for a revolution) is one alarm; while
    it is raised, and for settle_revs after its clearing, a tooth fault's ringing is not
    judged; after that the same ringing is caught (the suspension is not blindness)."""
    run = Run().revs(20)
    run.revs(3, conflict=True, impact=True).revs(1, impact=True)
    run.revs(3, conflict=True, impact=True)
    quiet = PIPE.tooth.clear_revs
    run.revs(quiet - 1 + PIPE.tooth.settle_revs, impact=True)  # the clearing's revolution
    assert run.alerts("tooth_fault") == []
    raised, cleared = run.alerts("sensor_conflict")
    assert (raised.rev, raised.severity, raised.cleared) == (20, "alarm", False)
    assert (cleared.rev, cleared.severity, cleared.cleared) == (27 + quiet - 1, "info", True)
    assert "Two sensor streams" in raised.message and "one is left" in raised.message
    assert all(run.metric(r, "suspended_sensor_conflict") == 1.0 for r in range(20, run.rev))
    assert run.metric(19, "suspended_sensor_conflict") == 0.0
    run.revs(1, impact=True)  # judged again: the fault is there
    (tooth,) = run.alerts("tooth_fault")
    assert tooth.rev == run.rev - 1
    assert run.metric(tooth.rev, "suspended_sensor_conflict") == 0.0


def test_a_clipped_drive_suspends_tooth_faults_with_the_reason_in_the_metrics() -> None:
    run = Run().revs(20, drive_n=0.0)
    run.revs(3, drive_n=1000.0, clipped=True, impact=True)
    run.revs(PIPE.tooth.settle_revs, drive_n=0.0, impact=True)
    assert run.alerts("tooth_fault") == []
    assert [run.metric(r, "suspended_actuator_saturation") for r in range(19, run.rev)] == (
        [0.0] + [1.0] * (3 + PIPE.tooth.settle_revs))
    assert all(run.metric(r, "suspended_sensor_conflict") == 0.0 for r in range(run.rev))
    assert run.state.tooth.suspended_revs == 3 + PIPE.tooth.settle_revs
    assert run.alerts("actuator_saturation")[0].rev == 20


def test_a_drive_step_nobody_at_the_controller_commanded_is_a_control_transient() -> None:
    """The controller's own state says nothing changed (no controller_state at all here);
    the allocator drove 0 → 400 N unclipped (a command from someone else): the step rings,
    so the revolution is a control transient, not a tooth fault."""
    ratio = max_force_ratio(0.1, 0.15, math.radians(20.0))
    assert PIPE.force_ratio == pytest.approx(ratio)
    run = Run().revs(20, drive_n=0.0).revs(1, drive_n=400.0, impact=True)
    assert run.metric(20, "control_transient") == 1.0
    assert run.metric(19, "control_transient") == 0.0
    assert run.alerts("tooth_fault") == []
    steady = Run().revs(20, drive_n=400.0).revs(1, drive_n=400.0, impact=True)
    assert steady.metric(20, "control_transient") == 0.0 and steady.alerts("tooth_fault")


def test_a_sensor_conflict_an_earlier_run_left_raised_is_cleared_not_raised_again() -> None:
    state = PIPE.start(described().choice, active_kinds=["sensor_conflict"])
    run = Run()
    run.state = described(state, epoch=EPOCH)
    run.revs(PIPE.tooth.clear_revs)
    (cleared,) = run.alerts("sensor_conflict")
    assert cleared.cleared and cleared.rev == PIPE.tooth.clear_revs - 1
