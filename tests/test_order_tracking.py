"""Order tracking on synthetic recordings written here as CSV, WAV and TDMS (a tacho run-up
from 300 to 900 rpm, a ±2 % speed wander without tacho) and on the real GFD gearbox: the mesh
order stays at order N with a coherent phase; constant-speed resampling fails the same check;
bad tachos and speeds out of range are named errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile
from nptdms import ChannelObject, TdmsWriter

from meshguard.common.dsp import order_tracking as ot
from meshguard.common.sources.recordings import read_recording
from tests.conftest import GFD, needs_gfd

FS = 6400.0
SPR = 512
TEETH = 16


def gear_signal(theta_rev: np.ndarray, *, teeth: int, seed: int = 0) -> np.ndarray:
    """Mesh harmonics 1-2, shaft-order sidebands, a once-per-rev line and noise at shaft angle
    ``theta_rev`` (revolutions)."""
    rng = np.random.default_rng(seed)
    phase = 2 * np.pi * theta_rev
    return 0.2 * (np.cos(teeth * phase) + 0.5 * np.cos(2 * teeth * phase + 1.0)
                  + 0.3 * np.cos((teeth + 1) * phase) + 0.3 * np.cos((teeth - 1) * phase - 0.5)
                  + 0.2 * np.cos(phase) + 0.3 * rng.standard_normal(theta_rev.size))


def tacho_signal(theta_rev: np.ndarray, *, pulses_per_rev: int = 1) -> np.ndarray:
    """0-1 V pulses with a finite rise time, rising through 0.5 V at ``θ = k / P``."""
    return 0.5 + 0.5 * np.tanh(np.sin(2 * np.pi * pulses_per_rev * theta_rev) / 0.1)


def run_up(duration_s: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Time and shaft angle of a linear run-up from 300 to 900 rpm."""
    t = np.arange(round(duration_s * FS)) / FS
    accel_hz_per_s = (15.0 - 5.0) / duration_s
    return t, 5.0 * t + 0.5 * accel_hz_per_s * t**2


def wander(deviation: float, *, duration_s: float = 30.0, shaft_hz: float = 10.0,
           rate_hz: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Time and shaft angle of a speed ``shaft_hz · (1 + deviation · sin(2π rate t))``."""
    t = np.arange(round(duration_s * FS)) / FS
    theta = shaft_hz * t - deviation * shaft_hz / (2 * np.pi * rate_hz) * np.cos(
        2 * np.pi * rate_hz * t)
    return t, theta


def write(fmt: str, path: Path, rows: np.ndarray, names: list[str]) -> str:
    """Write ``rows`` (C, N) as a ``fmt`` file; return its source string."""
    if fmt == "csv":
        np.savetxt(path.with_suffix(".csv"), rows.T, delimiter=",", fmt="%.9g",
                   header=",".join(names), comments="")
        return f"csv:{path.with_suffix('.csv')}"
    if fmt == "wav":
        soundfile.write(path.with_suffix(".wav"), rows.T, int(FS), subtype="FLOAT")
        return f"wav:{path.with_suffix('.wav')}"
    with TdmsWriter(str(path.with_suffix(".tdms"))) as writer:
        writer.write_segment([ChannelObject("bench", name, row,
                                            properties={"wf_increment": 1 / FS})
                              for name, row in zip(names, rows, strict=True)])
    return f"tdms:{path.with_suffix('.tdms')}"


def mesh_peak_and_coherence(domain: ot.AngleDomain, *, teeth: int, row: int = 0,
                            revs: slice = slice(0, 50)) -> tuple[float, float]:
    """Strongest order in ``[teeth - 4, teeth + 4]`` of the revolutions ``revs`` (resolution
    1/16 of the 1/R bin) and the phase coherence ``|mean(E_r / |E_r|)|`` of order ``teeth``."""
    per_rev = domain.by_revolution()[row, revs]
    y = per_rev.ravel()
    spectrum = np.abs(np.fft.rfft(y, n=16 * y.size))
    orders = np.arange(spectrum.size) / (16 * per_rev.shape[0])
    band = (orders >= teeth - 4) & (orders <= teeth + 4)
    peak = float(orders[band][np.argmax(spectrum[band])])
    e = np.fft.rfft(per_rev, axis=1)[:, teeth]
    return peak, float(np.abs(np.mean(e / np.abs(e))))


@pytest.fixture(scope="module")
def run_up_rows() -> tuple[np.ndarray, np.ndarray]:
    t, theta = run_up()
    return t, np.stack([gear_signal(theta, teeth=TEETH), tacho_signal(theta)])


@pytest.mark.parametrize("fmt", ["csv", "wav", "tdms"])
def test_tacho_run_up(tmp_path: Path, fmt: str, run_up_rows: tuple[np.ndarray, np.ndarray]
                      ) -> None:
    _t, rows = run_up_rows
    source = write(fmt, tmp_path / "runup", rows, ["accel", "tacho"])
    rec = read_recording(source, fs_hz=FS)
    domain = ot.order_track(rec.samples, fs_hz=rec.fs_hz, samples_per_rev=SPR, mode="tacho",
                            tacho_channel=1, min_speed_rpm=250, max_speed_rpm=950)
    assert domain.samples.shape == (1, domain.revolutions * SPR)
    assert domain.revolutions >= 195  # 200 revolutions in the run, the ends cut
    for revs in (slice(0, 50), slice(-50, None)):  # slow and fast ends
        peak, coherence = mesh_peak_and_coherence(domain, teeth=TEETH, revs=revs)
        assert abs(peak - TEETH) <= 0.02 and coherence >= 0.95, (revs, peak, coherence)
    true_rpm = 60 * (5.0 + 0.5 * (domain.start_s + 30 / domain.speed_rpm))  # mid-revolution
    np.testing.assert_allclose(domain.speed_rpm, true_rpm, rtol=1e-4)
    # constant-speed resampling at the mean speed fails the same check
    constant = ot.order_track(rec.samples[:1], fs_hz=FS, samples_per_rev=SPR, mode="none",
                              nominal_speed_rpm=600)
    _, coherence = mesh_peak_and_coherence(constant, teeth=TEETH)
    assert coherence < 0.5


@pytest.mark.parametrize("fmt", ["csv", "wav", "tdms"])
def test_mesh_tracking_of_a_speed_wander(tmp_path: Path, fmt: str) -> None:
    _, theta = wander(0.02)
    source = write(fmt, tmp_path / "wander", gear_signal(theta, teeth=TEETH)[None], ["a1"])
    rec = read_recording(source, fs_hz=FS)
    mesh = ot.order_track(rec.samples, fs_hz=FS, samples_per_rev=SPR, mode="mesh",
                          mesh_order=TEETH, nominal_speed_rpm=600)
    peak, coherence = mesh_peak_and_coherence(mesh, teeth=TEETH)
    assert abs(peak - TEETH) <= 0.02 and coherence >= 0.95, (peak, coherence)
    assert mesh.speed_rpm.min() < 600 * 0.985 and mesh.speed_rpm.max() > 600 * 1.015
    constant = ot.order_track(rec.samples, fs_hz=FS, samples_per_rev=SPR, mode="none",
                              nominal_speed_rpm=600)
    peak, coherence = mesh_peak_and_coherence(constant, teeth=TEETH)
    assert not (abs(peak - TEETH) <= 0.02 and coherence >= 0.95), (peak, coherence)
    assert coherence < 0.5


def test_mesh_angle_error() -> None:
    """The tracked angle follows the true one to a small fraction of a tooth (1/16 rev)."""
    t, theta = wander(0.02)
    angle = ot.angle_from_mesh(gear_signal(theta, teeth=TEETH), fs_hz=FS, mesh_order=TEETH,
                               nominal_speed_rpm=600)
    error_deg = 360 * (angle.angles_rev - np.interp(angle.times_s, t, theta))
    error_deg -= error_deg.mean()
    assert np.abs(error_deg).max() < 0.5


def test_tacho_edges_are_sub_sample() -> None:
    t = np.arange(4000) / FS
    theta = 7.3 * t + 0.123
    edges = ot.tacho_edges(tacho_signal(theta), fs_hz=FS)
    true = (np.arange(1, 5) - 0.123) / 7.3
    np.testing.assert_allclose(edges, true, atol=0.01 / FS)


def test_anti_alias_filter() -> None:
    """A 2.9 kHz resonance is above the output Nyquist frequency at 300 rpm
    (512 · 5 Hz / 2 = 1.28 kHz): with the low-pass it stays out of the angle domain."""
    t, theta = run_up()
    accel = gear_signal(theta, teeth=TEETH) + np.cos(2 * np.pi * 2900 * t)
    angle = ot.angle_from_tacho(tacho_signal(theta), fs_hz=FS, min_speed_rpm=250,
                                max_speed_rpm=950)

    def off_order_power(anti_alias: bool) -> float:
        domain = ot.resample_to_angle(accel[None], angle, fs_hz=FS, samples_per_rev=SPR,
                                      anti_alias=anti_alias)
        per_rev = domain.by_revolution()[0, :40]
        spectrum = np.abs(np.fft.rfft(per_rev.ravel())) ** 2
        spectrum[::40] = 0  # drop the integer orders
        return float(spectrum.sum())

    assert off_order_power(True) * 100 < off_order_power(False)


def test_missing_tacho_pulse() -> None:
    t, theta = run_up()
    tacho = tacho_signal(theta)
    gap = (theta > 49.9) & (theta < 50.6)
    tacho[gap] = 0.0  # pulse 50 lost
    with pytest.raises(ot.TachoPulseError, match="missing pulse") as info:
        ot.angle_from_tacho(tacho, fs_hz=FS, min_speed_rpm=250, max_speed_rpm=950)
    when = float(np.interp(49.0, theta, t))
    assert f"t = {when:.2f}" in str(info.value)


def test_extra_tacho_pulse() -> None:
    _t, theta = run_up()
    tacho = tacho_signal(theta)
    tacho[(theta > 80.7) & (theta < 80.75)] = 1.0  # a glitch between pulses 80 and 81
    with pytest.raises(ot.TachoPulseError, match="extra pulse"):
        ot.angle_from_tacho(tacho, fs_hz=FS, min_speed_rpm=250, max_speed_rpm=950)


def test_no_tacho_pulses() -> None:
    with pytest.raises(ot.TachoPulseError, match="constant"):
        ot.angle_from_tacho(np.ones(10_000), fs_hz=FS, min_speed_rpm=250, max_speed_rpm=950)


def test_tacho_speed_outside_range() -> None:
    _, theta = run_up()
    with pytest.raises(ot.SpeedRangeError, match="below the tracker's range"):
        ot.angle_from_tacho(tacho_signal(theta), fs_hz=FS, min_speed_rpm=400,
                            max_speed_rpm=950)
    with pytest.raises(ot.SpeedRangeError, match="above the tracker's range"):
        ot.angle_from_tacho(tacho_signal(theta), fs_hz=FS, min_speed_rpm=250,
                            max_speed_rpm=800)


def test_mesh_speed_outside_band_is_lost() -> None:
    """16 · 4 % = 0.64 orders: the mesh line leaves the 0.5-order band, and the tracker says so."""
    _, theta = wander(0.04)
    with pytest.raises(ot.TrackingLostError, match="mesh tracking lost at t ="):
        ot.order_track(gear_signal(theta, teeth=TEETH)[None], fs_hz=FS, samples_per_rev=SPR,
                       mode="mesh", mesh_order=TEETH, nominal_speed_rpm=600)


def test_mesh_speed_outside_given_range() -> None:
    _, theta = wander(0.02)
    with pytest.raises(ot.SpeedRangeError, match="above the tracker's range"):
        ot.order_track(gear_signal(theta, teeth=TEETH)[None], fs_hz=FS, samples_per_rev=SPR,
                       mode="mesh", mesh_order=TEETH, nominal_speed_rpm=600,
                       max_speed_rpm=606)


def test_mesh_on_noise_is_lost() -> None:
    noise = np.random.default_rng(3).standard_normal(round(20 * FS))
    with pytest.raises(ot.TrackingLostError):
        ot.angle_from_mesh(noise, fs_hz=FS, mesh_order=TEETH, nominal_speed_rpm=600)


@pytest.mark.parametrize("options", [
    {"mode": "tacho"}, {"mode": "mesh", "nominal_speed_rpm": 600},
    {"mode": "none"}, {"mode": "spline", "nominal_speed_rpm": 600},
    {"mode": "none", "nominal_speed_rpm": float("nan")},
    {"mode": "mesh", "nominal_speed_rpm": 600, "mesh_order": 16, "bandwidth_orders": 1.5},
])
def test_bad_parameters(options: dict[str, object]) -> None:
    x = gear_signal(wander(0.0, duration_s=5.0)[1], teeth=TEETH)[None]
    with pytest.raises(ot.OrderTrackingError):
        ot.order_track(x, fs_hz=FS, samples_per_rev=SPR, **options)  # type: ignore[arg-type]


def test_nan_samples_rejected() -> None:
    x = np.ones((1, 1000))
    x[0, 10] = np.nan
    with pytest.raises(ot.OrderTrackingError, match="NaN"):
        ot.order_track(x, fs_hz=FS, samples_per_rev=SPR, mode="none", nominal_speed_rpm=600)


@needs_gfd
@pytest.mark.parametrize("name", ["h30hz0", "b30hz0"])
def test_real_gearbox_mesh_line_at_order_32(name: str) -> None:
    rec = read_recording(f"csv:{GFD / f'{name}.csv.gz'}", fs_hz=12800)
    domain = ot.order_track(rec.samples, fs_hz=rec.fs_hz, samples_per_rev=SPR, mode="mesh",
                            mesh_order=32, nominal_speed_rpm=29.75 * 60)
    assert domain.revolutions > 190
    for row in range(4):
        y = domain.samples[row]
        spectrum = np.abs(np.fft.rfft(y, n=16 * y.size))
        orders = np.arange(spectrum.size) / (16 * domain.revolutions)
        band = (orders >= 20) & (orders <= 40)
        peak = orders[band][np.argmax(spectrum[band])]
        assert abs(peak - 32.0) <= 0.02, (row, peak)
    assert domain.speed_rpm.min() > 1750 and domain.speed_rpm.max() < 1820
