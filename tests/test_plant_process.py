"""The plant as a real process on a real router: blocks are contiguous and equal the model,
under its drives and when they stop."""

from __future__ import annotations

import signal
import time
from collections.abc import Callable

import numpy as np
import zenoh

from meshguard.common.config import Config, override
from meshguard.common.sources.plant_config import gear_plant
from meshguard.common.sources.plant_config import simulate_config as simulate
from meshguard.common.sources.sensor_node import node_watchdog
from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    Health,
    SampleBlock,
    SensorInfo,
    decode,
)
from tests.conftest import SessionAs, Spawn, wait_alive


def sensor_info(client: zenoh.Session, rig: str, until: Callable[[SensorInfo], bool],
                timeout_s: float = 20.0) -> SensorInfo | None:
    """Query the plant's sensor info until ``until(info)`` holds; the last answer (or None)."""
    deadline = time.monotonic() + timeout_s
    info = None
    while time.monotonic() < deadline:
        for reply in client.get(keys.topic(rig, keys.SENSOR_INFO), timeout=1.0):
            if reply.ok is not None:
                info = decode(reply.ok.payload.to_bytes(), SensorInfo)
        if info is not None and until(info):
            return info
        time.sleep(0.05)  # between queries, not instead of a condition
    return info


def test_plant_blocks_are_contiguous_and_equal_sim(router: str, client: zenoh.Session,
                                                   spawn: Spawn) -> None:
    inbox = Inbox("test")
    client.declare_subscriber(keys.topic("rig1", keys.SENSOR_ACCEL), inbox.callback)
    revs = 60
    proc = spawn("run", "plant", "--router", router, "--speed", "10", "--revs", str(revs),
                 "--scenario", "cracked", "--noise", "0.05", "--seed", "3")
    assert proc.wait(timeout=60) == 0
    # the process has exited, but its last blocks may still be on their way through the router
    last_first_index = (revs * 512) - 64
    blocks: list[SampleBlock] = []
    deadline = time.monotonic() + 10
    while not blocks or blocks[-1].first_index < last_first_index:
        item = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
        if item is None:
            break
        blocks.append(decode(item.payload, SampleBlock))
    assert len(blocks) > revs * 8 // 2  # most of the run, after the subscription matched
    seqs = [b.seq for b in blocks]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no gap, in order
    firsts = [b.first_index for b in blocks]
    assert firsts == list(range(firsts[0], firsts[0] + 64 * len(firsts), 64))
    assert blocks[-1].first_index + 64 == revs * 512  # stopped cleanly at the end of --revs
    cfg = override(Config(), plant={"scenario": "cracked"},
                   sensors={"noise_rms_m_per_s2": 0.05, "seed": 3})
    reference = simulate(cfg, revs).sensors
    got = np.concatenate([b.samples for b in blocks], axis=1)
    # equal to rounding: the plant process runs one BLAS thread, this process may run more,
    # and a threaded matrix product sums in another order
    np.testing.assert_allclose(got, reference[:, firsts[0]:], rtol=1e-12, atol=1e-12)
    assert blocks[0].fs_hz == 5120.0 and blocks[0].samples_per_rev == 512


def test_plant_answers_sensor_info_and_declares_liveliness(router: str, client: zenoh.Session,
                                                           spawn: Spawn) -> None:
    spawn("run", "plant", "--router", router, "--rig", "bench-2")
    info = sensor_info(client, "bench-2", lambda info: True)
    assert info is not None
    assert (info.source, info.fs_hz, info.samples_per_rev, info.teeth) == ("plant", 5120.0,
                                                                         512, 16)
    alive = [str(r.ok.key_expr) for r in client.liveliness().get(keys.alive("bench-2"),
                                                                 timeout=2.0) if r.ok]
    assert [keys.parse_alive(k)[:2] for k in alive] == [("bench-2", "plant")]


def test_plant_counts_late_drives_and_rejects_malformed_ones(router: str, client: zenoh.Session,
                                                              session_as: SessionAs,
                                                              spawn: Spawn) -> None:
    spawn("run", "plant", "--router", router)
    started = sensor_info(client, "rig1", lambda info: info.next_index >= 2 * 512)
    assert started is not None and started.next_index >= 2 * 512
    pub = session_as("allocator").declare_publisher(keys.topic("rig1", keys.ACTUATOR_DRIVE))

    def drive(seq: int, rev: int, samples: int = 512) -> None:
        pub.put(ActuatorDrive(rig="rig1", seq=seq, rev=rev, forces=np.zeros((3, samples)),
                              command_seq=-1).encode())

    drive(0, rev=started.next_index // 512 + 1000)  # far ahead: on time
    drive(1, rev=started.next_index // 512 + 1000, samples=256)  # not one revolution: rejected
    for seq in (2, 3, 4):
        drive(seq, rev=0)  # revolution 0 is long over: late, applied from the next boundary
    info = sensor_info(client, "rig1", lambda info: info.late_drives >= 3)
    assert info is not None
    # drives from one publisher arrive in order, so the on-time and the malformed one came first
    assert (info.late_drives, info.rejected) == (3, 1)


def test_when_the_drives_stop_the_plant_ramps_its_drive_to_zero_by_itself(
        router: str, client: zenoh.Session, session_as: SessionAs, spawn: Spawn) -> None:
    """The drives stop, the last one addressed far ahead (as from an allocator whose clock a
    forged block latched there): the plant holds the last drive it applied for its
    watchdog_revs, ramps it to zero over the next revolution and applies zero from then --
    its blocks are those of the gear driven so by hand -- and counts it in its health."""
    cfg, spr, block = Config(), 512, 64
    w = node_watchdog(cfg).watchdog_revs
    last = 3  # drives for revolutions 0 … last
    inbox = Inbox("test", maxsize=100000)
    client.declare_subscriber(keys.topic("rig1", keys.SENSOR_ACCEL), inbox.callback)
    proc = spawn("run", "plant", "--router", router, "--lockstep", "--speed", "4")
    wait_alive(client, "rig1", "plant")
    angle = np.linspace(0.0, 2 * np.pi, spr, endpoint=False)
    drives = [np.stack([(r + 1) * 60.0 * np.cos(16 * angle), np.full(spr, 40.0 * r),
                        -30.0 * np.sin(32 * angle)]) for r in range(last + 1)]
    pub = session_as("allocator").declare_publisher(keys.topic("rig1", keys.ACTUATOR_DRIVE))
    for rev, forces in enumerate(drives):
        pub.put(ActuatorDrive(rig="rig1", seq=rev, rev=rev, forces=forces,
                              command_seq=rev).encode())
    pub.put(ActuatorDrive(rig="rig1", seq=last + 1, rev=10_000, command_seq=-1, watchdog=True,
                          forces=drives[-1] * np.linspace(1.0, 0.0, spr)).encode())
    end = (last + w + 4) * spr  # the run checked: up to 2 revolutions of zero drive
    blocks: dict[int, SampleBlock] = {}
    deadline = time.monotonic() + 60
    while max(blocks, default=0) < end - block and time.monotonic() < deadline:
        item = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
        if item is not None:
            got = decode(item.payload, SampleBlock)
            blocks[got.first_index] = got
    counters = {}
    for reply in client.get(keys.health("rig1", "plant"), timeout=5.0):
        if reply.ok is not None:
            counters = decode(reply.ok.payload.to_bytes(), Health).counters
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    held = [drives[last]] * w
    ramp = drives[last] * np.linspace(1.0, 0.0, spr)  # from full to exactly 0 over one rev
    gear = gear_plant(cfg)  # the gear driven by hand: drive, held, ramped, zero
    expected = np.concatenate([gear.step(forces).sensors for forces in
                               [*drives, *held, ramp, None, None] for _ in range(spr // block)],
                              axis=1)
    checked = range(last * spr, end, block)  # the last drive, its hold, ramp and zeros
    assert set(checked) <= set(blocks)  # every block of them arrived
    for first in checked:
        np.testing.assert_allclose(blocks[first].samples, expected[:, first:first + block],
                                   rtol=1e-12, atol=1e-12)
    assert counters["watchdog_ramps"] == 1 and counters["late_drives"] == 0
