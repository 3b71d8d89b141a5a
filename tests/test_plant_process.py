"""The plant as a real process on a real router: blocks are contiguous and equal the model."""

from __future__ import annotations

import time

import numpy as np
import zenoh

from common import keys
from common.bus import Inbox
from common.config import Config, override
from common.messages import SampleBlock, SensorInfo, decode
from services.plant.service import simulate_config as simulate
from tests.conftest import Spawn


def test_plant_blocks_are_contiguous_and_equal_sim(router: str, client: zenoh.Session,
                                                   spawn: Spawn) -> None:
    inbox = Inbox("test")
    client.declare_subscriber(keys.topic("rig1", keys.SENSOR_ACCEL), inbox.callback)
    revs = 60
    proc = spawn("run", "plant", "--router", router, "--speed", "10", "--revs", str(revs),
                 "--scenario", "cracked", "--noise", "0.05", "--seed", "3")
    assert proc.wait(timeout=60) == 0
    time.sleep(0.2)
    blocks = [decode(item.payload, SampleBlock) for item in inbox.drain()]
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
    deadline = time.monotonic() + 20
    info = None
    while info is None and time.monotonic() < deadline:
        for reply in client.get(keys.topic("bench-2", keys.SENSOR_INFO), timeout=1.0):
            if reply.ok is not None:
                info = decode(reply.ok.payload.to_bytes(), SensorInfo)
        time.sleep(0.1)
    assert info is not None
    assert (info.source, info.fs_hz, info.samples_per_rev, info.teeth) == ("plant", 5120.0,
                                                                         512, 16)
    alive = [str(r.ok.key_expr) for r in client.liveliness().get(keys.alive("bench-2"),
                                                                 timeout=2.0) if r.ok]
    assert [keys.parse_alive(k)[:2] for k in alive] == [("bench-2", "plant")]
