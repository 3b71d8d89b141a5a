"""The plant as a real process on a real router: blocks are contiguous and equal the model."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import zenoh

from meshguard.common.config import Config, override
from meshguard.common.sources.plant_config import simulate_config as simulate
from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import ActuatorDrive, SampleBlock, SensorInfo, decode
from tests.conftest import SessionAs, Spawn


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
