"""The live DAQ sources: the pure parts (common/sources/live_daq.py: specs, volts ↔ newtons with the
limits, the output watchdog, the drive player), the live node wired to a fake *driver
object* (common/sources/live_node.py; the same node the real nidaqmx / sounddevice drivers sit
under), the wiring of ``live_from_args``, and the two failure paths of ``meshguard run daq
--source nidaqmx:… / sounddevice:…`` as real subprocesses: the package not installed, and
the package there but no device (no NI-DAQmx driver, no PortAudio, no such device)."""

from __future__ import annotations

import importlib.util
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from meshguard.common.config import Config, override
from meshguard.common.control.drive_schedule import NodeWatchdog
from meshguard.common.dsp.order_stream import OrderStream
from meshguard.common.dsp.order_tracking import AngleDomain
from meshguard.common.sources.live_daq import (
    DrivePlayer,
    DriveScaling,
    DriveWatchdog,
    LiveSource,
    LiveSourceError,
    WatchdogState,
    drive_samples,
    is_live_source,
    nidaqmx_channels,
    parse_live_source,
    sound_channels,
)
from meshguard.common.sources.live_node import DeviceError, LiveNode
from meshguard.common.sources.sensor_node import node_watchdog
from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import ActuatorDrive
from meshguard.services.cli import build_parser
from meshguard.services.daq import service as daq_service
from meshguard.services.daq_options import live_from_args
from tests.conftest import SessionAs, until, wait_alive
from tests.test_export import meshguard
from tests.test_order_tracking import (
    FS,
    SPR,
    TEETH,
    gear_signal,
    mesh_peak_and_coherence,
    tacho_signal,
    wander,
)

BLOCK = 64
READ = 128  # samples per acquisition (0.02 s at FS)


class FakeDriver:
    """A :class:`meshguard.common.sources.live_node.LiveDriver` on a synthetic gear: ``rows``
    accelerometers (:func:`tests.test_order_tracking.gear_signal`) at the shaft angle of a ±2 %
    speed wander around 600 rpm, read in order (at once, or ``pace`` × real time like a device's
    sample clock); what the node writes, kicks and closes is recorded."""

    def __init__(self, *, rows: int = 3, outputs: int = 3, duration_s: float = 30.0,
                 pace: float | None = None, tacho: bool = False) -> None:
        _, theta = wander(0.02, duration_s=duration_s)
        self.signal = np.stack([gear_signal(theta, teeth=TEETH, seed=s) for s in range(rows)]
                               + ([tacho_signal(theta)] if tacho else []))
        self._outputs = outputs
        self._pace = pace
        self._started: float | None = None
        self.position = 0
        self.written: list[np.ndarray] = []
        self.kicks = 0
        self.closed = False

    @property
    def fs_hz(self) -> float:
        return FS

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(f"ai{i}" for i in range(self.signal.shape[0]))

    @property
    def unit(self) -> str:
        return "V"

    @property
    def outputs(self) -> int:
        return self._outputs

    def read(self, n: int) -> np.ndarray:
        if self.position + n > self.signal.shape[1]:
            raise DeviceError("fake: the signal ran out")
        if self._pace is not None:  # the sample clock: n more samples take n / fs
            self._started = self._started or time.monotonic()
            due = self._started + (self.position + n) / (FS * self._pace)
            threading.Event().wait(max(0.0, due - time.monotonic()))
        out = self.signal[:, self.position:self.position + n]
        self.position += n
        return out

    def write(self, volts: np.ndarray) -> None:
        assert volts.shape[0] == self._outputs
        self.written.append(volts.copy())

    def kick(self) -> None:
        self.kicks += 1

    def close(self) -> None:
        self.closed = True

    def output(self) -> np.ndarray:
        return np.concatenate(self.written, axis=1)


SCALING = DriveScaling(n_per_v=100.0, max_force_n=1000.0, max_volts=10.0)


def live_node(driver: FakeDriver, *, timeout_s: float = 0.5,
              watchdog_revs: int | None = None) -> LiveNode:
    """The node on ``driver``: time watchdog ``timeout_s``, revolution watchdog
    ``watchdog_revs`` (None: the default configuration's)."""
    tracker = OrderStream(fs_hz=FS, samples_per_rev=SPR, mode="mesh", nominal_speed_rpm=600.0,
                          mesh_order=TEETH)
    hold = None if watchdog_revs is None else NodeWatchdog(watchdog_revs)
    return LiveNode(driver, tracker, source="nidaqmx:Fake1", block_samples=BLOCK, scale=None,
                    scaling=SCALING, watchdog=DriveWatchdog(timeout_s), read_samples=READ,
                    revolution_watchdog=hold)


# --------------------------------------------------------------------------------------
# Specs
# --------------------------------------------------------------------------------------
def test_live_source_specs() -> None:
    assert parse_live_source("nidaqmx:Dev1") == LiveSource("nidaqmx", "Dev1")
    assert parse_live_source("sounddevice:3") == LiveSource("sounddevice", 3)
    assert parse_live_source("sounddevice:USB Audio CODEC") == LiveSource("sounddevice",
                                                                          "USB Audio CODEC")
    assert parse_live_source("sounddevice:0").extra == "sound"
    assert is_live_source("nidaqmx:Dev1") and not is_live_source("wav:nidaqmx.wav")
    for bad in ("nidaqmx:", "nidaqmx:Dev 1", "sounddevice:", "csv:x.csv", "nidaqmx"):
        with pytest.raises(LiveSourceError, match="live source"):
            parse_live_source(bad)


def test_channel_specs() -> None:
    assert nidaqmx_channels("Dev1", ("ai0", "ai3:5", "cDAQ1Mod2/ai1")) == (
        "Dev1/ai0", "Dev1/ai3", "Dev1/ai4", "Dev1/ai5", "cDAQ1Mod2/ai1")
    for bad in (("ai0", "ai0"), ("ai3:1",), ("ai 0",), ()):
        with pytest.raises(LiveSourceError):
            nidaqmx_channels("Dev1", bad)
    assert sound_channels(None, 2) == (0, 1) and sound_channels(None, 32) == tuple(range(16))
    assert sound_channels(("1", "0"), 2) == (1, 0)
    for names in (("2",), ("a1",), ("0", "0")):
        with pytest.raises(LiveSourceError, match="channels"):
            sound_channels(names, 2)


# --------------------------------------------------------------------------------------
# Volts and newtons
# --------------------------------------------------------------------------------------
def test_volts_and_newtons_with_the_limits() -> None:
    forces = np.array([[-2000.0, -1000.0, -1.0, 0.0, 250.0, 999.0, 1000.0, 1e6]])
    volts, clipped = SCALING.volts(forces)
    np.testing.assert_array_equal(volts, [[-10.0, -10.0, -0.01, 0.0, 2.5, 9.99, 10.0, 10.0]])
    assert clipped
    inside = np.linspace(-1000.0, 1000.0, 11)
    volts, clipped = SCALING.volts(inside)
    assert not clipped
    np.testing.assert_allclose(SCALING.newtons(volts), inside, rtol=4 * np.finfo(float).eps)
    tight = DriveScaling(n_per_v=-50.0, max_force_n=1000.0, max_volts=5.0)  # inverting, ±5 V
    volts, clipped = tight.volts([200.0, 400.0])  # 400 N would need -8 V
    np.testing.assert_array_equal(volts, [-4.0, -5.0])
    assert clipped and tight.newtons(-5.0) == 250.0
    for bad in ({"n_per_v": 0.0}, {"n_per_v": math.inf}, {"max_force_n": -1.0},
                {"max_volts": 0.0}):
        with pytest.raises(ValueError, match="Parameter"):
            DriveScaling(**{"n_per_v": 1.0, "max_force_n": 1.0, "max_volts": 1.0, **bad})


# --------------------------------------------------------------------------------------
# The watchdog's judgement
# --------------------------------------------------------------------------------------
def test_watchdog_judgement() -> None:
    w = DriveWatchdog(0.5)
    state = w.judge(WatchdogState(), 10.0)
    assert state.expired and state.trips == 0  # no drive yet: zero, not a trip
    state = w.on_drive(state, 1.0)
    assert not state.expired
    assert not w.judge(state, 1.499).expired
    state = w.judge(state, 1.5)
    assert state.expired and state.trips == 1
    assert w.judge(state, 9.0).trips == 1  # one trip, however long it stays stale
    state = w.judge(w.on_drive(state, 9.0), 9.6)
    assert state.expired and state.trips == 2
    with pytest.raises(ValueError, match="timeout_s"):
        DriveWatchdog(0.0)


# --------------------------------------------------------------------------------------
# Drive samples and the player
# --------------------------------------------------------------------------------------
def test_drive_samples_hold_each_angle_sample() -> None:
    volts = np.arange(2 * 8, dtype=float).reshape(2, 8)
    out = drive_samples(volts, period_s=0.01, fs_hz=2000.0)  # 20 samples for 8 angles
    assert out.shape == (2, 20)
    k = (np.arange(20) * 8) // 20
    np.testing.assert_array_equal(out, volts[:, k])
    assert np.array_equal(np.unique(out[0]), volts[0])  # every angle sample held, in order
    with pytest.raises(ValueError):
        drive_samples(volts, period_s=0.0, fs_hz=1.0)


def test_player_switches_at_the_revolutions_end_and_repeats() -> None:
    player = DrivePlayer(1)
    state, out = player.play(player.initial(), 3, live=True)
    np.testing.assert_array_equal(out, [[0, 0, 0]])  # nothing queued: zeros
    state = player.queue(state, np.array([[1.0, 2.0, 3.0, 4.0]]))
    state, out = player.play(state, 6, live=True)
    np.testing.assert_array_equal(out, [[1, 2, 3, 4, 1, 2]])  # then repeated
    state = player.queue(state, np.array([[7.0, 8.0]]))
    state, out = player.play(state, 5, live=True)
    np.testing.assert_array_equal(out, [[3, 4, 7, 8, 7]])  # the new one from the boundary
    state, out = player.play(state, 3, live=False)
    np.testing.assert_array_equal(out, [[0, 0, 0]])
    state, out = player.play(state, 2, live=True)
    np.testing.assert_array_equal(out, [[7, 8]])  # its timing ran on while zeroed
    with pytest.raises(ValueError, match="expected"):
        player.queue(state, np.zeros((3, 4)))


def test_a_revolution_queued_to_play_once_is_followed_by_zeros() -> None:
    player = DrivePlayer(1)
    state, out = player.play(player.queue(player.initial(), np.array([[1.0, 2.0]])), 3,
                             live=True)
    np.testing.assert_array_equal(out, [[1, 2, 1]])
    state = player.queue(state, np.array([[4.0, 3.0]]), repeat=False)  # a ramp, say
    state, out = player.play(state, 6, live=True)
    np.testing.assert_array_equal(out, [[2, 4, 3, 0, 0, 0]])  # once, then zeros
    state, out = player.play(player.queue(state, np.array([[5.0, 6.0]])), 5, live=True)
    np.testing.assert_array_equal(out, [[0, 5, 6, 5, 6]])  # a new one repeats again


# --------------------------------------------------------------------------------------
# The live node on a fake driver
# --------------------------------------------------------------------------------------
def test_live_node_publishes_angle_domain_blocks_of_the_stream() -> None:
    driver = FakeDriver()
    node = live_node(driver)
    blocks = [node.step() for _ in range(60 * SPR // BLOCK)]
    assert [b.first_index for b in blocks] == list(range(0, 60 * SPR, BLOCK))
    assert all(math.isclose(b.angle_rad, 2 * math.pi * b.first_index / SPR) for b in blocks)
    samples = np.concatenate([b.samples for b in blocks], axis=1)
    speeds = np.array([b.speed_rpm for b in blocks[::SPR // BLOCK]])
    assert np.all(np.abs(speeds / 600.0 - 1) < 0.025)  # the wander, measured
    domain = AngleDomain(samples=samples, samples_per_rev=SPR, speed_rpm=speeds,
                         start_s=np.array([b.time_s for b in blocks[::SPR // BLOCK]]),
                         first_rev=0)
    peak, coherence = mesh_peak_and_coherence(domain, teeth=TEETH)
    assert abs(peak - TEETH) <= 0.02 and coherence >= 0.95
    info = node.info()
    assert [c.name for c in info.channels] == ["ai0", "ai1", "ai2"]
    assert info.next_index == 60 * SPR and abs(info.speed_rpm / 600.0 - 1) < 0.025
    assert driver.output().shape == (3, driver.position)  # an output sample per input sample


def test_drives_are_written_as_volts_and_the_watchdog_zeroes_them() -> None:
    driver = FakeDriver()
    node = live_node(driver, timeout_s=0.5)
    forces = np.stack([np.full(SPR, 100.0), np.linspace(-500, 500, SPR), np.full(SPR, 5e3)])
    node.step(forces)  # at clock 0; the first revolutions take 1.4 s of input
    assert driver.kicks == 1 and node.drives_clipped == 1  # 5 kN > allocator.max_force_n
    out = driver.output()
    rev = drive_samples(SCALING.volts(forces)[0], period_s=0.1, fs_hz=FS)  # 600 rpm
    live = 24 * READ  # the read that reaches 0.5 s is zeroed: within one read of the timeout
    np.testing.assert_array_equal(out[:, :live], np.tile(rev, (1, 5))[:, :live])
    assert np.all(out[:, live:] == 0.0) and node.watchdog.trips == 1
    assert rev[2].max() == 10.0  # 5 kN clipped to 1 kN, 10 V
    written = out.shape[1]
    node.step(2 * forces)  # a valid drive again: live
    while driver.output().shape[1] < written + 2 * READ:
        node.step()
    assert not node.watchdog.expired and driver.kicks == 2
    assert np.any(driver.output()[:, written:] != 0.0)
    node.close()
    assert driver.closed


def test_without_drives_the_outputs_ramp_to_zero_on_the_nodes_revolutions() -> None:
    """The revolution watchdog: one drive, addressed far ahead (as an allocator whose clock a
    forged block latched would), and no other. The outputs play it until the node begins
    revolution watchdog_revs + 1 past the one it came in, then that drive ramped to zero
    once (at the speed measured then), then zeros -- the time watchdog (30 s) out of it; a
    fresh drive resumes."""
    driver = FakeDriver()
    node = live_node(driver, timeout_s=30.0)
    w = node_watchdog(Config()).watchdog_revs
    forces = np.stack([np.full(SPR, 100.0), np.linspace(-500, 500, SPR), np.zeros(SPR)])
    node.offer(10_000, forces)  # before revolution 0 began
    volts = SCALING.volts(forces)[0]
    queued_at: int | None = None
    while node.info().next_index < (w + 3) * SPR:
        before, position = node.info(), driver.position
        node.step()
        if queued_at is None and node.info().watchdog_ramps:
            assert before.next_index == (w + 1) * SPR  # the step that began revolution w + 1
            queued_at, speed = position, before.speed_rpm
    assert queued_at is not None
    out = driver.output()
    rev = drive_samples(volts, period_s=0.1, fs_hz=FS)  # at the nominal 600 rpm
    m = rev.shape[1]
    ramp = drive_samples(volts * np.linspace(1.0, 0.0, SPR), period_s=60.0 / speed, fs_hz=FS)
    start = -(-queued_at // m) * m  # the ramp follows the output revolution playing
    np.testing.assert_array_equal(out[:, :start], np.tile(rev, (1, start // m)))
    np.testing.assert_array_equal(out[:, start:start + ramp.shape[1]], ramp)
    assert start + ramp.shape[1] < out.shape[1] and np.all(out[:, start + ramp.shape[1]:] == 0)
    assert node.info().watchdog_ramps == 1 and node.watchdog.trips == 0
    written = out.shape[1]
    node.offer(0, 2 * forces)  # a fresh drive (late: counted for the next revolution)
    while driver.output().shape[1] < written + 2 * rev.shape[1]:
        node.step()
    assert np.any(driver.output()[:, written + rev.shape[1]:] != 0.0)


def test_a_driver_without_outputs_ignores_the_drives() -> None:
    driver = FakeDriver(outputs=0)
    node = live_node(driver)
    node.step(np.zeros((3, SPR)))
    assert node.drive_outcome() == "ignored" and node.info().drives_ignored == 1
    assert driver.written == [] and driver.kicks == 0


def test_a_failing_device_is_one_line() -> None:
    node = live_node(FakeDriver(duration_s=1.0))  # less than one tracking window
    with pytest.raises(DeviceError, match="ran out"):
        node.step()


# --------------------------------------------------------------------------------------
# The options' wiring, with the fake in place of the device
# --------------------------------------------------------------------------------------
def parse(*argv: str) -> object:
    return build_parser().parse_args(["run", "daq", *argv])


def test_live_from_args_wires_the_options_and_the_config() -> None:
    cfg = override(Config(), daq={"drive_n_per_v": 50.0, "drive_watchdog_s": 0.25},
                   allocator={"max_force_n": 200.0})
    args = parse("--source", "nidaqmx:Dev1", "--channels", "ai0:2", "--fs-hz", str(FS),
                 "--mesh-order", str(TEETH), "--shaft-rpm", "600", "--scale", "2,3,4")
    driver = FakeDriver()
    node = live_from_args(args, cfg, driver=driver)  # type: ignore[arg-type]
    info = node.info()
    assert [c.sensitivity for c in info.channels] == [2.0, 3.0, 4.0]
    assert info.samples_per_rev == 512 and info.block_samples == 64
    node.step(np.full((3, SPR), 1000.0))
    assert node.drives_clipped == 1  # 1000 N > 200 N
    assert np.allclose(driver.output()[:, 0], 200.0 / 50.0)  # 4 V
    with pytest.raises(ValueError, match="--loop is for recordings"):
        live_from_args(parse("--source", "nidaqmx:Dev1", "--channels", "ai0", "--fs-hz",
                             "1000", "--loop"), cfg, driver=FakeDriver())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="needs --channels"):
        live_from_args(parse("--source", "nidaqmx:Dev1"), cfg)  # type: ignore[arg-type]
    closed = FakeDriver()
    with pytest.raises(ValueError, match="--scale has 2 values for 3"):
        live_from_args(parse("--source", "nidaqmx:Dev1", "--channels", "ai0:2", "--fs-hz",
                             str(FS), "--scale", "1,2"), cfg, driver=closed)  # type: ignore[arg-type]
    assert closed.closed  # a refused node releases its device


def test_the_bridge_applies_bus_drives_to_the_live_node_and_closes_it(
        router: str, client: zenoh.Session, session_as: SessionAs, creds: Path) -> None:
    """The daq service over a real router with the live node on a fake driver: blocks out,
    a drive from the allocator's identity in, as volts on the outputs, a clean stop."""
    cfg = override(Config(), rig="rig1", bus={"router_endpoint": router})
    driver = FakeDriver(duration_s=60.0, pace=4.0)
    node = live_node(driver, timeout_s=30.0, watchdog_revs=10_000)  # both watchdogs out of it
    inbox = Inbox("test", maxsize=100000)
    client.declare_subscriber(keys.topic("rig1", keys.SENSOR_ACCEL), inbox.callback)
    stop, done = threading.Event(), []
    thread = threading.Thread(target=lambda: done.append(
        daq_service.run(cfg, node, 0.0, stop, creds)))
    thread.start()
    try:
        wait_alive(client, "rig1", "daq", timeout=30)
        until(lambda: any(True for _ in inbox.drain()), 30, "a first sample block")
        drive = ActuatorDrive(rig="rig1", seq=0, rev=10, forces=np.full((3, SPR), 200.0),
                              command_seq=0)
        session_as("allocator").put(keys.topic("rig1", keys.ACTUATOR_DRIVE), drive.encode())
        until(lambda: np.any(driver.output() != 0.0), 30, "the drive on the outputs")
        assert set(np.unique(driver.output())) == {0.0, 2.0}  # 200 N at 100 N/V
        assert node.info().drives_applied == 1 and driver.kicks == 1
    finally:
        stop.set()
        thread.join(timeout=30)
    assert done == [0] and driver.closed


def test_live_tacho_tracking_reads_the_tacho_and_publishes_the_rest() -> None:
    args = parse("--source", "nidaqmx:Dev1", "--channels", "ai0,ai1,ai2", "--fs-hz", str(FS),
                 "--order-tracking", "tacho", "--tacho-channel", "ai3", "--scale", "2",
                 "--shaft-rpm", "600")
    node = live_from_args(args, Config(), driver=FakeDriver(tacho=True))  # type: ignore[arg-type]
    assert [(c.name, c.sensitivity) for c in node.info().channels] == [
        ("ai0", 2.0), ("ai1", 2.0), ("ai2", 2.0)]  # the tacho (ai3) is read, not published
    blocks = [node.step() for _ in range(20 * SPR // BLOCK)]
    speeds = np.array([b.speed_rpm for b in blocks])
    assert np.all(np.abs(speeds / 600.0 - 1) < 0.021) and np.ptp(speeds) > 5  # the wander
    assert all(b.samples.shape == (3, BLOCK) for b in blocks)


# --------------------------------------------------------------------------------------
# The failure paths, for real (subprocesses)
# --------------------------------------------------------------------------------------
LIVE = {"nidaqmx": ("nidaqmx:Dev1", "nidaqmx", "meshguard[nidaqmx]"),
        "sounddevice": ("sounddevice:0", "sounddevice", "meshguard[sound]")}


def installed(package: str) -> bool:
    return importlib.util.find_spec(package) is not None


def one_line(*argv: str) -> str:
    done = meshguard("run", "daq", *argv)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and "Traceback" not in done.stderr, \
        done.stderr
    return lines[0]


@pytest.mark.parametrize("scheme", LIVE)
def test_without_the_package_one_line_names_the_extra(scheme: str) -> None:
    source, package, extra = LIVE[scheme]
    if installed(package):
        pytest.skip(f"{package} is installed: the missing-package path cannot run here")
    line = one_line("--source", source, "--channels", "ai0,ai1,ai2", "--fs-hz", "25600")
    assert f"pip install '{extra}'" in line and source in line


@pytest.mark.parametrize("scheme", LIVE)
def test_without_the_device_one_line_names_it_and_what_was_found(scheme: str) -> None:
    source, package, extra = LIVE[scheme]
    if not installed(package):
        pytest.skip(f"{package} is not installed (pip install '{extra}'): the no-device "
                    "path needs the package")
    args = ("--channels", "ai0,ai1,ai2", "--fs-hz", "25600") if scheme == "nidaqmx" else ()
    line = one_line("--source", source, *args)
    assert source in line
    found = ("NI-DAQmx driver is not usable", "devices found") if scheme == "nidaqmx" else \
        ("PortAudio library not found", "devices found")
    assert any(f in line for f in found), line
