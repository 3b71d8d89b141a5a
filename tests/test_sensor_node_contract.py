"""The sensor-node contract over the bus: the plant and the DAQ bridge replaying each format
(csv, wav, tdms, mcap) as real processes on a real router -- the same message types,
contiguous seq and sample index, sensor/info answered, liveliness declared, drives accepted
(plant) or explicitly ignored (replay), a clean stop.

The live sources join on a bench only (opt-in, skipped otherwise with the reason):
``MESHGUARD_LIVE_NIDAQMX=Dev1`` runs ``--source nidaqmx:Dev1`` and
``MESHGUARD_LIVE_SOUNDDEVICE=0`` ``--source sounddevice:0``, with the options of
``MESHGUARD_LIVE_NIDAQMX_ARGS`` / ``MESHGUARD_LIVE_SOUNDDEVICE_ARGS`` (defaults in
:data:`LIVE_ARGS`: constant-speed tracking, so no running gearbox is needed)."""

from __future__ import annotations

import os
import shlex
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from meshguard.common.config import Config
from meshguard.common.sources.sensor_node import PlantNode, Tracking, open_replay
from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    SampleBlock,
    SensorInfo,
    decode,
    decode_any,
)
from meshguard.common.wire.run_file import read_run
from meshguard.services.record import RunWriter
from tests.conftest import SessionAs, Spawn, until, wait_alive
from tests.test_order_tracking import FS, TEETH, gear_signal, wander, write

RIG = "rig1"
MESH = ("--order-tracking", "mesh", "--mesh-order", str(TEETH), "--shaft-rpm", "600")


def recording(tmp_path: Path, fmt: str, rows: int = 3) -> str:
    _, theta = wander(0.02, duration_s=8.0)
    signal_rows = np.stack([gear_signal(theta, teeth=TEETH, seed=s) for s in range(rows)])
    return write(fmt, tmp_path / "wander", signal_rows, [f"a{i + 1}" for i in range(rows)])


def run_file(tmp_path: Path) -> str:
    """A run file as ``meshguard record`` writes it, of 40 plant revolutions."""
    node, path = PlantNode(Config()), tmp_path / "run.mcap"
    with path.open("wb") as f:
        writer = RunWriter(f)
        for seq in range(40 * 8):
            b = node.step()
            msg = SampleBlock(rig=RIG, seq=seq, first_index=b.first_index, fs_hz=5120.0,
                              samples_per_rev=512, angle_rad=b.angle_rad, samples=b.samples)
            writer.write(time.time_ns(), keys.topic(RIG, keys.SENSOR_ACCEL), msg.encode())
        writer.finish({})
    return f"mcap:{path}"


NODES: dict[str, Callable[[Path], tuple[str, ...]]] = {
    "plant": lambda _: ("run", "plant", "--speed", "1"),
    **{fmt: (lambda p, fmt=fmt: ("run", "daq", "--source", recording(p, fmt), *MESH,
                                 *(("--fs-hz", str(FS)) if fmt == "csv" else ()), "--loop"))
       for fmt in ("csv", "wav", "tdms")},
    "mcap": lambda p: ("run", "daq", "--source", run_file(p), "--order-tracking", "none",
                       "--shaft-rpm", "600", "--loop"),
}


LIVE_ARGS = {"nidaqmx": "--channels ai0:2 --fs-hz 25600 --order-tracking none --shaft-rpm 600",
             "sounddevice": "--order-tracking none --shaft-rpm 600"}


def live(scheme: str) -> object:
    """The live source ``scheme`` as a parameter, skipped unless its device is named."""
    env = f"MESHGUARD_LIVE_{scheme.upper()}"
    device = os.environ.get(env)
    options = shlex.split(os.environ.get(f"{env}_ARGS", LIVE_ARGS[scheme]))
    return pytest.param(lambda _: ("run", "daq", "--source", f"{scheme}:{device}", *options),
                        id=scheme, marks=pytest.mark.skipif(
                            device is None, reason=f"no {scheme} device: set {env}=DEVICE "
                                                   "on a bench (docs/daq.md, Live hardware)"))


PARAMS = [*(pytest.param(make, id=name) for name, make in NODES.items()),
          live("nidaqmx"), live("sounddevice")]


def sensor_info(client: zenoh.Session) -> SensorInfo:
    found: list[SensorInfo] = []

    def answered() -> bool:
        found.extend(decode(r.ok.payload.to_bytes(), SensorInfo) for r in
                     client.get(keys.topic(RIG, keys.SENSOR_INFO), timeout=1.0) if r.ok)
        return bool(found)
    until(answered, 30, "a sensor/info reply")
    return found[0]


@pytest.mark.parametrize("args", PARAMS)
def test_contract(router: str, client: zenoh.Session, session_as: SessionAs, spawn: Spawn,
                  tmp_path: Path, args: Callable[[Path], tuple[str, ...]]) -> None:
    inbox = Inbox("test", maxsize=100000)
    client.declare_subscriber(keys.topic(RIG, keys.SENSOR_ACCEL), inbox.callback)
    argv = args(tmp_path)
    proc = spawn(*argv, "--router", router, "--rig", RIG)
    service = argv[1]
    wait_alive(client, RIG, service, timeout=60)
    info = sensor_info(client)
    assert info.source == service and info.samples_per_rev == 512 and info.speed_rpm > 0
    rows = len(info.channel_names)
    drive = ActuatorDrive(rig=RIG, seq=0, rev=10_000, forces=np.zeros((3, 512)),
                          command_seq=-1)
    # as the allocator: the only identity the router lets put a drive
    session_as("allocator").put(keys.topic(RIG, keys.ACTUATOR_DRIVE), drive.encode())
    inbox.drain()  # the 24 blocks below come after the drive (an unpaced device is quick)
    blocks: list[SampleBlock] = []

    def enough() -> bool:
        for item in inbox.drain():
            msg = decode_any(item.payload)
            assert isinstance(msg, SampleBlock)  # the one message type on sensor/accel
            blocks.append(msg)
        return len(blocks) >= 24
    until(enough, 60, "24 sample blocks")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0  # clean stop
    assert [b.seq for b in blocks] == list(range(blocks[0].seq, blocks[0].seq + len(blocks)))
    firsts = [b.first_index for b in blocks]
    assert firsts == list(range(firsts[0], firsts[0] + 64 * len(blocks), 64))
    assert all(b.samples.shape == (rows, 64) and np.all(np.isfinite(b.samples))
               for b in blocks)
    log = (tmp_path / "proc0.log").read_text()
    source = argv[3] if service == "daq" else service
    if service == "plant":
        assert "1 drives" in log  # accepted (and scheduled)
    elif source.startswith(("nidaqmx:", "sounddevice:")):  # applied where it has outputs
        outcome = "applied" if source.startswith("nidaqmx:") or \
            "received and applied" in log else "ignored"
        assert f"received and {outcome}" in log and f"1 drives received and {outcome}" in log
    else:
        assert "received and ignored" in log and "1 drives received and ignored" in log
    alive = client.liveliness().get(keys.alive(RIG, service), timeout=2.0)
    assert not [r for r in alive if r.ok]  # the token went with the process


def test_replay_ends_cleanly_and_mcap_replays_bit_for_bit(
        router: str, client: zenoh.Session, spawn: Spawn, tmp_path: Path) -> None:
    source = run_file(tmp_path)
    inbox = Inbox("test", maxsize=100000)
    client.declare_subscriber(keys.topic(RIG, keys.SENSOR_ACCEL), inbox.callback)
    proc = spawn("run", "daq", "--source", source, "--order-tracking", "none",
                 "--shaft-rpm", "600", "--speed", "2", "--router", router, "--rig", RIG)
    assert proc.wait(timeout=90) == 0  # the end of the replay, no --loop
    end = open_replay(source, tracking=Tracking(mode="none", nominal_speed_rpm=600),
                      samples_per_rev=512, block_samples=64).domain.samples.shape[1]
    assert end == 40 * 512  # already in the angle domain: every revolution, untouched
    blocks: list[SampleBlock] = []

    def last() -> bool:
        blocks.extend(decode(item.payload, SampleBlock) for item in inbox.drain())
        return bool(blocks) and blocks[-1].first_index + 64 == end
    until(last, 20, "the replay's last block")
    first = blocks[0].first_index
    got = np.concatenate([b.samples for b in blocks], axis=1)
    reference = np.concatenate([decode(m.data, SampleBlock).samples
                                for m in read_run(source.removeprefix("mcap:"))], axis=1)
    assert [b.seq for b in blocks] == list(range(blocks[0].seq, blocks[0].seq + len(blocks)))
    assert got.tobytes() == reference[:, first:].tobytes()  # bit for bit


@pytest.mark.parametrize("rows", [1, 4])
def test_sources_of_other_than_three_channels_are_published(
        router: str, client: zenoh.Session, spawn: Spawn, tmp_path: Path, rows: int) -> None:
    inbox = Inbox("test", maxsize=100000)
    client.declare_subscriber(keys.topic(RIG, keys.SENSOR_ACCEL), inbox.callback)
    proc = spawn("run", "daq", "--source", recording(tmp_path, "wav", rows), *MESH,
                 "--speed", "0", "--router", router, "--rig", RIG)
    assert proc.wait(timeout=90) == 0
    blocks = [decode(item.payload, SampleBlock) for item in inbox.drain()]
    assert blocks and all(b.samples.shape[0] == rows for b in blocks)


def test_bad_source_is_one_line(tmp_path: Path) -> None:
    from tests.test_export import meshguard

    empty = tmp_path / "empty.csv"
    empty.write_text("")
    done = meshguard("run", "daq", "--source", f"csv:{empty}", "--fs-hz", "5120")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and str(empty) in done.stderr
