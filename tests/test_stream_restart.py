"""The clock per sensor stream with real processes over a real router (issue 15, items 1 and
3): a plant killed with ``kill -9`` and started again under a closed loop; one forged block
with its index jumped by 10⁷ from the sensor identity; a second stream on the same indices.

Allocator, controller and a paced plant run as processes (``meshguard run …``); the test
process records ``control/state`` and ``actuator/drive`` as a viewer, and forges as the sensor
identity (which the router's access control lets put ``sensor/accel``)."""

from __future__ import annotations

import itertools
import math
import statistics
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    AllocatorState,
    ControllerState,
    Health,
    SampleBlock,
    decode,
    new_epoch,
)
from tests.closed_loop import toml
from tests.conftest import SessionAs, Spawn
from tests.forged import Forger, Mirror

RIG = "rig1"
SPEED = "1"  # × real time: 10 revolutions per second
CONVERGED_REVS = 40  # of the first stream before anything happens to it
WITHIN_REVS = 20  # control back within 1 dB of its level before, this many revolutions on
TIMEOUT_S = 60.0
NOISE = 0.05  # m/s² on each accelerometer: the converged loop's cost is this noise floor


@dataclass
class Loop:
    """What the test process hears of a closed loop, in arrival order."""

    inbox: Inbox = field(default_factory=lambda: Inbox("test", maxsize=100_000))
    controller: list[ControllerState] = field(default_factory=list)
    allocator: list[AllocatorState] = field(default_factory=list)
    drives: list[ActuatorDrive] = field(default_factory=list)
    latest_block: SampleBlock | None = None

    def collect(self) -> None:
        for item in self.inbox.drain():
            if item.key.endswith(keys.SENSOR_ACCEL):
                block = self.inbox.decode(item, SampleBlock, check_seq=False)
                if block is not None and (not self.controller
                                          or block.epoch == self.controller[-1].stream_epoch):
                    self.latest_block = block  # of the stream the controller is on
                continue
            msg = self.inbox.decode_one_of(item, (ControllerState, AllocatorState,
                                                  ActuatorDrive))
            if isinstance(msg, ControllerState):
                self.controller.append(msg)
            elif isinstance(msg, AllocatorState):
                self.allocator.append(msg)
            elif isinstance(msg, ActuatorDrive):
                self.drives.append(msg)

    def states_of(self, stream: int) -> list[ControllerState]:
        return [s for s in self.controller if s.stream_epoch == stream]

    def wait(self, what: str, predicate: Callable[[Loop], bool],
             timeout_s: float = TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            self.collect()
            if predicate(self):
                return
            if time.monotonic() > deadline:
                last = self.controller[-1] if self.controller else None
                raise AssertionError(f"{what}: not within {timeout_s:g} s (last controller "
                                     f"state: rev {getattr(last, 'rev', None)})")
            time.sleep(0.05)  # a poll interval: the predicate decides


@pytest.fixture
def loop(client: zenoh.Session) -> Loop:
    rec = Loop()
    for topic in (keys.CONTROL_STATE, keys.ACTUATOR_DRIVE, keys.SENSOR_ACCEL):
        client.declare_subscriber(keys.topic(RIG, topic), rec.inbox.callback)
    return rec


def start(spawn: Spawn, router: str, tmp_path: Path) -> Callable[[], subprocess.Popen[str]]:
    """Start the allocator and the controller; return what starts a paced plant."""
    path = tmp_path / "loop.toml"
    path.write_text(toml({"controller": {"control_start_rev": 5},
                          "sensors": {"noise_rms_m_per_s2": NOISE}}))
    common = ("--router", router, "--config", str(path))
    spawn("run", "allocator", *common)
    spawn("run", "controller", *common)
    return lambda: spawn("run", "plant", *common, "--speed", SPEED)


def level_db(states: list[ControllerState], reference: float) -> list[tuple[int, float]]:
    """(rev, the loop's level there) for every revolution from the fifth of ``states`` on: the
    median cost (eq. 4.1) of the five revolutions up to it, in dB re ``reference`` (one
    revolution's cost scatters by ±1.3 dB under the sensor noise)."""
    return [(states[i].rev, 10 * math.log10(statistics.median(
        s.cost for s in states[i - 4:i + 1]) / reference)) for i in range(4, len(states))]


def converged(loop: Loop, stream: int) -> float:
    """The cost a stream's loop settled to: the median over its last 10 revolutions."""
    return statistics.median(s.cost for s in loop.states_of(stream)[-10:])


def health(session: zenoh.Session, service: str) -> Health:
    replies = [r.ok for r in session.get(keys.health(RIG, service), timeout=5.0)
               if r.ok is not None]
    assert replies, f"no health reply from {service}"
    return decode(replies[0].payload.to_bytes(), Health)


@pytest.mark.timeout(180)
def test_a_plant_killed_and_restarted_is_controlled_again_within_20_revolutions(
        router: str, spawn: Spawn, tmp_path: Path, loop: Loop, client: zenoh.Session) -> None:
    """The measured failure: after a kill -9 of the plant every command for the new stream
    was stale for 21.7 s, then a false control_diverged. Now the new stream is a new clock:
    its first revolutions get the converged command again, with no divergence, no stale
    command and no watchdog trip."""
    start_plant = start(spawn, router, tmp_path)
    plant = start_plant()
    loop.wait("the first stream converged",
              lambda r: len([s for s in r.controller if s.rev >= CONVERGED_REVS]) > 0)
    first = loop.controller[-1].stream_epoch
    before = converged(loop, first)
    stale_before = loop.allocator[-1].stale
    plant.kill()  # SIGKILL
    plant.wait(timeout=10)
    killed_at = len(loop.drives)
    start_plant()
    loop.wait("the new stream controlled for 30 revolutions", lambda r: any(
        s.stream_epoch != first and s.rev >= 30 for s in r.controller))
    second = loop.controller[-1].stream_epoch
    states = loop.states_of(second)
    after = level_db(states, before)
    back = next(rev for rev, db in after if db <= 1.0)
    print(f"plant restarted: converged cost {before:.3g} (m/s²)²; the new stream's revolutions "
          f"{[round(s.cost / before, 1) for s in states[:8]]} times it; its level within 1 dB "
          f"from rev {back}")
    assert all(db <= 1.0 for rev, db in after if rev >= WITHIN_REVS)
    assert not any(s.diverged or s.sensor_conflict for s in loop.controller)
    assert {s.mode for s in states} == {"adaptive"}
    mine = [a for a in loop.allocator if a.stream_epoch == second]
    assert mine and not any(a.watchdog for a in mine)
    assert loop.allocator[-1].stale == stale_before  # nothing compared across the streams
    assert {d.stream_epoch for d in loop.drives[killed_at:]} <= {first, second}
    assert not any(d.watchdog for d in loop.drives[killed_at:] if d.stream_epoch == second)
    assert health(client, "allocator").counters["stream_restarts"] == 1
    assert health(client, "controller").counters["stream_restarts"] == 1


@pytest.fixture
def forger(session_as: SessionAs) -> Forger:
    return Forger(session_as("plant"))


def counter(session: zenoh.Session, service: str, name: str) -> int:
    return int(health(session, service).counters.get(name, 0))


@pytest.mark.timeout(180)
def test_one_block_jumped_by_ten_million_is_counted_and_moves_no_clock(
        router: str, spawn: Spawn, tmp_path: Path, loop: Loop, client: zenoh.Session,
        forger: Forger) -> None:
    """The measured failure: one such block latched the allocator's clock (683 stale
    commands, no drive after it, a watchdog warning that never cleared). Now it is a
    clock_jump (in the stream's own epoch) or another stream's block (in an epoch of its
    own): counted, and the drives go on."""
    start_plant = start(spawn, router, tmp_path)
    start_plant()
    loop.wait("the loop converged", lambda r: any(s.rev >= CONVERGED_REVS for s in r.controller))
    stream = loop.controller[-1].stream_epoch
    real = loop.latest_block
    assert real is not None and real.epoch == stream
    # the stream's own epoch, a seq the real blocks reach 0.2 s later: it is not stale
    forger.put(SampleBlock(rig=RIG, epoch=real.epoch, seq=real.seq + 16,
                           first_index=real.first_index + 10**7, fs_hz=real.fs_hz,
                           samples_per_rev=real.samples_per_rev, angle_rad=real.angle_rad,
                           samples=real.samples))
    # and an epoch of its own
    forger.put(SampleBlock(rig=RIG, epoch=new_epoch(), seq=0, first_index=10**7,
                           fs_hz=real.fs_hz, samples_per_rev=real.samples_per_rev,
                           angle_rad=real.angle_rad, samples=real.samples))
    forged_at = real.rev
    for service in ("allocator", "controller"):
        deadline = time.monotonic() + 10
        while counter(client, service, "rejected/clock_jump") < 1:
            assert time.monotonic() < deadline, f"{service}: no clock_jump counted"
            time.sleep(0.05)  # a poll interval: the counter decides
    loop.wait("drives 30 revolutions past the forged blocks", lambda r: any(
        d.rev > forged_at + 30 for d in r.drives))
    for service in ("allocator", "controller"):
        c = health(client, service).counters
        assert c["rejected/clock_jump"] == 1 and c["other_stream_blocks"] == 1, (service, c)
        assert c["stream_restarts"] == 0 and c["sensor_conflicts"] == 0, (service, c)
    after = [d for d in loop.drives if d.rev > forged_at]
    assert not any(d.watchdog for d in after)
    assert {d.stream_epoch for d in after} == {stream}
    assert max(d.rev for d in after) < forged_at + 100  # the clock never jumped
    assert not any(s.diverged for s in loop.controller)
    assert loop.allocator[-1].stale == 0 and not loop.allocator[-1].watchdog


@pytest.mark.timeout(180)
def test_two_live_streams_mean_zero_drive_until_one_is_left(
        router: str, spawn: Spawn, tmp_path: Path, loop: Loop, client: zenoh.Session,
        forger: Forger) -> None:
    """The measured failure: a second stream on the same indices (5 s) cost 3 136 stream
    restarts, no control/state for 5 s and a watchdog trip. Now the clock stays with the
    stream it had, control/state says sensor_conflict every revolution, the drive goes to
    zero, and control comes back once the second stream has stopped."""
    start_plant = start(spawn, router, tmp_path)
    start_plant()
    loop.wait("the loop converged", lambda r: any(s.rev >= CONVERGED_REVS for s in r.controller))
    stream = loop.controller[-1].stream_epoch
    before = converged(loop, stream)
    with Mirror(forger, client, stream) as mirror:
        loop.wait("sensor_conflict on control/state", lambda r: any(
            s.sensor_conflict for s in r.controller))
        conflict_rev = next(s.rev for s in loop.controller if s.sensor_conflict)
        loop.wait("30 revolutions of the conflict", lambda r: r.controller[-1].rev
                  >= conflict_rev + 30)
        sent = mirror.sent
    stopped_rev = loop.controller[-1].rev
    loop.wait("control again", lambda r: r.controller[-1].rev >= stopped_rev + 40)
    states = [s for s in loop.controller if s.rev > CONVERGED_REVS]
    revs = [s.rev for s in states]
    # control/state went on through it (a revolution may be lost: the stream is DROP)
    assert max(b - a for a, b in itertools.pairwise(revs)) <= 2
    assert len(revs) >= 0.9 * (revs[-1] - revs[0] + 1)
    during = [s for s in states if conflict_rev <= s.rev <= stopped_rev]
    assert all(s.sensor_conflict and s.mode == "safe" and not s.diverged for s in during)
    assert all(not np.any(s.command_w) and not np.any(s.command_v) for s in during)
    zeroed = [d for d in loop.drives if conflict_rev + 3 <= d.rev <= stopped_rev]
    assert zeroed and all(np.abs(d.forces).max() == 0.0 for d in zeroed)
    assert any(a.sensor_conflict for a in loop.allocator)
    assert not any(a.watchdog for a in loop.allocator)
    assert {s.stream_epoch for s in states} == {stream}  # the clock never left the stream
    cleared = next(s.rev for s in states if s.rev > stopped_rev and not s.sensor_conflict)
    after = [s for s in states if s.rev >= cleared + WITHIN_REVS]
    print(f"a second stream of {sent} blocks: conflict from rev {conflict_rev}, cleared at "
          f"rev {cleared} ({cleared - stopped_rev} after it stopped); level "
          f"{[round(db, 1) for _, db in level_db(after, before)[:5]]} dB re the one before")
    assert after and all(db <= 1.0 for _, db in level_db(after, before))
    for service in ("allocator", "controller"):
        c = health(client, service).counters
        assert c["sensor_conflicts"] == 1 and c["stream_restarts"] == 0, (service, c)
