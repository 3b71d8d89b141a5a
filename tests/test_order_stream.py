"""Streaming order tracking (common/dsp/order_stream.py) against the whole-record tracker on the
same signals: a tacho run-up 300 → 900 rpm and a ±2 % speed wander tracked by its mesh
line, cut into blocks of any size."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meshguard.common.dsp import order_tracking as ot
from meshguard.common.dsp.order_stream import OrderStream
from tests.test_order_tracking import (
    FS,
    SPR,
    TEETH,
    gear_signal,
    mesh_peak_and_coherence,
    run_up,
    tacho_signal,
    wander,
)

MESH = {"mode": "mesh", "nominal_speed_rpm": 600.0, "mesh_order": TEETH}
TACHO = {"mode": "tacho", "tacho_channel": 1, "min_speed_rpm": 250.0, "max_speed_rpm": 950.0}


def band_limited(theta_rev: np.ndarray) -> np.ndarray:
    """Mesh orders 1-2, a sideband and the shaft line, no noise: below every anti-alias
    cut-off, so a window's low-pass and the record's leave it alike."""
    p = 2 * np.pi * theta_rev
    return (np.cos(TEETH * p) + 0.5 * np.cos(2 * TEETH * p + 1.0)
            + 0.3 * np.cos((TEETH + 1) * p) + 0.2 * np.cos(p))


def stream(x: np.ndarray, chunks: list[int] | int, **options: object) -> ot.AngleDomain:
    """``x`` fed to an :class:`OrderStream` in blocks of ``chunks`` samples (cycled)."""
    tracker = OrderStream(fs_hz=FS, samples_per_rev=SPR, **options)  # type: ignore[arg-type]
    sizes = [chunks] if isinstance(chunks, int) else chunks
    state, parts, at, i = tracker.initial(x.shape[0]), [], 0, 0
    while at < x.shape[1]:
        size = sizes[i % len(sizes)]
        state, out = tracker.feed(state, x[:, at:at + size])
        parts += [out] if out is not None else []
        at, i = at + size, i + 1
    revs = np.concatenate([p.first_rev + np.arange(p.revolutions) for p in parts])
    assert np.array_equal(revs, np.arange(revs[0], revs[0] + revs.size))  # no gap, no repeat
    return ot.AngleDomain(samples=np.concatenate([p.samples for p in parts], axis=1),
                          samples_per_rev=SPR, speed_rpm=np.concatenate([p.speed_rpm
                                                                         for p in parts]),
                          start_s=np.concatenate([p.start_s for p in parts]),
                          first_rev=parts[0].first_rev)


def common_revs(a: ot.AngleDomain, b: ot.AngleDomain) -> tuple[slice, slice]:
    """The revolutions both hold, as sample slices of ``a`` and ``b``."""
    first = max(a.first_rev, b.first_rev)
    last = min(a.first_rev + a.revolutions, b.first_rev + b.revolutions)
    assert last - first > 20
    return (slice((first - a.first_rev) * SPR, (last - a.first_rev) * SPR),
            slice((first - b.first_rev) * SPR, (last - b.first_rev) * SPR))


def test_tacho_stream_is_the_whole_record() -> None:
    t, theta = run_up(20.0)
    x = np.stack([band_limited(theta), tacho_signal(theta)])
    whole = ot.order_track(x, fs_hz=FS, samples_per_rev=SPR, **TACHO)  # type: ignore[arg-type]
    live = stream(x, 1000, **TACHO)
    sa, sb = common_revs(live, whole)
    ra, rb = slice(sa.start // SPR, sa.stop // SPR), slice(sb.start // SPR, sb.stop // SPR)
    np.testing.assert_allclose(live.start_s[ra], whole.start_s[rb], atol=1e-9)  # same edges
    np.testing.assert_allclose(live.speed_rpm[ra], whole.speed_rpm[rb], rtol=1e-6)
    scale = np.std(whole.samples)
    assert np.max(np.abs(live.samples[:, sa] - whole.samples[:, sb])) < 1e-3 * scale
    true = np.interp(live.start_s, t, theta)  # the first edge found is at θ = 1
    assert np.max(np.abs(true - 1 - (live.first_rev + np.arange(live.revolutions)))) < 3e-5


def test_mesh_stream_tracks_a_wander_like_the_whole_record() -> None:
    t, theta = wander(0.02, duration_s=12.0)
    x = np.stack([gear_signal(theta, teeth=TEETH, seed=s) for s in range(2)])
    whole_angle = ot.angle_from_mesh(x[0], fs_hz=FS, mesh_order=TEETH, nominal_speed_rpm=600)
    live = stream(x, 1000, reference_channel=0, **MESH)
    revs = live.first_rev + np.arange(live.revolutions)
    versus_whole = np.interp(live.start_s, whole_angle.times_s, whole_angle.angles_rev) - revs
    assert np.max(np.abs(versus_whole)) * 360 < 0.2  # same origin; measured 0.13°
    versus_true = np.interp(live.start_s, t, theta) - revs
    assert np.ptp(versus_true) * 360 < 0.55  # measured 0.46°, the whole record's 0.42°
    assert np.std(versus_true) * 360 < 0.1  # no drift from window to window: 0.085° rms
    peak, coherence = mesh_peak_and_coherence(live, teeth=TEETH)
    assert abs(peak - TEETH) <= 0.02 and coherence >= 0.95


def test_mesh_stream_samples_match_the_whole_record() -> None:
    _, theta = wander(0.02, duration_s=12.0)
    x = band_limited(theta)[None]
    whole = ot.order_track(x, fs_hz=FS, samples_per_rev=SPR, **MESH)  # type: ignore[arg-type]
    live = stream(x, 997, **MESH)
    sa, sb = common_revs(live, whole)
    diff = live.samples[:, sa] - whole.samples[:, sb]
    assert np.sqrt(np.mean(diff**2)) < 0.04 * np.std(whole.samples)  # measured 0.022


def test_constant_speed_stream_is_the_whole_record() -> None:
    _, theta = wander(0.0, duration_s=6.0)
    x = band_limited(theta)[None]
    options = {"mode": "none", "nominal_speed_rpm": 600.0}
    whole = ot.order_track(x, fs_hz=FS, samples_per_rev=SPR, **options)  # type: ignore[arg-type]
    live = stream(x, 500, **options)
    sa, sb = common_revs(live, whole)
    assert np.max(np.abs(live.samples[:, sa] - whole.samples[:, sb])) < 1e-6
    np.testing.assert_allclose(live.speed_rpm, 600.0, rtol=1e-9)


@settings(max_examples=10, deadline=None)
@given(st.lists(st.integers(1, 5000), min_size=1, max_size=6))
def test_any_chunking_gives_the_same_stream(chunks: list[int]) -> None:
    _, theta = wander(0.02, duration_s=6.0)
    x = gear_signal(theta, teeth=TEETH)[None]
    reference = stream(x, 4096, **MESH)
    got = stream(x, chunks, **MESH)
    assert got.first_rev == reference.first_rev
    n = min(got.samples.shape[1], reference.samples.shape[1])
    assert n >= 20 * SPR
    np.testing.assert_array_equal(got.samples[:, :n], reference.samples[:, :n])


def test_stream_errors_are_the_trackers() -> None:
    _, theta = wander(0.04, duration_s=6.0)  # ±4 % at N = 16: outside the mesh band
    with pytest.raises(ot.TrackingLostError):
        stream(gear_signal(theta, teeth=TEETH)[None], 2000, **MESH)
    t, theta = run_up(20.0)
    pulses = tacho_signal(theta)
    pulses[(t > 10.0) & (t < 10.12)] = 0.0  # one pulse lost
    with pytest.raises(ot.TachoPulseError, match="missing"):
        stream(np.stack([band_limited(theta), pulses]), 2000, **TACHO)
    tracker = OrderStream(fs_hz=FS, samples_per_rev=SPR, **MESH)  # type: ignore[arg-type]
    with pytest.raises(ot.OrderTrackingError, match="NaN"):
        tracker.feed(tracker.initial(1), np.full((1, 10), np.nan))
    with pytest.raises(ot.OrderTrackingError, match="shape"):
        tracker.feed(tracker.initial(2), np.zeros((1, 10)))
    with pytest.raises(ot.OrderTrackingError, match="tacho_channel"):
        OrderStream(fs_hz=FS, samples_per_rev=SPR, mode="tacho")
