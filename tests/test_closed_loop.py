"""End to end: plant, allocator and controller as processes over a real router (lockstep)."""

from __future__ import annotations

import math
import signal
from pathlib import Path

import numpy as np
import pytest
import zenoh

from meshguard.common.config import Config
from meshguard.common.wire import keys
from meshguard.common.wire.messages import AllocatorState, ControlCommand, SampleBlock
from tests.closed_loop import Recorder, start_loop, wait_for
from tests.conftest import SessionAs, Spawn

ALPHA_F = 0.2 * 500.0
START = 10


def db(before: float, after: float) -> float:
    return 20 * math.log10(before / after)


@pytest.fixture
def recorder(client: zenoh.Session) -> Recorder:
    return Recorder(client)


def test_healthy_adaptive_converges_to_alpha_f(router: str, spawn: Spawn, tmp_path: Path,
                                               recorder: Recorder) -> None:
    """Orders 16/32/48 fall by ≥ 40/30/30 dB within 10 revolutions of switching on, and the
    converged order-16 force is α F (eq. 2.22) within 1 %."""
    revs = 40
    start_loop(spawn, router, tmp_path, revs=revs,
               config={"controller": {"control_start_rev": START}})
    rec = wait_for(lambda r: revs - 1 in r.controller, 90, recorder)
    base = {o: rec.amplitude(START - 1, o) for o in (16, 32, 48)}
    after = {o: rec.amplitude(START + 10, o) for o in (16, 32, 48)}
    attenuation = {o: db(base[o], after[o]) for o in base}
    converged = next(r for r in range(START, revs) if db(base[16], rec.amplitude(r, 16)) >= 40)
    print(f"healthy, adaptive from rev {START}: attenuation 10 revolutions later "
          f"{ {o: round(a, 1) for o, a in attenuation.items()} } dB; order 16 past 40 dB at "
          f"rev {converged}; order-16 force {rec.force_amplitude(revs - 1, 16):.3f} N")
    assert attenuation[16] >= 40, attenuation
    assert attenuation[32] >= 30 and attenuation[48] >= 30, attenuation
    assert rec.force_amplitude(revs - 1, 16) == pytest.approx(ALPHA_F, rel=0.01)
    assert all(s.mode == "off" for r, s in rec.controller.items() if r < START)
    assert rec.controller[revs - 1].late == 0 and rec.controller[revs - 1].gaps == 0


def test_two_harmonic_commands_identify_both_indices(router: str, spawn: Spawn,
                                                     tmp_path: Path, recorder: Recorder) -> None:
    """Fig. 6.4c: the converged command carries α1 F at order 16 and α2 F at order 32."""
    revs = 40
    start_loop(spawn, router, tmp_path, revs=revs,
               config={"plant": {"scenario": "two-harmonic"}, "controller": {}})
    rec = wait_for(lambda r: revs - 1 in r.controller, 90, recorder)
    assert rec.force_amplitude(revs - 1, 16) == pytest.approx(0.2 * 500, rel=0.01)
    assert rec.force_amplitude(revs - 1, 32) == pytest.approx(0.05 * 500, rel=0.01)
    assert rec.force_amplitude(revs - 1, 48) < 0.01 * 0.05 * 500


def test_cracked_mesh_harmonics_fall_defect_remains(router: str, spawn: Spawn, tmp_path: Path,
                                                    recorder: Recorder) -> None:
    """Fig. 6.2f: control removes the mesh harmonics, not the defect's vibration."""
    revs = 40
    start_loop(spawn, router, tmp_path, revs=revs,
               config={"plant": {"scenario": "cracked"},
                       "controller": {"control_start_rev": START}})
    rec = wait_for(lambda r: revs - 1 in r.controller, 90, recorder)
    before, after = rec.controller[START - 1], rec.controller[revs - 1]
    for order in (16, 32, 48):
        assert rec.amplitude(revs - 1, order) < 0.05 * rec.amplitude(START - 1, order)
    mesh_power = sum(rec.amplitude(START - 1, o) ** 2 / 2 for o in (16, 32, 48))
    # what remains is the defect: most of the cost, and far above the mesh harmonics' residue
    residual_rms = math.sqrt(after.cost)
    print(f"cracked: residual rms {residual_rms:.3g} m/s² = "
          f"{residual_rms / math.sqrt(mesh_power):.2f} × the uncontrolled mesh vibration rms")
    assert after.cost > 0.5 * before.cost - mesh_power


@pytest.mark.parametrize(("phase_deg", "identify", "step", "converges"), [
    (60.0, False, 0.3, True), (150.0, True, 0.8, True), (150.0, False, 0.8, False)])
def test_secondary_path_phase_error(router: str, spawn: Spawn, tmp_path: Path,
                                    recorder: Recorder, phase_deg: float, identify: bool,
                                    step: float, converges: bool) -> None:
    """60° converges without identification (slowly: a smaller step suits a wrong path);
    150° needs identification — without, divergence is detected and the controller falls
    back to a zero command."""
    revs = 80
    start_loop(spawn, router, tmp_path, revs=revs,
               config={"controller": {"path_phase_error_deg": phase_deg,
                                      "identify": identify, "step_size": step}})
    rec = wait_for(lambda r: revs - 1 in r.controller, 120, recorder)
    last = rec.controller[revs - 1]
    attenuation = db(rec.amplitude(1, 16), rec.amplitude(revs - 1, 16))
    print(f"phase error {phase_deg}°, identify {identify}, μ {step}: order 16 "
          f"{attenuation:.1f} dB after {revs - 1} revolutions, diverged {last.diverged}")
    if converges:
        assert attenuation >= (20 if not identify else 40)
        assert not last.diverged
    else:
        assert last.diverged and last.mode == "safe"
        assert rec.force_amplitude(revs - 1, 16) == 0.0
        first = min(r for r, s in rec.controller.items() if s.diverged)
        # the safe command reaches the drive two revolutions later: zero force from then on
        assert np.abs(rec.drives[first + 3].forces).max() == 0.0


def test_sensor_noise_attenuation(router: str, spawn: Spawn, tmp_path: Path,
                                  recorder: Recorder) -> None:
    """1 % sensor noise (of the uncontrolled vibration rms): the loop still attenuates."""
    revs = 40
    noise = 0.01 * 6.94  # 1 % of the uncontrolled sensor rms (gravity included), m/s²
    start_loop(spawn, router, tmp_path, revs=revs,
               config={"sensors": {"noise_rms_m_per_s2": noise},
                       "controller": {"control_start_rev": START}})
    rec = wait_for(lambda r: revs - 1 in r.controller, 90, recorder)
    att = {o: db(rec.amplitude(START - 1, o), np.mean([rec.amplitude(r, o)
                                                       for r in range(revs - 10, revs)]))
           for o in (16, 32, 48)}
    print(f"attenuation with 1 % sensor noise: {att}")
    assert att[16] >= 30 and att[32] >= 20


def test_killing_the_controller_trips_the_watchdog(router: str, spawn: Spawn, tmp_path: Path,
                                                   recorder: Recorder) -> None:
    """Kill the controller mid-run: the drive is zero within watchdog + 1 revolutions, the
    plant keeps running."""
    path = tmp_path / "loop.toml"
    path.write_text("[plant]\nlockstep_timeout_s = 0.2\n")
    common = ("--router", router, "--config", str(path))
    spawn("run", "allocator", *common)
    ctl = spawn("run", "controller", *common)
    spawn("run", "plant", *common, "--lockstep", "--speed", "0")
    rec = wait_for(lambda r: 20 in r.controller, 60, recorder)
    ctl.send_signal(signal.SIGKILL)
    ctl.wait(timeout=10)
    kill_rev = max(rec.controller)
    rec = wait_for(lambda r: r.blocks > (kill_rev + 16) * 8, 60, recorder)
    # the last drive that realised a command addresses the last commanded revolution
    last_command_rev = max(r for r, d in rec.drives.items() if d.command_seq >= 0)
    assert last_command_rev >= kill_rev
    watchdog = Config().allocator.watchdog_revs
    zero_from = min(r for r, d in rec.drives.items() if r > last_command_rev
                    and np.abs(d.forces).max() == 0.0)
    assert zero_from <= last_command_rev + watchdog + 2  # ramp over +4, zero from +5
    print(f"controller killed after rev {kill_rev}: last command for rev {last_command_rev}, "
          f"drive ramped over rev {zero_from - 1} and zero from rev {zero_from}")
    ramp = rec.drives[zero_from - 1]
    assert ramp.watchdog and np.allclose(ramp.forces[:, -1], 0.0, atol=1e-9)
    assert all(rec.drives[r].watchdog for r in rec.drives if r >= zero_from)


def test_bad_input_never_moves_the_drive(router: str, spawn: Spawn, tmp_path: Path,
                                         session_as: SessionAs, recorder: Recorder) -> None:
    """Malformed, wrong-version, non-finite and out-of-range messages on control/command and
    sensor/accel are rejected and counted; the drive stays what the controller commands."""
    path = tmp_path / "loop.toml"
    path.write_text("[controller]\nmode = \"off\"\n")
    common = ("--router", router, "--config", str(path))
    spawn("run", "allocator", *common)
    spawn("run", "controller", *common)
    # from the identities that may publish there: the router drops anyone else's puts
    cmd_pub = session_as("controller").declare_publisher(keys.topic("rig1", keys.CONTROL_COMMAND))
    accel_pub = session_as("sensor").declare_publisher(keys.topic("rig1", keys.SENSOR_ACCEL))
    spawn("run", "plant", *common, "--lockstep", "--speed", "0", "--revs", "30")
    wait_for(lambda r: 3 in r.controller, 60, recorder)
    # seq 0 reads as a publisher restart, so these cannot lock the real controller out
    good = ControlCommand(rig="rig1", seq=0, apply_from_rev=10**6, orders=(16,),
                          w_n=np.array([900.0]), v_n=np.array([0.0]), mode="adaptive")
    raw = good.encode()
    bad = [b"\x93garbage", raw.replace(b"\xa1v\x02", b"\xa1v\x01"),
           raw.replace(np.array([900.0]).tobytes(), np.array([np.nan]).tobytes()),
           raw.replace(np.array([900.0]).tobytes(), np.array([1e9]).tobytes()),
           ControlCommand(rig="rig1", seq=0, apply_from_rev=10**6, orders=(300,),
                          w_n=np.array([900.0]), v_n=np.array([0.0]), mode="adaptive").encode()]
    block = SampleBlock(rig="rig1", seq=10**6, first_index=0, fs_hz=5120.0,
                        samples_per_rev=512, angle_rad=0.0, samples=np.full((3, 64), 1e3))
    bad_blocks = [b"\xc1", block.encode().replace(np.full(1, 1e3).tobytes(),
                                                  np.full(1, np.inf).tobytes()),
                  block.encode().replace(b"\xa1v\x02", b"\xa1v\x09")]
    for payload in bad:
        cmd_pub.put(payload)
    for payload in bad_blocks:
        accel_pub.put(payload)
    rec = wait_for(lambda r: 29 in r.controller, 60, recorder)
    assert all(np.abs(d.forces).max() == 0.0 for d in rec.drives.values())
    assert rec.controller[29].rejected >= len(bad_blocks)
    # each bad command counted once: four fail to parse; the Nyquist one parses (its seq 0
    # reads as a publisher restart, so it is not stale) and the allocator rejects its orders
    assert (rec.allocator[-1].rejected, rec.allocator[-1].stale) == (len(bad), 0)


def test_controller_restarts_from_zero_after_the_allocators_watchdog(
        router: str, spawn: Spawn, tmp_path: Path, session_as: SessionAs,
        recorder: Recorder) -> None:
    """When the allocator says its watchdog zeroed the drive, the controller does not wind
    up against the missing force: it restarts from zero and converges again."""
    revs = 80
    start_loop(spawn, router, tmp_path, revs=revs, config={"plant": {"lockstep_timeout_s": 5.0}})
    wait_for(lambda r: 30 in r.controller, 60, recorder)
    assert abs(recorder.record.force_amplitude(30, 16) - ALPHA_F) < 0.01 * ALPHA_F
    pub = session_as("allocator").declare_publisher(keys.topic("rig1", keys.CONTROL_STATE))
    pub.put(AllocatorState(rig="rig1", seq=0, rev=31, peak_force_n=0.0, max_residual=0.0,
                           clipped=False, watchdog=True, rejected=0, stale=0).encode())
    rec = wait_for(lambda r: revs - 1 in r.controller, 90, recorder)
    restarted = [r for r in range(31, revs) if rec.force_amplitude(r, 16) < 0.5 * ALPHA_F]
    assert restarted, "the command never went back towards zero"
    assert rec.force_amplitude(revs - 1, 16) == pytest.approx(ALPHA_F, rel=0.01)


def test_one_sensor_no_fusion_the_path_is_probed_then_the_error_cancelled(
        router: str, spawn: Spawn, tmp_path: Path, recorder: Recorder) -> None:
    """A bench with one accelerometer (``plant.sensors = [0]``): no three sensors to fuse,
    so the controller cancels the configured channel ``accel0``, whose secondary path it
    measures first (``identify``: 2 cycles × 4 probe values × 2 revolutions) and then
    tracks. Order 16 of that channel falls by ≥ 30 dB within 20 revolutions of adapting,
    and the converged order-16 force is α F again (eq. 2.22: one sensor sees the same mesh)."""
    revs = 60
    start_loop(spawn, router, tmp_path, revs=revs,
               config={"plant": {"sensors": [0]}, "controller": {
                   "control_start_rev": START, "error_channel": "accel0"}})
    rec = wait_for(lambda r: revs - 1 in r.controller, 120, recorder)
    modes = [rec.controller[r].mode for r in range(revs)]
    probe_end = START + 16
    assert set(modes[:START]) == {"off"} and set(modes[START:probe_end]) == {"identify"}
    first = modes.index("adaptive")
    base, after = rec.amplitude(START - 1, 16), rec.amplitude(first + 20, 16)
    print(f"one sensor, error channel accel0: adaptive from rev {first}, order 16 "
          f"{db(base, after):.1f} dB down 20 revolutions later; order-16 force "
          f"{rec.force_amplitude(revs - 1, 16):.3f} N")
    assert db(base, after) >= 30
    assert rec.force_amplitude(revs - 1, 16) == pytest.approx(ALPHA_F, rel=0.05)
    assert not rec.controller[revs - 1].diverged


def test_one_sensor_and_no_error_channel_gets_zero_commands(
        router: str, spawn: Spawn, tmp_path: Path, recorder: Recorder,
        client: zenoh.Session) -> None:
    """Nothing to cancel (no fusion, no ``controller.error_channel``): every drive is zero,
    and the loop keeps running (commands keep coming: no watchdog)."""
    revs = 20
    start_loop(spawn, router, tmp_path, revs=revs, config={"plant": {"sensors": [0]}})
    rec = wait_for(lambda r: revs - 1 in r.drives, 90, recorder)
    assert not rec.controller  # no error signal: no controller state either
    assert all(np.all(d.forces == 0) and not d.watchdog for d in rec.drives.values())
