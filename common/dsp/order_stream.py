r"""Streaming order tracking: a live time-domain stream to angle-domain revolutions, block by
block, the state carried between blocks (``state, out = tracker.feed(state, block)``).

The whole-record tracker (:mod:`meshguard.common.dsp.order_tracking`) runs on overlapping windows of
exactly ``window_samples`` samples; which windows are processed depends on the signal only,
never on how it was cut into blocks, so any chunking gives bit for bit the same output. For
each window:

1. the shaft angle ``θ_w(t)`` of the window, as
:func:`~meshguard.common.dsp.order_tracking.order_track`
   computes it (tacho edges, the mesh harmonic's phase, or the constant nominal speed);
2. stitched to the stream's angle: ``θ(t) = θ_w(t) + c``, ``c`` the median of
   ``θ_prev(t) - θ_w(t)`` at 65 times across the span the window shares with the previous
   one, both inside their margins (step 3), where both are accurate, rounded to whole pulses ``1 /
   pulses_per_rev`` (``tacho``: edge ``i`` is at ``i / P`` in every window) or whole teeth
   ``1 / N`` (``mesh``: each window's phase is the mesh line's own, modulo 2π), so the
   windows' errors do not add up; the first window has ``c = 0``, so the stream's angle
   zero is the whole-record tracker's on the same signal;
3. the whole revolutions ``r`` with ``θ(t) ∈ [r, r + 1]`` inside the window's knots less a
   margin at each end (``(1 + 20 / samples_per_rev)`` slow revolutions: the cubic spline's
   ends and the anti-alias FIR's half length, ``≈ 18.1 / samples_per_rev`` revolutions at
   its stop band ``samples_per_rev · f_min / 2``), from the first not yet emitted, read by
   :func:`~meshguard.common.dsp.order_tracking.read_revolutions`;
4. the samples kept for the next window: from ``t(r_next) - margin - lead`` on, ``lead``
   the part of a window the tracker cannot use at its start (mesh: the ``⌈2 /
   bandwidth_orders⌉`` revolutions it trims; tacho: one pulse at the slowest speed; none:
   nothing), and 0.1 slow revolution more (the mesh knots' spacing, the first sample).

A window spans ``2 (lead + margin)`` plus ``hop_revs`` slow revolutions, so each one advances
by at least ``hop_revs - 1`` revolutions; the latency from a sample to its revolution is
at most one window (mesh, N = 16, 600 rpm, defaults: 14 revolutions, 1.4 s).

Differences from the whole record (measured in ``tests/test_order_stream.py``, fs 6.4 kHz,
512 samples/rev): tacho, the same edges -- revolution start times within 10⁻⁹ s and
band-limited samples within 10⁻³ of their rms (the spline's ends differ); mesh (N = 16,
±2 % wander at 0.5 Hz), the angle within 0.13° of the whole record's, 0.085° rms from the
true angle (the whole record: 0.096°), samples within 2.2 % rms; constant speed, within
10⁻⁶. The anti-alias low-pass's cut-off follows each window's slowest revolution instead
of the record's. Errors of the whole-record tracker
(:class:`~meshguard.common.dsp.order_tracking.TachoPulseError`, ``SpeedRangeError``,
``TrackingLostError``) are raised by the window that meets them; the stream cannot go on
after one (its angle is lost), a new one starts with :meth:`OrderStream.initial`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import FloatArray
from meshguard.common.dsp.order_tracking import (
    AngleDomain,
    Mode,
    OrderTrackingError,
    ShaftAngle,
    angle_constant,
    angle_from_mesh,
    angle_from_tacho,
    check_speeds,
    mesh_reference_channel,
    read_revolutions,
)

__all__ = ["OrderStream", "StreamState"]

FIR_HALF_REVS = 20.0  # > 18.1 / samples_per_rev revolutions (module docstring), per spr
OFFSET_POINTS = 65  # times at which two windows' angles are compared (step 2)
KNOT_SLACK_REVS = 0.1  # kept beyond lead + margin: > the mesh knots' spacing (1/64 rev), the
# first sample (the cubic reads start at sample 1) and rounding


@dataclass(frozen=True)
class StreamState:
    """What :class:`OrderStream` carries from one block to the next.

    Attributes
    ----------
    samples : ndarray, shape (C, M)
        Time samples not yet consumed (the tacho row included).
    start : int
        Global index of ``samples[:, 0]`` (samples since the stream began).
    angle : ShaftAngle or None
        The last window's knots in stream time (s from the stream's first sample) and stream
        angle (rev); None before the first window.
    next_rev : int or None
        The next revolution to emit; None before the first.
    reference : int or None
        ``mesh``: the reference row, chosen on the first window when not given.
    """

    samples: FloatArray
    start: int = 0
    angle: ShaftAngle | None = None
    next_rev: int | None = None
    reference: int | None = None


@dataclass(frozen=True)
class OrderStream:
    """Parameters of a streaming tracker; those of
    :func:`meshguard.common.dsp.order_tracking.order_track`
    plus ``hop_revs`` (>= 2), the slow revolutions a window adds beyond what it shares.

    The slow speed ``f_slow`` sizing the windows is ``min_speed_rpm`` for ``tacho`` (which
    needs it and ``max_speed_rpm``), the nominal speed less the mesh band's tolerance for
    ``mesh`` (``1 - 0.8 bandwidth_orders / mesh_order``), the nominal speed for ``none``.
    """

    fs_hz: float
    samples_per_rev: int
    mode: Mode
    nominal_speed_rpm: float | None = None
    mesh_order: int | None = None
    reference_channel: int | None = None
    bandwidth_orders: float = 0.5
    tacho_channel: int | None = None
    pulses_per_rev: int = 1
    min_speed_rpm: float | None = None
    max_speed_rpm: float | None = None
    hop_revs: int = 4

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fs_hz) and self.fs_hz > 0):
            raise OrderTrackingError(f"Parameter fs_hz={self.fs_hz!r} is not a number > 0!")
        if not (isinstance(self.hop_revs, int) and self.hop_revs >= 2):
            raise OrderTrackingError(f"Parameter hop_revs={self.hop_revs!r} is not an int >= 2!")
        if self.mode == "tacho" and (self.tacho_channel is None or self.min_speed_rpm is None
                                     or self.max_speed_rpm is None):
            raise OrderTrackingError("mode 'tacho' needs tacho_channel, min_speed_rpm and "
                                     "max_speed_rpm")
        if self.mode == "mesh" and (self.mesh_order is None or self.nominal_speed_rpm is None):
            raise OrderTrackingError("mode 'mesh' needs mesh_order and nominal_speed_rpm")
        if self.mode == "none" and self.nominal_speed_rpm is None:
            raise OrderTrackingError("mode 'none' needs nominal_speed_rpm")
        if self.mode not in ("tacho", "mesh", "none"):
            raise OrderTrackingError(f"Parameter mode={self.mode!r} is not tacho, mesh or none!")

    # -- sizes, s ---------------------------------------------------------------------
    @property
    def slow_hz(self) -> float:
        """``f_slow``, Hz (class docstring)."""
        if self.mode == "tacho":
            assert self.min_speed_rpm is not None
            return self.min_speed_rpm / 60.0
        assert self.nominal_speed_rpm is not None
        if self.mode == "mesh":
            assert self.mesh_order is not None
            return self.nominal_speed_rpm / 60.0 * (1 - 0.8 * self.bandwidth_orders
                                                    / self.mesh_order)
        return self.nominal_speed_rpm / 60.0

    @property
    def margin_s(self) -> float:
        """Left unused at each end of a window's knots, s (module docstring, step 3)."""
        return (1.0 + FIR_HALF_REVS / self.samples_per_rev) / self.slow_hz

    @property
    def lead_s(self) -> float:
        """The start of a window without knots, s (module docstring, step 4)."""
        if self.mode == "mesh":  # the trimmed revolutions
            assert self.nominal_speed_rpm is not None
            return math.ceil(2.0 / self.bandwidth_orders) / (self.nominal_speed_rpm / 60.0)
        if self.mode == "tacho":
            return 1.0 / (self.pulses_per_rev * self.slow_hz)
        return 0.0

    @property
    def window_samples(self) -> int:
        """Samples of one window: ``2 (lead + margin) + hop_revs / f_slow`` seconds."""
        return math.ceil(self.fs_hz * (2 * (self.lead_s + self.margin_s)
                                       + self.hop_revs / self.slow_hz))

    # -- the stream ---------------------------------------------------------------------
    def initial(self, channels: int) -> StreamState:
        """The state before the first sample of a stream of ``channels`` rows."""
        return StreamState(samples=np.empty((channels, 0)),
                           reference=self.reference_channel)

    def feed(self, state: StreamState, block: ArrayLike
             ) -> tuple[StreamState, AngleDomain | None]:
        """Append ``block`` (C, n) to the stream: the new state, and the revolutions it
        completed (tacho row left out; ``start_s`` from the stream's first sample) or None.
        """
        x = np.asarray(block, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] != state.samples.shape[0]:
            raise OrderTrackingError(f"block of shape {x.shape}: expected "
                                     f"({state.samples.shape[0]}, n)")
        if not np.all(np.isfinite(x)):
            raise OrderTrackingError("samples contain NaN or infinity")
        state = replace(state, samples=np.concatenate([state.samples, x], axis=1))
        parts: list[AngleDomain] = []
        n = self.window_samples
        while state.samples.shape[1] >= n:
            state, part = self._window(state, n)
            parts.append(part)
        if not parts:
            return state, None
        return state, AngleDomain(
            samples=np.concatenate([p.samples for p in parts], axis=1),
            samples_per_rev=self.samples_per_rev,
            speed_rpm=np.concatenate([p.speed_rpm for p in parts]),
            start_s=np.concatenate([p.start_s for p in parts]), first_rev=parts[0].first_rev)

    def _window_angle(self, x: FloatArray, reference: int) -> ShaftAngle:
        """The window's own shaft angle (times from its first sample)."""
        if self.mode == "tacho":
            assert self.tacho_channel is not None and self.min_speed_rpm is not None
            assert self.max_speed_rpm is not None
            return angle_from_tacho(x[self.tacho_channel], fs_hz=self.fs_hz,
                                    pulses_per_rev=self.pulses_per_rev,
                                    min_speed_rpm=self.min_speed_rpm,
                                    max_speed_rpm=self.max_speed_rpm)
        assert self.nominal_speed_rpm is not None
        if self.mode == "mesh":
            assert self.mesh_order is not None
            return angle_from_mesh(x[reference], fs_hz=self.fs_hz, mesh_order=self.mesh_order,
                                   nominal_speed_rpm=self.nominal_speed_rpm,
                                   bandwidth_orders=self.bandwidth_orders)
        return angle_constant(x.shape[1], fs_hz=self.fs_hz,
                              nominal_speed_rpm=self.nominal_speed_rpm)

    def _offset(self, previous: ShaftAngle | None, times_s: FloatArray,
                angles_rev: FloatArray, valid_from_s: float) -> float:
        """``c`` of the module docstring: the angle carried over from the previous window,
        from the knots both windows hold inside their margins (``previous`` is kept to its
        own; this window's start at ``valid_from_s``), where both are accurate."""
        if previous is None:
            return 0.0
        lo = max(previous.times_s[0], valid_from_s, times_s[0])
        hi = min(previous.times_s[-1], times_s[-1])
        if not hi > lo:
            raise OrderTrackingError("a window shares no time with the previous one")
        grid = np.linspace(lo, hi, OFFSET_POINTS)
        c = float(np.median(np.interp(grid, previous.times_s, previous.angles_rev)
                            - np.interp(grid, times_s, angles_rev)))
        step = {"tacho": self.pulses_per_rev, "mesh": self.mesh_order}.get(self.mode)
        return c if step is None else round(c * step) / step

    def _window(self, state: StreamState, n: int) -> tuple[StreamState, AngleDomain]:
        """Process ``state.samples[:, :n]`` (steps 1–4 of the module docstring)."""
        x = state.samples[:, :n]
        t0 = state.start / self.fs_hz
        reference = state.reference
        if self.mode == "mesh" and reference is None:
            assert self.mesh_order is not None and self.nominal_speed_rpm is not None
            reference = mesh_reference_channel(
                x, fs_hz=self.fs_hz, mesh_order=self.mesh_order,
                nominal_speed_rpm=self.nominal_speed_rpm,
                bandwidth_orders=self.bandwidth_orders)
        own = self._window_angle(x, reference or 0)
        lo_s = max(own.times_s[0], 1.0 / self.fs_hz) + self.margin_s
        hi_s = min(own.times_s[-1], (n - 3) / self.fs_hz) - self.margin_s
        c = self._offset(state.angle, own.times_s + t0, own.angles_rev, lo_s + t0)
        angle = ShaftAngle(times_s=own.times_s, angles_rev=own.angles_rev + c,
                           interpolation=own.interpolation)
        lo, hi = np.interp([lo_s, hi_s], angle.times_s, angle.angles_rev)
        first = math.ceil(lo) if state.next_rev is None else state.next_rev
        if first < math.ceil(lo):
            raise OrderTrackingError(f"revolution {first} fell out of the window (the shaft "
                                     "ran slower than the tracker's slowest speed)")
        last = math.floor(hi)
        if last <= first:
            raise OrderTrackingError(f"no whole revolution in a window of {n} samples (the "
                                     "shaft ran slower than the tracker's slowest speed)")
        tacho = self.tacho_channel if self.mode == "tacho" else None
        tracked = x if tacho is None else np.delete(x, tacho, axis=0)
        part = read_revolutions(tracked, angle, fs=self.fs_hz, spr=self.samples_per_rev,
                                first=first, last=last, anti_alias=True)
        if self.mode != "tacho":
            check_speeds(part.speed_rpm, part.start_s + t0, self.min_speed_rpm,
                         self.max_speed_rpm)
        keep_s = (float(angle.times_at(np.array([float(last)]))[0]) - self.margin_s
                  - self.lead_s - KNOT_SLACK_REVS / self.slow_hz)
        keep = min(max(math.floor(keep_s * self.fs_hz), 1), n - 1)
        inside = np.flatnonzero((angle.times_s >= lo_s) & (angle.times_s <= hi_s))
        kept = slice(max(inside[0] - 1, 0), inside[-1] + 2) if inside.size else slice(None)
        stream_angle = ShaftAngle(times_s=angle.times_s[kept] + t0,
                                  angles_rev=angle.angles_rev[kept],
                                  interpolation=angle.interpolation)
        state = StreamState(samples=state.samples[:, keep:], start=state.start + keep,
                            angle=stream_angle, next_rev=last, reference=reference)
        return state, replace(part, start_s=part.start_s + t0)
