"""The sensor-node interface, bus-free: blocks of angle-domain samples, what the node says
about itself, and what it does with a drive. Three implementations side by side:

* :class:`PlantNode` -- the simulated gear (:class:`meshguard.common.model.gear_plant.GearPlant`)
  with the accelerometers ``plant.sensors`` names and three actuators; it applies each drive
  from the first sample of the revolution it is addressed to
  (:mod:`meshguard.common.control.drive_schedule`). The plant service (``meshguard run
  plant``) runs it;
* :class:`ReplayNode` -- a recording (:mod:`meshguard.common.sources.recordings`) brought to
  the angle domain (:mod:`meshguard.common.dsp.order_tracking`) and handed out block by block;
  it has no actuators, so it counts the drives it receives and applies none;
* :class:`meshguard.common.sources.live_node.LiveNode` -- a live DAQ device (nidaqmx,
  sounddevice) tracked block by block (:mod:`meshguard.common.dsp.order_stream`), its outputs
  driven.

A node is a mutable source, like a file handle: ``node.offer(rev, forces)`` hands it a valid
drive addressed to revolution ``rev`` of its clock, ``node.step()`` returns the next
:class:`NodeBlock` (``None`` at the end of a replay; ``node.step(forces)`` is short for a drive
addressed to the revolution of that block first), ``node.info()`` a :class:`NodeInfo`
snapshot (what a ``sensor/info`` query answers). Every block is in the angle domain: sample
``j`` of a block has the global index ``first_index + j`` and the shaft angle
``angle_rad + 2π j / samples_per_rev``; ``samples_per_rev`` is a multiple of
``block_samples``, so a block never straddles a revolution. One wiring
(``services/sensor_wiring.py``) puts every node on the bus (messages, pacing, drive
reception); nothing here knows about zenoh.

A replay tracks the whole recording once (order tracking processes whole signals) and then
streams the result; with ``loop`` it starts over at its first revolution, the index and the
angle running on (the seam is a discontinuity of the signal, flagged by
:attr:`NodeBlock.loop`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.config import Config
from meshguard.common.control.drive_schedule import DriveSchedule, NodeWatchdog
from meshguard.common.dsp.order_tracking import AngleDomain, Mode, order_track
from meshguard.common.sources.plant_config import gear_plant
from meshguard.common.sources.recordings import Recording, read_recording
from meshguard.common.wire.messages import tangential_channels

__all__ = [
    "ChannelInfo",
    "DriveOutcome",
    "NodeBlock",
    "NodeInfo",
    "PlantNode",
    "ReplayNode",
    "SensorNode",
    "Tracking",
    "node_watchdog",
    "open_replay",
]

Mounting = Literal["gear_tangential", "housing"]
DriveOutcome = Literal["applied", "ignored"]


@dataclass(frozen=True)
class ChannelInfo:
    """One row of the sample blocks.

    Attributes
    ----------
    name : str
    mounting : {"gear_tangential", "housing"}
    angle_deg : float
        Mounting angle (gear-fixed for ``gear_tangential``, housing-fixed otherwise), deg.
    unit : str
        Unit of the samples (``""`` when the recording does not say).
    sensitivity : float
        Multiplier applied to the raw values to give ``unit`` (the ``--scale``).
    """

    name: str
    mounting: Mounting
    angle_deg: float
    unit: str
    sensitivity: float = 1.0


@dataclass(frozen=True)
class NodeBlock:
    """``block_samples`` consecutive angle-domain samples of every channel.

    Attributes
    ----------
    first_index : int
        Global index of the first sample (from 0, contiguous from block to block).
    angle_rad : float
        Shaft angle of the first sample, rad (``2π first_index / samples_per_rev``, plus the
        simulated gear's θ0 ``gear.initial_angle_deg``).
    samples : ndarray, shape (C, B)
    speed_rpm : float
        Measured shaft speed of the revolution the block belongs to, rpm.
    time_s : float
        Time of the first sample from the start of the source (recording time for a replay),
        s -- what a paced replay waits for.
    loop : int
        How many times a replay has started over (0 for the first pass and for the plant).
    """

    first_index: int
    angle_rad: float
    samples: FloatArray
    speed_rpm: float
    time_s: float
    loop: int = 0


@dataclass(frozen=True)
class NodeInfo:
    """What a sensor node says about itself (the bus-free content of ``sensor_info``)."""

    source: str
    samples_per_rev: int
    block_samples: int
    channels: tuple[ChannelInfo, ...]
    speed_rpm: float
    next_index: int
    drives_applied: int
    drives_ignored: int
    late_drives: int = 0  # drives addressed to a revolution already begun (applied from the next)
    watchdog_ramps: int = 0  # times the node's own watchdog ramped its drive to zero


class SensorNode(Protocol):
    """What every sensor node offers the service that publishes it."""

    def info(self) -> NodeInfo:
        """A snapshot of the node's description and counters."""
        ...

    def offer(self, rev: int, forces: FloatArray) -> int | None:
        """A valid drive: the actuator forces (3, samples_per_rev), N, addressed to revolution
        ``rev`` of the node's clock (revolution ``first_index // samples_per_rev`` of its
        blocks). Returns the revolution it applies from (``rev``, or the first revolution not
        yet begun when ``rev`` has begun: late), None when the node does not schedule it
        (a replay ignores it; a live node plays it next)."""
        ...

    def step(self, drive: FloatArray | None = None) -> NodeBlock | None:
        """The next block; None when the source ended. ``drive``: forces offered first,
        addressed to the revolution of this block."""
        ...

    def drive_outcome(self) -> DriveOutcome:
        """What the node does with a drive: ``applied`` or ``ignored``."""
        ...

    def close(self) -> None:
        """Release what the node holds (a live device: outputs to zero); idempotent."""
        ...


def node_watchdog(cfg: Config) -> NodeWatchdog:
    """The sensor node's own drive watchdog of ``cfg``
    (:class:`~meshguard.common.control.drive_schedule.NodeWatchdog`): ``allocator.watchdog_revs
    + 1`` revolutions held, one more than the allocator waits for commands, so the allocator's
    own ramp comes first while it runs."""
    return NodeWatchdog(cfg.allocator.watchdog_revs + 1)


# --------------------------------------------------------------------------------------
# The simulated gear
# --------------------------------------------------------------------------------------
class PlantNode:
    """:class:`meshguard.common.model.gear_plant.GearPlant` behind the sensor-node interface:
    the rows of the accelerometers ``plant.sensors`` names (``accel0`` … at 0°, 240°, 120°,
    the report's three), each drive applied over whole revolutions from the one it is
    addressed to, and ramped to zero by the node's own watchdog when no drive comes
    (:class:`meshguard.common.control.drive_schedule.DriveSchedule`, :func:`node_watchdog`)."""

    def __init__(self, cfg: Config) -> None:
        self._plant = gear_plant(cfg)
        self._speed_rpm = cfg.gear.speed_rpm
        self._rows = list(cfg.plant.sensors)
        self._schedule = DriveSchedule(self._plant.samples_per_rev, node_watchdog(cfg))
        wire = tangential_channels(rows=self._rows)
        self._channels = tuple(
            ChannelInfo(name, mounting, float(angle), unit, float(sensitivity))
            for name, mounting, angle, unit, sensitivity in zip(
                wire["channel_names"], wire["channel_mountings"], wire["channel_angles_deg"],
                wire["channel_units"], wire["channel_sensitivities"], strict=True))

    def info(self) -> NodeInfo:
        return NodeInfo(source="plant", samples_per_rev=self._plant.samples_per_rev,
                        block_samples=self._plant.block_samples, channels=self._channels,
                        speed_rpm=self._speed_rpm, next_index=self._plant.next_index,
                        drives_applied=self._schedule.received, drives_ignored=0,
                        late_drives=self._schedule.late, watchdog_ramps=self._schedule.ramps)

    def drive_outcome(self) -> DriveOutcome:
        return "applied"

    def close(self) -> None:
        """Nothing to release."""

    def offer(self, rev: int, forces: FloatArray) -> int:
        spr = self._plant.samples_per_rev
        next_boundary = -(-self._plant.next_index // spr)  # the first revolution not begun
        return next_boundary if self._schedule.offer(rev, forces, next_boundary) else rev

    def step(self, drive: FloatArray | None = None) -> NodeBlock:
        if drive is not None:
            self.offer(self._plant.rev, drive)
        if self._plant.next_index % self._plant.samples_per_rev == 0:
            self._schedule.start_revolution(self._plant.rev)
        out = self._plant.step(self._schedule.current)
        return NodeBlock(first_index=out.start_index, angle_rad=float(out.theta[0]),
                         samples=out.sensors[self._rows], speed_rpm=self._speed_rpm,
                         time_s=out.start_index / self._plant.fs_hz)


# --------------------------------------------------------------------------------------
# Replay of a recording
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tracking:
    """Order-tracking options of a replay (``--order-tracking`` and friends)."""

    mode: Mode = "mesh"
    nominal_speed_rpm: float | None = None
    mesh_order: int | None = None
    reference_channel: str | None = None
    bandwidth_orders: float = 0.5
    tacho_channel: str | None = None
    pulses_per_rev: int = 1
    min_speed_rpm: float | None = None
    max_speed_rpm: float | None = None


class ReplayNode:
    """An angle-domain recording handed out in blocks; drives are counted and ignored."""

    def __init__(self, domain: AngleDomain, channels: Sequence[ChannelInfo], *, source: str,
                 block_samples: int, loop: bool = False) -> None:
        spr = domain.samples_per_rev
        if isinstance(block_samples, bool) or not isinstance(block_samples, int) or \
                block_samples < 1 or spr % block_samples:
            raise ValueError(f"Parameter {block_samples=} must divide samples_per_rev={spr}!")
        if domain.samples.shape[0] != len(channels):
            raise ValueError(f"{domain.samples.shape[0]} rows but {len(channels)} channels")
        self._domain = domain
        self._channels = tuple(channels)
        self._source = source
        self._block = block_samples
        self._loop = loop
        self._next = 0
        self._ignored = 0

    def info(self) -> NodeInfo:
        rev = min(self._position // self._domain.samples_per_rev, self._domain.revolutions - 1)
        return NodeInfo(source=self._source, samples_per_rev=self._domain.samples_per_rev,
                        block_samples=self._block, channels=self._channels,
                        speed_rpm=float(self._domain.speed_rpm[rev]), next_index=self._next,
                        drives_applied=0, drives_ignored=self._ignored)

    def drive_outcome(self) -> DriveOutcome:
        return "ignored"

    def close(self) -> None:
        """Nothing to release (the recording is in memory)."""

    def offer(self, rev: int, forces: FloatArray) -> None:
        """Counted and ignored: a recording has no actuators."""
        self._ignored += 1

    @property
    def domain(self) -> AngleDomain:
        """The whole angle-domain recording (for ``baseline learn``: ``learn_baseline(
        node.domain.by_revolution(), channels=[c.name for c in node.info().channels], …)``)."""
        return self._domain

    @property
    def _position(self) -> int:
        """Where the next block starts within the angle-domain recording."""
        return self._next % self._domain.samples.shape[1]

    def step(self, drive: FloatArray | None = None) -> NodeBlock | None:
        if drive is not None:
            self.offer(self._next // self._domain.samples_per_rev, drive)
        total = self._domain.samples.shape[1]
        loop = self._next // total
        if loop and not self._loop:
            return None
        spr = self._domain.samples_per_rev
        start = self._position
        rev = start // spr
        period_s = 60.0 / self._domain.speed_rpm[rev]
        block = NodeBlock(first_index=self._next, angle_rad=2 * math.pi * self._next / spr,
                          samples=self._domain.samples[:, start:start + self._block].copy(),
                          speed_rpm=float(self._domain.speed_rpm[rev]),
                          time_s=float(self._domain.start_s[rev]
                                       + period_s * (start % spr) / spr),
                          loop=loop)
        self._next += self._block
        return block


def open_replay(
    source: str,
    *,
    tracking: Tracking,
    samples_per_rev: int,
    block_samples: int,
    fs_hz: float | None = None,
    channels: Sequence[str] | None = None,
    scale: float | Sequence[float] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    mounting: Mounting = "housing",
    loop: bool = False,
) -> ReplayNode:
    """Read a recording, track it to the angle domain and wrap it as a :class:`ReplayNode`.

    The options are those of :func:`meshguard.common.sources.recordings.read_recording` and
    :class:`Tracking`; the tacho channel (by name) is read even when ``channels`` leaves it
    out, and is never a row of the blocks. Raises ``RecordingError`` or
    ``OrderTrackingError`` (both ``ValueError``) with a one-line message.
    """
    wanted = None if channels is None else list(channels)
    gains: float | list[float] | None = (None if scale is None else float(scale)
                                         if isinstance(scale, int | float) else list(scale))
    tacho = tracking.tacho_channel
    if tracking.mode == "tacho" and tacho is None:
        raise ValueError("order tracking 'tacho' needs the tacho channel's name")
    if wanted is not None and tacho is not None and tacho not in wanted:
        wanted.append(tacho)
        if isinstance(gains, list):
            gains.append(1.0)  # the tacho is read unscaled
    rec = read_recording(source, fs_hz=fs_hz, channels=wanted, scale=gains, start_s=start_s,
                         end_s=end_s)
    if source.startswith("mcap:") and tracking.mode == "none":
        domain = _already_angle_domain(rec, samples_per_rev)
    else:
        domain = _track(rec, tracking, samples_per_rev)
    sensitivity = np.broadcast_to(np.asarray(1.0 if gains is None else gains, np.float64),
                                  (len(rec.channels),))
    tacho_row = _row(rec, tacho) if tracking.mode == "tacho" and tacho is not None else None
    placed = _recorded_placement(source)
    infos = [ChannelInfo(rec.channels[i], *placed.get(rec.channels[i], (mounting, 0.0)),
                         rec.units[i], float(sensitivity[i]))
             for i in range(len(rec.channels)) if i != tacho_row]
    return ReplayNode(domain, infos, source=source, block_samples=block_samples, loop=loop)


def _recorded_placement(source: str) -> dict[str, tuple[Mounting, float]]:
    """Channel name → (mounting, angle in degrees) from the ``sensor/info`` a MeshGuard run
    file recorded (empty for other sources): a replay of the report's three gear sensors is
    fused again, as the live stream was."""
    if not source.startswith("mcap:"):
        return {}
    from meshguard.common.wire.run_file import RunFileError, recorded_info

    try:
        info = recorded_info(source.split(":", 1)[1])
    except RunFileError:
        return {}
    if info is None:
        return {}
    return {name: (mount, float(angle)) for name, mount, angle in zip(
        info.channel_names, info.channel_mountings, info.channel_angles_deg, strict=True)}


def _already_angle_domain(rec: Recording, samples_per_rev: int) -> AngleDomain:
    """A MeshGuard run file's stream is in the angle domain already (``samples_per_rev`` must
    be the recording's): whole revolutions, bit for bit, at the recorded rate."""
    revs = rec.samples.shape[1] // samples_per_rev
    period_s = samples_per_rev / rec.fs_hz
    return AngleDomain(samples=rec.samples[:, :revs * samples_per_rev],
                       samples_per_rev=samples_per_rev,
                       speed_rpm=np.full(revs, 60.0 / period_s),
                       start_s=rec.start_s + period_s * np.arange(revs), first_rev=0)


def _track(rec: Recording, tracking: Tracking, samples_per_rev: int) -> AngleDomain:
    tacho = tracking.tacho_channel
    tacho_row = _row(rec, tacho) if tracking.mode == "tacho" and tacho is not None else None
    reference = (_row(rec, tracking.reference_channel)
                 if tracking.reference_channel is not None else None)
    domain = order_track(rec.samples, fs_hz=rec.fs_hz, samples_per_rev=samples_per_rev,
                         mode=tracking.mode, nominal_speed_rpm=tracking.nominal_speed_rpm,
                         mesh_order=tracking.mesh_order, reference_channel=reference,
                         bandwidth_orders=tracking.bandwidth_orders, tacho_channel=tacho_row,
                         pulses_per_rev=tracking.pulses_per_rev,
                         min_speed_rpm=tracking.min_speed_rpm,
                         max_speed_rpm=tracking.max_speed_rpm)
    return domain


def _row(rec: Recording, name: str) -> int:
    bare = [i for i, full in enumerate(rec.channels) if full.rpartition("/")[2] == name]
    if name in rec.channels:
        return rec.channels.index(name)
    if len(bare) == 1:
        return bare[0]
    raise ValueError(f"channel {name!r} is not among the recording's {', '.join(rec.channels)}")
