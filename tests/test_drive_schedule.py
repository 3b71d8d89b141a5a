"""The timing model on the sensor node's side, and its own watchdog."""

from __future__ import annotations

import numpy as np
import pytest

from meshguard.common.config import Config, override
from meshguard.common.control.drive_schedule import DriveSchedule, NodeWatchdog
from meshguard.common.sources.plant_config import gear_plant
from meshguard.common.sources.sensor_node import PlantNode, node_watchdog

W = 3  # the watchdog's revolutions in the tests of addressing (beyond what they hold)


def drive(value: float) -> np.ndarray:
    return np.full((3, 16), value)


def schedule(watchdog_revs: int = W) -> DriveSchedule:
    return DriveSchedule(16, NodeWatchdog(watchdog_revs))


def test_drive_applies_from_its_revolution_and_is_held() -> None:
    s = schedule()
    assert not s.offer(3, drive(1.0), next_boundary_rev=1)
    assert np.all(s.start_revolution(1) == 0.0)
    assert np.all(s.start_revolution(2) == 0.0)
    assert np.all(s.start_revolution(3) == 1.0)
    assert np.all(s.start_revolution(4) == 1.0)  # held
    assert s.late == 0


def test_late_drive_applies_at_next_boundary_and_is_counted() -> None:
    s = schedule()
    s.start_revolution(5)
    assert s.offer(5, drive(2.0), next_boundary_rev=6)  # rev 5 already running
    assert s.late == 1
    assert np.all(s.current == 0.0)
    assert np.all(s.start_revolution(6) == 2.0)
    assert s.offer(2, drive(3.0), next_boundary_rev=7)
    assert (s.late, s.received) == (2, 2)


def test_before_any_drive_the_schedule_holds_zero_force() -> None:
    s = schedule()
    held = s.start_revolution(0)
    assert held.shape == (3, 16) and np.all(held == 0.0)
    assert (s.late, s.received) == (0, 0)


def test_drive_for_the_next_revolution_is_on_time() -> None:
    # addressed to exactly the first revolution not yet started: on time, not counted
    s = schedule()
    s.start_revolution(5)
    assert not s.offer(6, drive(2.0), next_boundary_rev=6)
    assert (s.late, s.received) == (0, 1)
    assert np.all(s.start_revolution(6) == 2.0)


def test_newest_due_drive_wins() -> None:
    s = schedule()
    s.offer(2, drive(1.0), next_boundary_rev=0)
    s.offer(3, drive(2.0), next_boundary_rev=0)
    s.offer(9, drive(3.0), next_boundary_rev=0)
    assert (s.late, s.received) == (0, 3)
    assert np.all(s.start_revolution(4) == 2.0)
    assert np.all(s.start_revolution(9) == 3.0)


# --------------------------------------------------------------------------------------
# The node's own watchdog
# --------------------------------------------------------------------------------------
def test_the_watchdog_holds_then_ramps_over_one_revolution_then_zeroes() -> None:
    s = schedule(watchdog_revs=2)
    d = np.arange(48.0).reshape(3, 16) - 20.0
    s.offer(5, d, next_boundary_rev=0)
    phases, applied = [], []
    for rev in range(5, 11):
        applied.append(s.start_revolution(rev))
        phases.append(s.phase)
    assert phases == ["drive", "hold", "hold", "ramp", "zero", "zero"]
    assert all(a is d for a in applied[:3])  # the same drive, held (the plant caches it)
    ramp = d * (15 - np.arange(16)) / 15  # from full at the first sample to 0 at the last
    np.testing.assert_allclose(applied[3], ramp, rtol=4 * np.finfo(float).eps, atol=0)
    assert applied[3][:, -1].tolist() == [0.0, 0.0, 0.0] and np.all(applied[3][:, 0] == d[:, 0])
    assert all(np.all(a == 0.0) for a in applied[4:]) and s.ramps == 1


def test_a_fresh_drive_resumes_and_a_far_ahead_one_keeps_nothing_alive() -> None:
    s = schedule(watchdog_revs=1)
    s.offer(0, drive(1.0), next_boundary_rev=0)
    s.offer(10_000, drive(9.0), next_boundary_rev=0)  # a latched allocator clock's address
    got = [(float(s.start_revolution(rev)[0, 0]), s.phase) for rev in range(4)]
    assert got == [(1.0, "drive"), (1.0, "hold"), (1.0, "ramp"), (0.0, "zero")]
    s.offer(3, drive(2.0), next_boundary_rev=4)  # late: counts for revolution 4
    got = [(float(s.start_revolution(rev)[0, 0]), s.phase) for rev in range(4, 8)]
    assert got == [(2.0, "drive"), (2.0, "hold"), (2.0, "ramp"), (0.0, "zero")]
    assert (s.ramps, s.late, s.received) == (2, 1, 3)


def test_nothing_to_ramp_before_the_first_drive() -> None:
    s = schedule(watchdog_revs=1)
    zeros = [s.start_revolution(rev) for rev in range(3)]
    assert all(z is zeros[0] for z in zeros) and np.all(zeros[0] == 0.0)  # one zero array
    assert s.phase == "zero" and s.ramps == 0


def test_watchdog_phases_and_parameters() -> None:
    w = NodeWatchdog(3)
    assert [w.phase(n) for n in (None, 0, 1, 3, 4, 5, 10**6)] == [
        "zero", "drive", "hold", "hold", "ramp", "zero", "zero"]
    assert w.revolution(None, 0) == ("zero", None)
    with pytest.raises(ValueError, match="revs_since"):
        w.phase(-1)
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="watchdog_revs"):
            NodeWatchdog(bad)  # type: ignore[arg-type]


def test_the_node_waits_one_revolution_more_than_the_allocator() -> None:
    cfg = override(Config(), allocator={"watchdog_revs": 7})
    assert node_watchdog(cfg) == NodeWatchdog(8)


def test_the_plant_node_goes_safe_by_itself() -> None:
    """The simulated gear under a drive that stops: the same samples as the gear driven by
    hand with the drive held watchdog_revs revolutions, ramped over one, then zero."""
    cfg = Config()
    w = node_watchdog(cfg).watchdog_revs
    node, spr = PlantNode(cfg), cfg.gear.samples_per_rev
    per_rev = spr // cfg.plant.block_samples
    d = np.stack([np.full(spr, 120.0), np.linspace(-80, 80, spr), np.zeros(spr)])
    assert node.offer(1, d) == 1
    blocks = [node.step() for _ in range((w + 4) * per_rev)]
    reference = gear_plant(cfg)  # the bare gear, driven by hand
    ramp = d * np.linspace(1.0, 0.0, spr)
    for rev, forces in enumerate([None, d, *[d] * w, ramp, None, None]):
        for block in blocks[rev * per_rev:(rev + 1) * per_rev]:
            np.testing.assert_array_equal(block.samples, reference.step(forces).sensors)
    assert node.info().watchdog_ramps == 1
