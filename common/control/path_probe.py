r"""Identify an unknown secondary path before controlling: a probe command, then least squares.

With the report's three tangential sensors the controller knows its secondary path from the
gear model (:func:`meshguard.common.control.harmonic_control.model_secondary_path`). With any other
error channel (a housing accelerometer, one sensor on the gear) it does not: the path from the
actuator command to that channel goes through the housing, the bearings and the sensor, and
no model of them is given. So the controller first *measures* it, per controlled order n,
from the steady-state response ``E_n = G_n C_n + D_n`` (report §4, eq. 4.2 and 4.4
conventions: complex coefficients, C in N, E in the channel's unit):

* **Probe.** The command steps through ``phases`` values ``C_n = A e^{j2πk/phases}``
  (k = 0 … phases − 1), every order at once (the orders are orthogonal over a revolution),
  each held for ``hold_revs`` *applied* revolutions; the schedule is a pure function of the
  revolution number a command applies to, so it needs no record of what was sent.
* **Measurement.** A revolution counts when its command is not the first of its hold (the
  response to the step has settled for a revolution; the plant's ringing at its natural
  frequency decays within one). Its applied command is known from the schedule.
* **Estimate.** Per order, the least-squares slope of E on C with an intercept,
  ``Ĝ_n = Σ (E − Ē)(C − C̄)* / Σ |C − C̄|²`` — the disturbance ``D_n`` drops out with the mean,
  noise averages over ``cycles · phases · (hold_revs − 1)`` revolutions. With equal phase
  steps ``C̄ = 0`` and the estimate is the phase-weighted average of the responses. It is
  refused unless every order's slope stands ``MIN_T`` standard errors clear of zero (the
  standard error from the residuals, n − 2 degrees of freedom): a channel that does not
  respond to the actuators (a replay, a dead actuator, a sensor that cannot see them) gives
  no estimate, never a tiny one the adaptive law would divide by.

After the probe the adaptive law starts from ``Ĝ`` with its own recursive identification on
(:class:`meshguard.common.control.harmonic_control.HarmonicController` ``identify=True``), which
tracks what the probe got slightly wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from meshguard.common.arrays import ComplexArray

MIN_T = 5.0  # |Ĝ| / its standard error below which the estimate is refused


@dataclass(frozen=True)
class ProbeState:
    """What the probe has measured: the applied commands and errors of settled revolutions."""

    start_rev: int
    """The first revolution the probe's commands apply to."""
    commands: tuple[ComplexArray, ...] = ()
    errors: tuple[ComplexArray, ...] = ()


@dataclass(frozen=True)
class PathProbe:
    """The probe schedule and the least-squares estimate of the secondary path.

    Parameters
    ----------
    orders : int
        Number of controlled orders (the length of every command and error vector).
    amplitude_n : float
        Probe amplitude A per order, N (well inside the actuators' limit, well above what
        the error's noise would hide).
    hold_revs : int
        Applied revolutions each probe value is held (≥ 2: the first is the step's).
    phases : int
        Probe values per cycle, equally spaced in phase (≥ 3: a complex slope and an
        intercept need three).
    cycles : int
        Cycles of the schedule before the estimate.
    """

    orders: int
    amplitude_n: float = 50.0
    hold_revs: int = 2
    phases: int = 4
    cycles: int = 2

    def __post_init__(self) -> None:
        if self.orders < 1:
            raise ValueError(f"Parameter orders={self.orders!r} is not >= 1!")
        if not self.amplitude_n > 0:
            raise ValueError(f"Parameter amplitude_n={self.amplitude_n!r} is not > 0!")
        if self.hold_revs < 2 or self.phases < 3 or self.cycles < 1:
            raise ValueError(f"Parameters hold_revs={self.hold_revs!r} (>= 2), phases="
                             f"{self.phases!r} (>= 3), cycles={self.cycles!r} (>= 1)!")

    @property
    def length_revs(self) -> int:
        """Applied revolutions of the whole schedule."""
        return self.cycles * self.phases * self.hold_revs

    def start(self, first_rev: int) -> ProbeState:
        """A probe whose first command applies to revolution ``first_rev``."""
        return ProbeState(start_rev=first_rev)

    def command_for(self, state: ProbeState, rev: int) -> ComplexArray:
        """The probe command (N, per order) applied during revolution ``rev`` (zero outside
        the schedule)."""
        step = rev - state.start_rev
        if not 0 <= step < self.length_revs:
            return np.zeros(self.orders, dtype=np.complex128)
        k = (step // self.hold_revs) % self.phases
        value = self.amplitude_n * np.exp(2j * np.pi * k / self.phases)
        return np.full(self.orders, value, dtype=np.complex128)

    def observe(self, state: ProbeState, rev: int, error_coeffs: ArrayLike) -> ProbeState:
        """Record revolution ``rev``'s error coefficients if its command had settled."""
        step = rev - state.start_rev
        if not 0 <= step < self.length_revs or step % self.hold_revs == 0:
            return state
        e = np.asarray(error_coeffs, dtype=np.complex128)
        if e.shape != (self.orders,) or not np.all(np.isfinite(e)):
            return state
        return ProbeState(state.start_rev, (*state.commands, self.command_for(state, rev)),
                          (*state.errors, e))

    def finished(self, state: ProbeState, rev: int) -> bool:
        """Whether revolution ``rev`` is past the schedule."""
        return rev - state.start_rev >= self.length_revs

    def estimate(self, state: ProbeState) -> ComplexArray | None:
        """``Ĝ`` per order (error unit per N), or None when the settled revolutions do not
        span at least three probe values (lost revolutions) or the slope of some order is
        not ``MIN_T`` standard errors clear of zero."""
        if len({complex(c[0]) for c in state.commands}) < 3:
            return None
        c = np.stack(state.commands)
        e = np.stack(state.errors)
        dc, de = c - c.mean(axis=0), e - e.mean(axis=0)
        sxx = np.sum(np.abs(dc) ** 2, axis=0)
        g: ComplexArray = np.sum(de * np.conj(dc), axis=0) / sxx
        residual_var = np.sum(np.abs(de - g * dc) ** 2, axis=0) / (len(c) - 2)
        clear = np.abs(g) ** 2 * sxx > MIN_T**2 * residual_var
        if not np.all(np.isfinite(g) & (g != 0) & clear):
            return None
        return g
