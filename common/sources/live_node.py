"""A live DAQ device behind the sensor-node interface (:class:`LiveNode`), bus-free and
hardware-free: the device is a :class:`LiveDriver` object (the nidaqmx and sounddevice
wrappers of ``services/daq/drivers.py``, or a test's fake) passed to the constructor.

Each acquisition reads ``read_samples`` samples of every input row (blocking: the device's
sample clock paces the node), advances the node's clock by ``read_samples / fs``, judges
the output watchdog on that clock, writes as many output samples (the drive player's, zeros
when the watchdog has expired) and feeds the scaled samples to the streaming order tracker
(:mod:`meshguard.common.dsp.order_stream`); the angle-domain revolutions it completes are handed
out in blocks of ``block_samples``. A drive offered (:meth:`LiveNode.offer`, or passed to
:meth:`LiveNode.step`) is converted to volts with the limits
(:class:`meshguard.common.sources.live_daq.DriveScaling`), queued on the player at the last
measured speed, and kicks the driver's hardware watchdog (if it has one); a node whose
driver has no outputs counts the drive as ignored. The revolution a drive is addressed to
is not honoured: the outputs are not locked to the shaft's angle.

Two watchdogs zero the outputs on their own. The time watchdog
(:class:`~meshguard.common.sources.live_daq.DriveWatchdog`, ``timeout_s`` on the sample clock)
writes zeros while the last valid drive is too old. The revolution watchdog
(:class:`~meshguard.common.control.drive_schedule.NodeWatchdog`, the plant's: by default
:func:`~meshguard.common.sources.sensor_node.node_watchdog` of the default configuration) is
judged on the node's own revolutions as each begins (its first block handed out): a valid
drive counts for the first revolution not yet begun when it came, whatever it is addressed to;
when the judgement is the ramp, that drive plays once ramped to zero after the output
revolution playing, then zeros, until a valid drive comes (counted in ``watchdog_ramps``).

The published sample index starts at 0 with the first revolution the tracker completes,
the angle of a block is ``2π first_index / samples_per_rev``, as for a replay.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.config import Config
from meshguard.common.control.drive_schedule import NodeWatchdog
from meshguard.common.dsp.order_stream import OrderStream
from meshguard.common.errors import MeshGuardError
from meshguard.common.sources.live_daq import (
    DrivePlayer,
    DriveScaling,
    DriveWatchdog,
    PlayerState,
    WatchdogState,
    drive_samples,
)
from meshguard.common.sources.sensor_node import (
    ChannelInfo,
    DriveOutcome,
    Mounting,
    NodeBlock,
    NodeInfo,
    node_watchdog,
)

__all__ = ["DeviceError", "LiveDriver", "LiveNode"]



class DeviceError(MeshGuardError, RuntimeError):
    """The device failed while running (overflow, unplugged, driver error): one line."""

    exit_status = 1


class LiveDriver(Protocol):
    """What a :class:`LiveNode` needs of a device."""

    @property
    def fs_hz(self) -> float:
        """Sample rate of the inputs and outputs, Hz."""
        ...

    @property
    def channels(self) -> tuple[str, ...]:
        """Names of the input rows :meth:`read` returns."""
        ...

    @property
    def unit(self) -> str:
        """Unit of the raw input values (``V``; ``FS``, full scale, for a sound card)."""
        ...

    @property
    def outputs(self) -> int:
        """Drive outputs written with every read: 3, or 0 (drives ignored)."""
        ...

    def read(self, n: int) -> FloatArray:
        """The next ``n`` samples of every input row, (C, n); blocks until they are in."""
        ...

    def write(self, volts: FloatArray) -> None:
        """Queue (outputs, n) output samples after those written before."""
        ...

    def kick(self) -> None:
        """A valid drive came: reset the hardware watchdog timer (nothing without one)."""
        ...

    def close(self) -> None:
        """Outputs to zero, the device released (idempotent)."""
        ...


class LiveNode:
    """A :class:`LiveDriver` as a sensor node (module docstring)."""

    def __init__(self, driver: LiveDriver, tracker: OrderStream, *, source: str,
                 block_samples: int, scale: Sequence[float] | None, scaling: DriveScaling,
                 watchdog: DriveWatchdog, read_samples: int,
                 mounting: Mounting = "housing",
                 revolution_watchdog: NodeWatchdog | None = None) -> None:
        spr = tracker.samples_per_rev
        if isinstance(block_samples, bool) or block_samples < 1 or spr % block_samples:
            raise ValueError(f"Parameter {block_samples=} must divide samples_per_rev={spr}!")
        if read_samples < 1:
            raise ValueError(f"Parameter {read_samples=} is not >= 1!")
        if tracker.fs_hz != driver.fs_hz:
            raise ValueError(f"the tracker runs at {tracker.fs_hz:g} Hz, the device at "
                             f"{driver.fs_hz:g} Hz")
        rows = len(driver.channels)
        gains = np.ones(rows) if scale is None else np.asarray(scale, dtype=np.float64)
        if gains.shape != (rows,):
            raise ValueError(f"{gains.size} scales for {rows} input rows")
        tacho = tracker.tacho_channel if tracker.mode == "tacho" else None
        if tacho is not None:
            gains[tacho] = 1.0  # the tacho is read unscaled
        self._driver, self._tracker = driver, tracker
        self._source, self._block, self._read = source, block_samples, read_samples
        self._gains = gains
        self._scaling, self._watchdog = scaling, watchdog
        self._hold = node_watchdog(Config()) if revolution_watchdog is None \
            else revolution_watchdog
        self._volts: FloatArray | None = None  # the newest valid drive, V (3, samples_per_rev)
        self._volts_rev = 0  # the revolution it counts for: the first not begun when it came
        self._player = DrivePlayer(driver.outputs)
        self._play: PlayerState = self._player.initial()
        self._wd = WatchdogState()
        self._stream = tracker.initial(rows)
        self._channels = tuple(ChannelInfo(name, mounting, 0.0, driver.unit, float(gains[i]))
                               for i, name in enumerate(driver.channels) if i != tacho)
        self._pending = np.empty((len(self._channels), 0))
        self._revs: deque[tuple[float, float]] = deque()  # (speed_rpm, start_s) per pending rev
        self._speed_rpm = tracker.slow_hz * 60.0 if tracker.nominal_speed_rpm is None \
            else tracker.nominal_speed_rpm
        self._clock_s = 0.0
        self._next = 0
        self._applied = self._ignored = self._clipped = self._ramps = 0

    # -- the sensor-node interface ------------------------------------------------------
    def info(self) -> NodeInfo:
        return NodeInfo(source=self._source, samples_per_rev=self._tracker.samples_per_rev,
                        block_samples=self._block, channels=self._channels,
                        speed_rpm=self._speed_rpm, next_index=self._next,
                        drives_applied=self._applied, drives_ignored=self._ignored,
                        watchdog_ramps=self._ramps)

    def drive_outcome(self) -> DriveOutcome:
        return "applied" if self._driver.outputs else "ignored"

    def offer(self, rev: int, forces: FloatArray) -> None:
        """Played from the end of the output revolution playing (the outputs are not locked
        to the shaft's angle, so ``rev`` is not honoured: the drive counts for the first
        revolution not yet begun); counted as ignored without outputs."""
        if not self._driver.outputs:
            self._ignored += 1
            return
        spr = self._tracker.samples_per_rev
        volts, clipped = self._scaling.volts(forces)
        self._volts, self._volts_rev = volts, -(-self._next // spr)
        self._play = self._player.queue(self._play, self._output_revolution(volts))
        self._wd = self._watchdog.on_drive(self._wd, self._clock_s)
        self._driver.kick()
        self._applied += 1
        self._clipped += clipped

    def step(self, drive: FloatArray | None = None) -> NodeBlock:
        spr = self._tracker.samples_per_rev
        if drive is not None:
            self.offer(self._next // spr, drive)
        offset = self._next % spr
        if offset == 0:
            self._start_revolution(self._next // spr)
        while self._pending.shape[1] < self._block:
            self._acquire()
        speed, start_s = self._revs[0]
        block = NodeBlock(first_index=self._next, angle_rad=2 * np.pi * self._next / spr,
                          samples=self._pending[:, :self._block].copy(), speed_rpm=speed,
                          time_s=start_s + 60.0 / speed * offset / spr)
        self._pending = self._pending[:, self._block:]
        if offset + self._block == spr:
            self._revs.popleft()
        self._next += self._block
        return block

    def close(self) -> None:
        """Outputs to zero, the device released."""
        self._driver.close()

    # -- what the counters and the watchdog say -----------------------------------------
    @property
    def watchdog(self) -> WatchdogState:
        """The output watchdog's state (expired: outputs at zero)."""
        return self._wd

    @property
    def drives_clipped(self) -> int:
        """Drives a force or voltage limit clipped."""
        return self._clipped

    # -- internals ----------------------------------------------------------------------
    def _output_revolution(self, volts: FloatArray) -> FloatArray:
        """One revolution of ``volts`` as output samples at the last measured speed."""
        return drive_samples(volts, period_s=60.0 / self._speed_rpm, fs_hz=self._driver.fs_hz)

    def _start_revolution(self, rev: int) -> None:
        """Revolution ``rev`` begins (its first block is handed out): the revolution watchdog
        judges the newest drive; when it says ramp, the outputs play that drive ramped to
        zero once after the revolution playing, then zeros."""
        phase, ramp = self._hold.revolution(self._volts, rev - self._volts_rev)
        if phase == "ramp" and ramp is not None:
            self._play = self._player.queue(self._play, self._output_revolution(ramp),
                                            repeat=False)
            self._ramps += 1

    def _acquire(self) -> None:
        raw = self._driver.read(self._read)
        if raw.shape != (len(self._driver.channels), self._read):
            raise DeviceError(f"{self._source}: read {raw.shape}, expected "
                              f"({len(self._driver.channels)}, {self._read})")
        self._clock_s += self._read / self._driver.fs_hz
        self._wd = self._watchdog.judge(self._wd, self._clock_s)
        if self._driver.outputs:
            self._play, out = self._player.play(self._play, self._read,
                                                live=not self._wd.expired)
            self._driver.write(out)
        self._stream, domain = self._tracker.feed(self._stream, raw * self._gains[:, None])
        if domain is None:
            return
        self._pending = np.concatenate([self._pending, domain.samples], axis=1)
        self._revs.extend(zip(domain.speed_rpm.tolist(), domain.start_s.tolist(), strict=True))
        self._speed_rpm = float(domain.speed_rpm[-1])
