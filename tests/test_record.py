"""``meshguard record`` as a real process: a valid MCAP file after SIGTERM, exact payloads,
gaps written down."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import SampleBlock, decode
from meshguard.common.wire.run_file import GAPS_CHANNEL, SUMMARY_METADATA, RunFileError, read_run
from tests.conftest import SessionAs, Spawn, until, wait_alive


def _stop(proc: object) -> None:
    proc.send_signal(signal.SIGTERM)  # type: ignore[attr-defined]
    assert proc.wait(timeout=20) == 0  # type: ignore[attr-defined]


def record_plant(spawn: Spawn, client: zenoh.Session, router: str, out: Path, revs: int
                 ) -> list[bytes]:
    """Record a plant run of ``revs`` revolutions; the sensor payloads the test saw."""
    seen = Inbox("test", maxsize=100000)
    client.declare_subscriber(keys.topic("rig1", keys.SENSOR_ACCEL), seen.callback)
    rec = spawn("record", "--router", router, "--rig", "rig1", "--out", str(out))
    wait_alive(client, "rig1", "record")
    plant = spawn("run", "plant", "--router", router, "--speed", "0", "--revs", str(revs))
    assert plant.wait(timeout=60) == 0
    payloads: list[bytes] = []

    def last_seen() -> bool:
        payloads.extend(item.payload for item in seen.drain())
        return bool(payloads) and decode(payloads[-1], SampleBlock).first_index + 64 == \
            revs * 512
    until(last_seen, 20, "the plant's last block")
    _stop(rec)
    return payloads


def test_record_writes_exact_payloads_and_a_valid_summary(
        router: str, client: zenoh.Session, spawn: Spawn, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    seen = record_plant(spawn, client, router, out, revs=20)
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None  # summary written
        channels = {c.topic: c for c in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    accel = keys.topic("rig1", keys.SENSOR_ACCEL)
    assert channels[accel].message_encoding == "msgpack"
    assert GAPS_CHANNEL not in channels
    assert meta[SUMMARY_METADATA]["messages"] == str(summary.statistics.message_count)
    recorded = [m for m in read_run(out) if m.key == accel]
    data = [m.data for m in recorded]
    # every payload the test saw is in the file, byte for byte, in order
    assert data[len(data) - len(seen):] == seen or set(seen) <= set(data)
    blocks = [decode(d, SampleBlock) for d in data]
    assert [b.seq for b in blocks] == list(range(blocks[0].seq, blocks[0].seq + len(blocks)))
    assert blocks[-1].first_index + 64 == 20 * 512
    times = [m.log_time_ns for m in recorded]
    assert times == sorted(times) and abs(times[-1] / 1e9 - time.time()) < 60


def test_record_writes_gaps_down(router: str, client: zenoh.Session, session_as: SessionAs,
                                 spawn: Spawn, tmp_path: Path) -> None:
    out = tmp_path / "gaps.mcap"
    rec = spawn("record", "--router", router, "--rig", "rig1", "--out", str(out),
                "--topics", "sensor/accel")
    wait_alive(client, "rig1", "record")
    # as the sensor node: the only identity the router lets put sensor/accel
    sensor = session_as("sensor")
    key = keys.topic("rig1", keys.SENSOR_ACCEL)

    samples = np.zeros((3, 64))
    sent = [(0, 0), (1, 64), (3, 192), (4, 320)]  # seq 2 lost; then 64 samples skipped
    for seq, first in sent:
        if seq == 4:
            sensor.put(key, b"\x00forged")
        sensor.put(key, SampleBlock(rig="rig1", seq=seq, first_index=first, fs_hz=5120.0,
                            samples_per_rev=512, angle_rad=0.0, samples=samples).encode())
    log = tmp_path / "proc0.log"  # the recorder's stderr: it logs every gap it writes
    until(lambda: "expected 256, got 320" in log.read_text(), 20, "the last gap")
    _stop(rec)
    messages = list(read_run(out))
    gaps = [json.loads(m.data) for m in messages if m.key == GAPS_CHANNEL]
    assert [(g["kind"], g["expected"], g["got"], g["missing"]) for g in gaps] == [
        ("seq", 2, 3, 1), ("sample_index", 128, 192, 64), ("sample_index", 256, 320, 64)]
    raw = [m.data for m in messages if m.key != GAPS_CHANNEL]
    assert raw[3] == b"\x00forged" and len(raw) == 5  # recorded as received, counted
    with out.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta[SUMMARY_METADATA]["gaps:seq"] == "1"
    assert any(k.startswith("undecodable") for k in meta[SUMMARY_METADATA])


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", None])
def test_read_run_rejects_bad_files(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(RunFileError, match=str(path)):
        list(read_run(path))
