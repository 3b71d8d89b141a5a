"""The timing model on the sensor node's side."""

from __future__ import annotations

import numpy as np

from meshguard.common.control.drive_schedule import DriveSchedule


def drive(value: float) -> np.ndarray:
    return np.full((3, 16), value)


def test_drive_applies_from_its_revolution_and_is_held() -> None:
    s = DriveSchedule(16)
    assert not s.offer(3, drive(1.0), next_boundary_rev=1)
    assert np.all(s.start_revolution(1) == 0.0)
    assert np.all(s.start_revolution(2) == 0.0)
    assert np.all(s.start_revolution(3) == 1.0)
    assert np.all(s.start_revolution(4) == 1.0)  # held
    assert s.late == 0


def test_late_drive_applies_at_next_boundary_and_is_counted() -> None:
    s = DriveSchedule(16)
    s.start_revolution(5)
    assert s.offer(5, drive(2.0), next_boundary_rev=6)  # rev 5 already running
    assert s.late == 1
    assert np.all(s.current == 0.0)
    assert np.all(s.start_revolution(6) == 2.0)
    assert s.offer(2, drive(3.0), next_boundary_rev=7)
    assert (s.late, s.received) == (2, 2)


def test_before_any_drive_the_schedule_holds_zero_force() -> None:
    s = DriveSchedule(16)
    assert not s.has_drive_for(0)
    held = s.start_revolution(0)
    assert held.shape == (3, 16) and np.all(held == 0.0)
    assert (s.late, s.received) == (0, 0)


def test_the_held_drive_counts_as_a_drive_for_its_own_revolution() -> None:
    # lockstep waits on has_drive_for(rev): the drive already applied to rev is one
    s = DriveSchedule(16)
    s.offer(3, drive(1.0), next_boundary_rev=0)
    s.start_revolution(3)
    assert s.has_drive_for(3) and not s.has_drive_for(4)


def test_drive_for_the_next_revolution_is_on_time() -> None:
    # addressed to exactly the first revolution not yet started: on time, not counted
    s = DriveSchedule(16)
    s.start_revolution(5)
    assert not s.offer(6, drive(2.0), next_boundary_rev=6)
    assert (s.late, s.received) == (0, 1)
    assert np.all(s.start_revolution(6) == 2.0)


def test_newest_due_drive_wins() -> None:
    s = DriveSchedule(16)
    s.offer(2, drive(1.0), next_boundary_rev=0)
    s.offer(3, drive(2.0), next_boundary_rev=0)
    s.offer(9, drive(3.0), next_boundary_rev=0)
    assert (s.late, s.received) == (0, 3)
    assert np.all(s.start_revolution(4) == 2.0)
    assert s.has_drive_for(9) and not s.has_drive_for(10)
