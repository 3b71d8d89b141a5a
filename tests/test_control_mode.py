"""The controller's mode selection and divergence arming (common/control/control_mode.py), on a
synthetic per-order plant E = D + G·C_applied, without a bus."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from meshguard.common.control import harmonic_control as hc
from meshguard.common.control.control_mode import ControlModePolicy, ControlModeState
from meshguard.common.control.path_probe import PathProbe

ORDERS = (16, 32)
G = np.array([0.08 * np.exp(-0.4j), 0.05 * np.exp(0.9j)])  # error per N
D = np.array([4.0 * np.exp(0.3j), 1.0 * np.exp(-1.0j)])  # disturbance, m/s²
FIXED = np.array([100.0 + 0j, 0.0])


def policy(**kw: object) -> ControlModePolicy:
    options: dict[str, object] = {
        "law": hc.HarmonicController(orders=ORDERS, step_size=0.5, delay_revs=1),
        "mode": "adaptive", "start_rev": 0, "fixed_command_n": FIXED,
        "force_limit_n": 1e4, "divergence_revs": 5}
    options.update(kw)
    return ControlModePolicy(**options)  # type: ignore[arg-type]


def run(p: ControlModePolicy, state: ControlModeState, revs: range, path: np.ndarray = G,
        disturbance: np.ndarray = D) -> tuple[ControlModeState, list[str], list[np.ndarray]]:
    """Close the loop: each revolution's error is D + G·(the command in force)."""
    modes, commands = [], []
    for rev in revs:
        e = disturbance + path * state.law.applied
        state, mode, command = p.update(state, rev=rev, error_coeffs=e,
                                        cost=float(np.sum(np.abs(e) ** 2)) / 2)
        modes.append(mode)
        commands.append(command)
    return state, modes, commands


def test_off_before_the_start_revolution_then_the_configured_mode() -> None:
    p = policy(start_rev=3)
    state, modes, commands = run(p, p.initial_state(G), range(6))
    assert modes == ["off"] * 3 + ["adaptive"] * 3
    assert all(not np.any(c) for c in commands[:3]) and np.any(commands[3])
    assert state.detector is not None


def test_fixed_and_off_modes_give_their_commands_and_never_adapt() -> None:
    for mode, expected in (("fixed", FIXED), ("off", np.zeros(2))):
        p = policy(mode=mode)
        start = p.initial_state(G)
        state, modes, commands = run(p, start, range(5))
        assert modes == [mode] * 5
        assert all(np.array_equal(c, expected) for c in commands)
        assert state.law is start.law and state.detector is None


def test_adaptive_mode_cancels_the_disturbance() -> None:
    p = policy()
    state, _, commands = run(p, p.initial_state(G), range(40))
    assert np.allclose(commands[-1], -D / G, rtol=1e-4)
    assert not state.diverged


def test_the_detector_is_armed_on_the_first_adaptive_revolution_with_twice_its_cost() -> None:
    """The cost floor is that of the loop without control: the one measured on the first
    adaptive revolution (rev 4 here), not on an earlier, ``off`` one."""
    p = policy(start_rev=4)
    state, _, _ = run(p, p.initial_state(G), range(4), disturbance=0.1 * D)
    assert state.detector is None
    state, _, _ = run(p, state, range(4, 5))
    assert state.detector is not None
    assert state.detector.cost_floor == pytest.approx(2 * np.sum(np.abs(D) ** 2) / 2)
    assert state.detector.rise_revs == 5
    floor = state.detector.cost_floor
    state, _, _ = run(p, state, range(5, 10))
    assert state.detector.cost_floor == floor  # armed once


def test_a_wrong_path_estimate_diverges_into_the_latched_safe_state() -> None:
    """Ĝ 180° off: the loop runs away; after ``divergence_revs`` rising revolutions above
    the floor it is safe (zero command, adaptation frozen), and stays so."""
    p = policy(divergence_revs=3)
    state, modes, commands = run(p, p.initial_state(-G), range(30))
    trip = modes.index("safe")
    assert 3 <= trip < 15 and state.diverged and state.watch.reason == "rising cost"
    assert state.detector is not None and state.detector.rise_revs == 3
    assert set(modes[trip:]) == {"safe"}
    assert all(not np.any(c) for c in commands[trip:])
    assert state.law.frozen
    assert p.mode_for(state, 10**6) == "safe"


def test_a_command_held_at_the_force_limit_diverges() -> None:
    """The command amplitude, Σ over orders of |C|, at or above force_limit_n for limit_revs
    revolutions (the cancelling command's |C| are 50 and 20 N: only their sum is beyond 60)."""
    p = policy(force_limit_n=60.0)
    state, _, _ = run(p, p.initial_state(G), range(40))
    assert state.diverged and state.watch.reason == "force limit"
    p = policy(force_limit_n=float(np.sum(np.abs(D / G))) * 1.01)
    state, _, _ = run(p, p.initial_state(G), range(40))
    assert not state.diverged and state.watch.limited_revs == 0


def test_a_converging_loop_with_ringing_does_not_trip() -> None:
    """A delayed, noisy loop: the cost wobbles, but below twice the uncontrolled cost."""
    p = policy(law=hc.HarmonicController(orders=ORDERS, step_size=1.0, delay_revs=2),
               divergence_revs=2)
    rng = np.random.default_rng(4)
    state = p.initial_state(G)
    for rev in range(200):
        e = D + G * state.law.applied + 0.05 * (rng.standard_normal(2)
                                                + 1j * rng.standard_normal(2))
        state, mode, _ = p.update(state, rev=rev, error_coeffs=e,
                                  cost=float(np.sum(np.abs(e) ** 2)) / 2)
        assert mode == "adaptive", rev


def test_the_watchdog_restarts_the_adaptation_once_per_trip_keeping_the_path() -> None:
    p = policy(law=hc.HarmonicController(orders=ORDERS, step_size=0.5, delay_revs=1,
                                         identify=True))
    state, _, _ = run(p, p.initial_state(G * 1.3), range(30))
    g_hat = state.law.g_hat
    assert np.any(state.law.command)
    state = p.on_watchdog(state, True)
    assert not np.any(state.law.command) and not np.any(state.law.applied)
    assert np.array_equal(state.law.g_hat, g_hat) and state.restarts == 1
    adapted, _, _ = run(p, state, range(30, 33))
    assert p.on_watchdog(adapted, True).law is adapted.law  # still the same trip
    assert p.on_watchdog(adapted, True).restarts == 1
    back = p.on_watchdog(p.on_watchdog(adapted, False), True)  # a new trip
    assert back.restarts == 2 and not np.any(back.law.command)


def test_the_watchdog_does_not_restart_a_diverged_loop() -> None:
    p = policy(divergence_revs=3)
    state, _, _ = run(p, p.initial_state(-G), range(30))
    after = p.on_watchdog(state, True)
    assert after.diverged and after.restarts == 0 and after.law.frozen
    assert after.watchdog


@pytest.mark.parametrize(("kw", "match"), [
    ({"mode": "cruise"}, "mode"), ({"fixed_command_n": np.zeros(3)}, "fixed_command_n"),
    ({"force_limit_n": -1.0}, "force_limit_n"), ({"cost_floor_ratio": float("nan")},
                                                 "cost_floor_ratio")])
def test_bad_parameters_are_refused(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        policy(**kw)


# ---------------------------------------------------------------------------------------------
# Interruptions: a new sensor stream (a restarted plant holds no drive), a conflict.


def run_plant(p: ControlModePolicy, state: ControlModeState, revs: range,
              in_force: dict[int, np.ndarray], *, conflict: range = range(0),
              path: np.ndarray = G) -> tuple[ControlModeState, list[str], list[np.ndarray]]:
    """Close the loop on what the plant really applies: the command computed after rev r is
    in force from r + 1 + delay (``in_force``, by revolution; none: zero drive)."""
    delay = p.law.delay_revs
    modes, errors = [], []
    for rev in revs:
        state = p.on_conflict(state, rev in conflict, rev)
        e = D + path * in_force.get(rev, np.zeros(2))
        state, mode, command = p.update(state, rev=rev, error_coeffs=e,
                                        cost=float(np.sum(np.abs(e) ** 2)) / 2)
        in_force[rev + 1 + delay] = command
        modes.append(mode)
        errors.append(e)
    return state, modes, errors


def converged_loop(p: ControlModePolicy) -> ControlModeState:
    state, _, _ = run_plant(p, p.initial_state(G), range(60), {})
    assert np.allclose(state.law.command, -D / G, rtol=1e-6)
    return state


def test_a_new_stream_gets_the_converged_command_without_adapting_on_the_zero_drive() -> None:
    """The restarted plant applies nothing before revolution 2 (1 + delay) of its stream,
    and rings in rev 2: the command is held through rev 2, then adapts; nothing diverges."""
    p = policy(start_rev=5)  # a baseline at the very start only
    state = p.hold(converged_loop(p), 0)
    command = state.law.command
    assert state.resume_rev == 3 and not state.diverged
    state, modes, errors = run_plant(p, state, range(0, 40), {})
    assert modes == ["adaptive"] * 40  # not off again before start_rev of the new stream
    assert np.allclose(errors[2], 0, atol=1e-6) and np.allclose(errors[-1], 0, atol=1e-9)
    assert not state.diverged and state.watch.rising_revs == 0
    assert np.allclose(state.law.command, command)


def test_without_the_hold_the_zero_drive_revolutions_wind_the_loop_up() -> None:
    """The plausible bug: adapting on revolutions the drive never reached."""
    p = policy()
    _, _, errors = run_plant(p, converged_loop(p), range(0, 10), {})
    assert np.abs(errors[4]).max() > 0.1 * np.abs(D).max()  # the excursion the hold avoids


def test_the_hold_restarts_a_probe_and_leaves_a_diverged_loop_safe() -> None:
    p = policy(divergence_revs=3)
    diverged, _, _ = run(p, p.initial_state(-G), range(30))
    assert diverged.diverged and p.hold(diverged, 0) is diverged


def test_a_conflict_zeroes_the_command_and_resumes_where_it_was() -> None:
    p = policy()
    state = converged_loop(p)
    command = state.law.command
    in_force = {60: command, 61: command}
    state, modes, errors = run_plant(p, state, range(60, 100), in_force,
                                     conflict=range(65, 75))
    assert modes[5:15] == ["safe"] * 10 and all(not np.any(in_force[r]) for r in range(67, 77))
    assert modes[15:] == ["adaptive"] * 25
    assert state.conflict is False and not state.diverged
    assert np.allclose(state.law.command, command, rtol=1e-9)
    assert np.allclose(errors[-1], 0, atol=1e-9)  # 77 on: the command again, no wind-up


# ---------------------------------------------------------------------------------------------
# Recovery from divergence: leaving safe once the cause is gone, with back-off, then latching.


def test_the_safe_state_is_left_once_the_demand_fits_the_actuators_again() -> None:
    """A load beyond the actuators (the cancelling command needs more than the limit) trips
    the force-limit detector; while it lasts no revolution is clean; once it is gone,
    recover_revs clean revolutions later the loop adapts again and converges."""
    limit = float(np.sum(np.abs(D / G))) * 1.5  # twice D needs 1.33 times it, D 0.67
    p = policy(force_limit_n=limit, recover_revs=10)
    state, modes, _ = run(p, p.initial_state(G), range(60), disturbance=2 * D)
    assert state.diverged and state.watch.reason == "force limit" and modes[-1] == "safe"
    assert state.clean_revs == 0 and state.recoveries == 0  # the cause is still there
    state, modes, commands = run(p, state, range(60, 120))  # the load is back to normal
    back = modes.index("adaptive")  # the 10th clean revolution (60–69) is adapted on
    assert back == 9 and state.recoveries == 1 and not state.diverged
    assert set(modes[:back]) == {"safe"} and set(modes[back:]) == {"adaptive"}
    assert np.allclose(commands[-1], -D / G, rtol=1e-4)


def test_a_loop_that_diverges_again_waits_twice_as_long_and_latches_at_last() -> None:
    """Ĝ 180° off (a wrong path, no probe to measure it): every recovery diverges again; the
    clean revolutions asked for double, and after max_recoveries the safe state latches."""
    p = policy(divergence_revs=3, recover_revs=5, max_recoveries=2)
    state, modes, _ = run(p, p.initial_state(-G), range(200))
    runs = [len(list(g)) for k, g in itertools.groupby(modes) if k == "safe"]
    assert len(runs) == 3 and state.recoveries == 2 and state.diverged
    assert runs[0] >= 5 and runs[1] >= 10 and modes[-1] == "safe"  # 5, then 10, then never
    assert p.clean_revs_needed(state) is None


def test_recover_revs_0_latches_as_before() -> None:
    p = policy(divergence_revs=3)
    state, modes, _ = run(p, p.initial_state(-G), range(200))
    assert modes[-1] == "safe" and state.recoveries == 0 and p.clean_revs_needed(state) is None


def test_with_a_probe_the_path_is_measured_again_on_leaving_safe() -> None:
    """The gear's path turned (its phase by 180°, say a sensor remounted) and the law does not
    track it (no recursive identification): the loop diverges; on leaving safe the probe
    measures the path again and the loop converges on it."""
    probe = PathProbe(len(ORDERS), amplitude_n=5.0, hold_revs=2)
    p = policy(divergence_revs=3, recover_revs=5, probe=probe)
    in_force: dict[int, np.ndarray] = {}
    state, _, _ = run_plant(p, p.initial_state(np.ones(2)), range(80), in_force)
    assert state.identified and not state.diverged
    state, modes, _ = run_plant(p, state, range(80, 300), in_force, path=-G)
    assert state.recoveries >= 1 and "identify" in modes[modes.index("safe"):]
    assert not state.diverged and modes[-1] == "adaptive"
    assert np.allclose(state.law.g_hat, -G, rtol=0.05)
