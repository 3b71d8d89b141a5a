"""The pure parts of the live DAQ sources (``nidaqmx:DEVICE``, ``sounddevice:DEVICE``):
source and channel specs, drive forces ↔ output volts with the limits, the output watchdog's
judgement and the drive player that turns one revolution of drive into output samples.
No hardware, no clock: the node (:mod:`meshguard.common.sources.live_node`) passes its sample clock
in.

Forces and volts (:class:`DriveScaling`). An actuator amplifier of gain ``G`` N/V (config
``daq.drive_n_per_v``) turns an output voltage ``V`` into the force ``F = G V``. A drive is
first limited to the allocator's ``±max_force_n`` (config ``allocator.max_force_n``), then to
the output range ``±max_volts`` (config ``daq.ao_max_v``)::

    V = clip(clip(F, -F_max, F_max) / G, -V_max, V_max)            (1)
    F = G V                                                        (2)

The output watchdog (:class:`DriveWatchdog`). The outputs are live while the last valid
drive is younger than ``timeout_s`` on the node's sample clock (samples acquired / fs) and
zero otherwise, from start-up until the first drive too. Its trips are counted.

The drive player (:class:`DrivePlayer`). A drive is the forces of one revolution,
``(3, samples_per_rev)`` in the angle domain; the outputs run on the time-domain sample
clock. Sample ``k`` of the drive is held for ``1 / samples_per_rev`` of the revolution
period measured last (``60 / speed_rpm`` s), as the plant holds it for one sample
(:class:`meshguard.common.wire.messages.ActuatorDrive`)::

    out[j] = volts[floor(j · samples_per_rev / M)],  j = 0 … M - 1,  M = round(fs · period)  (3)

A new drive starts when the revolution playing ends; without one the last revolution plays
again (the drive is a periodic force), until the watchdog zeroes it -- except a revolution
queued to play once (the revolution watchdog's ramp to zero,
:class:`meshguard.common.control.drive_schedule.NodeWatchdog`), which zeros follow. The
output's phase is not locked to the shaft's angle: it lags by the output buffer's length
(constant at a constant speed), for the controller's secondary-path identification to absorb.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import FloatArray
from meshguard.common.errors import MeshGuardError

__all__ = [
    "LIVE_SCHEMES",
    "DrivePlayer",
    "DriveScaling",
    "DriveWatchdog",
    "LiveSource",
    "LiveSourceError",
    "PlayerState",
    "WatchdogState",
    "drive_samples",
    "is_live_source",
    "nidaqmx_channels",
    "parse_live_source",
    "sound_channels",
]

LiveScheme = Literal["nidaqmx", "sounddevice"]
LIVE_SCHEMES: tuple[LiveScheme, ...] = ("nidaqmx", "sounddevice")
EXTRAS: dict[LiveScheme, str] = {"nidaqmx": "nidaqmx", "sounddevice": "sound"}
_RANGE = re.compile(r"^(?P<stem>[A-Za-z_]*?)(?P<lo>\d+):(?P<hi>\d+)$")


class LiveSourceError(MeshGuardError, ValueError):
    """A malformed live source or channel spec (one line, what to write instead)."""


@dataclass(frozen=True)
class LiveSource:
    """``nidaqmx:Dev1`` → (``nidaqmx``, ``Dev1``); ``sounddevice:2`` → (``sounddevice``, 2);
    ``sounddevice:USB Audio`` → (``sounddevice``, ``USB Audio``).

    Attributes
    ----------
    scheme : {"nidaqmx", "sounddevice"}
    device : str or int
        NI device name as in NI MAX; a sound device's index or (part of) its name.
    """

    scheme: LiveScheme
    device: str | int

    @property
    def extra(self) -> str:
        """The pip extra that installs the scheme's package (``meshguard[sound]``)."""
        return EXTRAS[self.scheme]


def is_live_source(source: str) -> bool:
    """Whether ``source`` names a live scheme (``nidaqmx:…``, ``sounddevice:…``)."""
    return source.partition(":")[0] in LIVE_SCHEMES


def parse_live_source(source: str) -> LiveSource:
    """Parse ``SCHEME:DEVICE`` (:class:`LiveSource`); :class:`LiveSourceError` otherwise.

    >>> parse_live_source("sounddevice:2")
    LiveSource(scheme='sounddevice', device=2)
    """
    scheme, sep, device = source.partition(":")
    device = device.strip()
    if scheme not in LIVE_SCHEMES or not sep or not device:
        raise LiveSourceError(f"live source {source!r}: expected nidaqmx:DEVICE (e.g. "
                              "nidaqmx:Dev1) or sounddevice:DEVICE (an index or a name)")
    if scheme == "nidaqmx":
        if not re.fullmatch(r"[A-Za-z0-9_]+", device):
            raise LiveSourceError(f"live source {source!r}: an NI device name is letters, "
                                  "digits and _ (as NI MAX shows it, e.g. Dev1, cDAQ1Mod1)")
        return LiveSource("nidaqmx", device)
    return LiveSource("sounddevice", int(device) if device.isdigit() else device)


def _expand(item: str) -> list[str]:
    """``ai0:2`` → ``ai0, ai1, ai2``; anything else unchanged."""
    m = _RANGE.match(item)
    if m is None:
        return [item]
    lo, hi = int(m["lo"]), int(m["hi"])
    if hi < lo:
        raise LiveSourceError(f"channel range {item!r}: the end is below the start")
    return [f"{m['stem']}{i}" for i in range(lo, hi + 1)]


def nidaqmx_channels(device: str, names: tuple[str, ...]) -> tuple[str, ...]:
    """Physical channels ``DEVICE/aiN`` of ``names`` (``ai0``, ``ai0:3``, or an already
    physical ``Mod1/ai0``), each once.

    >>> nidaqmx_channels("Dev1", ("ai0:2", "ai5"))
    ('Dev1/ai0', 'Dev1/ai1', 'Dev1/ai2', 'Dev1/ai5')
    """
    out = [name if "/" in name else f"{device}/{name}"
           for item in names for name in _expand(item.strip())]
    if not out or any(not re.fullmatch(r"[A-Za-z0-9_]+(/[A-Za-z0-9_]+)+", c) for c in out):
        raise LiveSourceError(f"channels {','.join(names)!r}: expected names like ai0,ai1 or "
                              "a range ai0:3")
    if len(set(out)) != len(out):
        raise LiveSourceError(f"channels {','.join(names)!r}: a channel is named twice")
    return tuple(out)


def sound_channels(names: tuple[str, ...] | None, available: int) -> tuple[int, ...]:
    """0-based input channel indices of a sound device with ``available`` inputs (``None``:
    all of them, at most 16).

    >>> sound_channels(("0", "2:3"), 4)
    (0, 2, 3)
    """
    if names is None:
        return tuple(range(min(available, 16)))
    try:
        out = tuple(int(name) for item in names for name in _expand(item.strip()))
    except ValueError:
        raise LiveSourceError(f"channels {','.join(names)!r}: a sound device's channels are "
                              "0-based indices, e.g. 0,1 or 0:3") from None
    bad = [c for c in out if not 0 <= c < available]
    if bad or not out or len(set(out)) != len(out):
        raise LiveSourceError(f"channels {','.join(names)!r}: the device has input channels "
                              f"0..{available - 1}, each to be named once")
    return out


@dataclass(frozen=True)
class DriveScaling:
    """Forces ↔ volts, eqs (1)–(2) of the module docstring.

    Parameters: ``n_per_v`` (G, N/V, finite, non-zero: negative for an inverting
    amplifier), ``max_force_n`` (F_max ≥ 0, N), ``max_volts`` (V_max > 0, V).
    """

    n_per_v: float
    max_force_n: float
    max_volts: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.n_per_v) and self.n_per_v != 0):
            raise ValueError(f"Parameter n_per_v={self.n_per_v!r} is not finite and non-zero!")
        if not (math.isfinite(self.max_force_n) and self.max_force_n >= 0):
            raise ValueError(f"Parameter max_force_n={self.max_force_n!r} is not >= 0!")
        if not (math.isfinite(self.max_volts) and self.max_volts > 0):
            raise ValueError(f"Parameter max_volts={self.max_volts!r} is not > 0!")

    def volts(self, forces_n: ArrayLike) -> tuple[FloatArray, bool]:
        """Output volts of ``forces_n`` (eq. 1), and whether a limit clipped any of them.

        >>> DriveScaling(100.0, 500.0, 10.0).volts([250.0, -900.0])
        (array([ 2.5, -5. ]), True)
        """
        f = np.asarray(forces_n, dtype=np.float64)
        limited = np.clip(f, -self.max_force_n, self.max_force_n)
        raw = limited / self.n_per_v
        v = np.clip(raw, -self.max_volts, self.max_volts)
        return v, bool(np.any(limited != f) or np.any(v != raw))

    def newtons(self, volts: ArrayLike) -> FloatArray:
        """The force an output of ``volts`` makes (eq. 2), N."""
        out: FloatArray = np.asarray(volts, dtype=np.float64) * self.n_per_v
        return out


@dataclass(frozen=True)
class WatchdogState:
    """What :class:`DriveWatchdog` carries: the sample-clock time of the last valid drive
    (s, None before the first), whether the outputs are zeroed, and the trips so far."""

    last_drive_s: float | None = None
    expired: bool = True
    trips: int = 0


@dataclass(frozen=True)
class DriveWatchdog:
    """The outputs' judgement: live while a valid drive came less than ``timeout_s`` ago."""

    timeout_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ValueError(f"Parameter timeout_s={self.timeout_s!r} is not > 0!")

    def on_drive(self, state: WatchdogState, now_s: float) -> WatchdogState:
        """A valid drive arrived at ``now_s``: the outputs are live again."""
        return replace(state, last_drive_s=now_s, expired=False)

    def judge(self, state: WatchdogState, now_s: float) -> WatchdogState:
        """The state at ``now_s``: expired (a trip when it was live) once ``now_s -
        last_drive_s >= timeout_s``.

        >>> w = DriveWatchdog(0.5)
        >>> w.judge(w.on_drive(WatchdogState(), 1.0), 1.5)
        WatchdogState(last_drive_s=1.0, expired=True, trips=1)
        """
        stale = state.last_drive_s is None or now_s - state.last_drive_s >= self.timeout_s
        if stale and not state.expired:
            return replace(state, expired=True, trips=state.trips + 1)
        return state


def drive_samples(volts: ArrayLike, *, period_s: float, fs_hz: float) -> FloatArray:
    """One revolution of drive ``volts`` (R, samples_per_rev) as ``round(fs · period)``
    output samples (R, M), eq. (3).

    >>> drive_samples([[0.0, 1.0]], period_s=1.0, fs_hz=8.0)
    array([[0., 0., 0., 0., 1., 1., 1., 1.]])
    """
    v = np.asarray(volts, dtype=np.float64)
    if not (math.isfinite(period_s) and period_s > 0 and math.isfinite(fs_hz) and fs_hz > 0):
        raise ValueError(f"Parameters {period_s=} and {fs_hz=} must be finite and > 0!")
    m = max(1, round(fs_hz * period_s))
    spr = v.shape[1]
    k = np.minimum((np.arange(m) * spr) // m, spr - 1)
    out: FloatArray = v[:, k]
    return out


@dataclass(frozen=True)
class PlayerState:
    """The revolution playing (R, M) volts and the next sample of it; the one to follow;
    whether each plays again when it ends with nothing queued (else zeros follow)."""

    playing: FloatArray
    position: int = 0
    pending: FloatArray | None = None
    repeat: bool = True
    pending_repeat: bool = True


@dataclass(frozen=True)
class DrivePlayer:
    """Output samples from revolutions of drive (module docstring); ``outputs`` rows."""

    outputs: int

    def initial(self) -> PlayerState:
        """Nothing to play: zeros until a revolution is queued, which then starts at once."""
        return PlayerState(playing=np.zeros((self.outputs, 0)))

    def queue(self, state: PlayerState, revolution: FloatArray, *, repeat: bool = True
              ) -> PlayerState:
        """Play ``revolution`` (R, M) when the one playing ends (replacing one queued); with
        ``repeat`` False only once, zeros after it."""
        if revolution.ndim != 2 or revolution.shape[0] != self.outputs:
            raise ValueError(f"revolution of shape {revolution.shape}: expected "
                             f"({self.outputs}, M)")
        return replace(state, pending=revolution, pending_repeat=repeat)

    def play(self, state: PlayerState, n: int, *, live: bool) -> tuple[PlayerState, FloatArray]:
        """The next ``n`` output samples (R, n), zeros where not ``live`` (the playing
        position runs on either way, so the revolutions keep their timing)."""
        out = np.zeros((self.outputs, n))
        done = 0
        while done < n:
            if state.position >= state.playing.shape[1]:
                if state.pending is None and state.playing.shape[1] == 0:
                    break  # nothing ever queued: zeros
                if state.pending is not None:
                    state = PlayerState(playing=state.pending, repeat=state.pending_repeat)
                elif state.repeat:
                    state = replace(state, position=0)
                else:
                    state = PlayerState(playing=np.zeros_like(state.playing))
            take = min(n - done, state.playing.shape[1] - state.position)
            out[:, done:done + take] = state.playing[:, state.position:state.position + take]
            state = replace(state, position=state.position + take)
            done += take
        return state, out if live else np.zeros_like(out)
