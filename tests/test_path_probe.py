"""common/control/path_probe.py and the ``identify`` stage of common/control/control_mode.py: a
secondary path no model gives, measured from the response to the probe, then controlled."""

from __future__ import annotations

import numpy as np
import pytest

from meshguard.common.control import harmonic_control as hc
from meshguard.common.control.control_mode import ControlModePolicy
from meshguard.common.control.path_probe import PathProbe

G = np.array([0.02 * np.exp(2.3j), 0.005 * np.exp(-1.1j)])  # error unit per N, two orders
D = np.array([3.0 - 1.0j, -0.4 + 0.9j])  # the disturbance's coefficients


def response(command: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """E = G C + D (+ complex noise of rms ``noise``), the steady state of eq. 4.2."""
    return G * command + D + noise * (rng.standard_normal(2) + 1j * rng.standard_normal(2))


def test_the_schedule_steps_through_equal_phases_and_holds_each() -> None:
    probe = PathProbe(orders=2, amplitude_n=10.0, hold_revs=3, phases=4, cycles=1)
    state = probe.start(5)
    got = [probe.command_for(state, rev)[0] for rev in range(3, 19)]
    want = [0, 0, 10, 10, 10, 10j, 10j, 10j, -10, -10, -10, -10j, -10j, -10j, 0, 0]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert probe.length_revs == 12 and not probe.finished(state, 16)
    assert probe.finished(state, 17)


def test_the_estimate_is_the_least_squares_slope_whatever_the_disturbance() -> None:
    """Noise-free: exact. With noise: within the standard error σ/(A √n)."""
    rng = np.random.default_rng(7)
    for noise, tol in ((0.0, 1e-12), (0.05, 4 * 0.05 / (50.0 * np.sqrt(12)))):
        probe = PathProbe(orders=2, amplitude_n=50.0, hold_revs=4, phases=4, cycles=1)
        state = probe.start(0)
        for rev in range(probe.length_revs):
            state = probe.observe(state, rev, response(probe.command_for(state, rev), rng,
                                                        noise))
        assert len(state.errors) == 12  # the first revolution of each hold is skipped
        g = probe.estimate(state)
        assert g is not None
        np.testing.assert_allclose(g, G, atol=tol)


def test_too_few_probe_values_or_nan_give_no_estimate() -> None:
    probe = PathProbe(orders=2, hold_revs=2, phases=4, cycles=1)
    state = probe.start(0)
    for rev in range(4):  # only the first two probe values' settled revolutions
        state = probe.observe(state, rev, response(probe.command_for(state, rev),
                                                   np.random.default_rng(0), 0.0))
    state = probe.observe(state, 5, np.array([np.nan, 1.0]))  # a NaN error is not recorded
    assert len(state.errors) == 2 and probe.estimate(state) is None


def test_a_channel_that_does_not_respond_gives_no_estimate() -> None:
    """E = D + noise whatever the command (a replay, a dead actuator): refused, not a tiny
    Ĝ the adaptive law would divide by; the same noise with the real G passes."""
    probe = PathProbe(orders=2, amplitude_n=50.0, hold_revs=2, phases=4, cycles=2)
    for path, accepted in ((np.zeros(2), False), (G, True)):
        rng = np.random.default_rng(11)
        state = probe.start(0)
        for rev in range(probe.length_revs):
            e = path * probe.command_for(state, rev) + D + 0.05 * rng.standard_normal(2)
            state = probe.observe(state, rev, e)
        assert (probe.estimate(state) is not None) == accepted


@pytest.mark.parametrize("bad", [{"hold_revs": 1}, {"phases": 2}, {"amplitude_n": 0.0},
                                 {"cycles": 0}])
def test_bad_parameters_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError, match="Parameter"):
        PathProbe(orders=1, **bad)


def loop(policy: ControlModePolicy, revs: int, noise: float = 0.0):
    """The policy against E = G C_applied + D, commands applied 1 + delay_revs later."""
    rng = np.random.default_rng(3)
    state = policy.initial_state(np.ones(2))
    delay = policy.law.delay_revs
    issued = {r: np.zeros(2, complex) for r in range(delay + 1)}
    modes, amplitude = [], []
    for rev in range(revs):
        e = response(issued[rev], rng, noise)
        amplitude.append(np.abs(e))
        state, mode, command = policy.update(state, rev=rev, error_coeffs=e,
                                             cost=float(np.sum(np.abs(e) ** 2)))
        issued[rev + 1 + delay] = command
        modes.append(mode)
    return state, modes, np.array(amplitude)


def test_an_unknown_path_is_identified_then_the_error_cancelled() -> None:
    """A path estimate of ones (wrong by 40 dB and every phase): the probe measures G, the
    adaptive law then cancels the disturbance (−60 dB within 30 revolutions)."""
    law = hc.HarmonicController(orders=(16, 32), step_size=0.5, delay_revs=1, identify=True)
    probe = PathProbe(orders=2, amplitude_n=50.0, hold_revs=2, phases=4, cycles=2)
    policy = ControlModePolicy(law=law, mode="adaptive", start_rev=2,
                               fixed_command_n=np.zeros(2), force_limit_n=1e4, probe=probe)
    state, modes, amplitude = loop(policy, 60, noise=1e-4)
    assert modes[:2] == ["off", "off"] and set(modes[2:18]) == {"identify"}
    first_adaptive = modes.index("adaptive")
    assert state.identified and first_adaptive <= 2 + probe.length_revs + 2
    np.testing.assert_allclose(state.law.g_hat, G, rtol=1e-2)
    assert np.all(amplitude[-1] < 1e-3 * np.abs(D))
    assert not state.diverged


def test_without_a_probe_a_wrong_path_estimate_is_trusted() -> None:
    """The contrast: the same loop with the ones estimate and no probe does not converge
    (the phase of Ĝ is off by more than 90° at one order)."""
    law = hc.HarmonicController(orders=(16, 32), step_size=0.5, delay_revs=1)
    policy = ControlModePolicy(law=law, mode="adaptive", start_rev=2,
                               fixed_command_n=np.zeros(2), force_limit_n=1e4)
    state, modes, amplitude = loop(policy, 60)
    assert "identify" not in modes
    assert state.diverged or np.any(amplitude[-1] > 0.1 * np.abs(D))


def test_the_watchdog_starts_a_probe_under_way_over() -> None:
    law = hc.HarmonicController(orders=(16, 32), delay_revs=1, identify=True)
    policy = ControlModePolicy(law=law, mode="adaptive", start_rev=0,
                               fixed_command_n=np.zeros(2), force_limit_n=1e4,
                               probe=PathProbe(orders=2))
    state, _, _ = loop(policy, 5)
    assert state.probe is not None
    state = policy.on_watchdog(state, True)
    assert state.probe is None and not state.identified and state.restarts == 1
