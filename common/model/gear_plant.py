"""The simulated gear: mesh model (eq. 2.10), three actuators in, three accelerometers out.

:class:`GearPlant` advances the model one sample block at a time. It is the only physics the
plant service and ``meshguard sim`` run, so both produce the same samples for the same
configuration and seed.

Forces on the gear. The secondary force ``ΔF`` of eq. 2.10 comes from the three tangential
actuators: the plant turns the actuator forces it is given back into the equivalent force along
the line of action through the geometry of eqs 3.1–3.3
(:func:`meshguard.common.model.actuators.equivalent_secondary_force`). Between samples the force
is the band-limited (trigonometric) interpolant of the revolution's samples — an actuator behind an
ideal reconstruction filter. (A zero-order hold would put most of its error into the plant's
high-frequency gain, which sampling folds back onto the mesh orders: the controller would
then converge to a force that cancels the samples, not the vibration.)

With ``ideal_control`` the model instead applies the secondary force of eq. 2.22 in closed
form: the mesh-harmonic part of ``F·(k(θ)/k̄ − 1)``, which for ``k0(1 + α cos Nθ)`` is
exactly ``α F cos Nθ``.

Gear-centre motion. The centre (mass ``gear_mass_kg``, soft bearings neglected) feels the mesh
force fluctuation along the line of action ``u = (sin φ, cos φ)`` plus the actuators' net
force. From eq. 2.10, ``k x + c x' − F = ΔF − m x''``, so its acceleration is
``a_c = [(ΔF − m x'')·u + F_act,xy] / m_gear``; correctly allocated actuators give
``F_act,xy = −ΔF·u`` and ``a_c = −(m/m_gear)·x''·u``, while an allocation error shows up as
extra centre vibration (and, through the torque row, as torsional vibration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.model import actuators, sensors
from meshguard.common.model.rk4 import (
    BlockOperator,
    MeshParameters,
    RevolutionMaps,
    bandlimited_nodes,
    node_fractions,
)
from meshguard.common.model.stiffness import Stiffness, mesh_harmonic_part


@dataclass(frozen=True)
class PlantBlock:
    """One block of B consecutive samples (SI units)."""

    start_index: int  # index of the first sample since the plant started
    theta: FloatArray  # (B,) shaft angle, rad
    x: FloatArray  # (B,) relative mesh displacement, m
    accel: FloatArray  # (B,) relative mesh acceleration x'', m/s²
    stiffness: FloatArray  # (B,) k(θ), N/m
    secondary_force: FloatArray  # (B,) ΔF actually applied, N
    torsional: FloatArray  # (B,) tangential acceleration at the sensor radius, m/s²
    centre: FloatArray  # (2, B) gear-centre acceleration (x, y), m/s²
    sensors: FloatArray  # (3, B) accelerometer readings incl. gravity and noise, m/s²


def ideal_secondary_force(k: Stiffness, *, teeth: int, samples_per_rev: int, load_n: float
                          ) -> Stiffness:
    """The eq. 2.22 force (N) for stiffness ``k``: ``F/k̄ ·`` (mesh-harmonic part of
    ``k − k̄``), from ``samples_per_rev`` samples of one revolution of k."""
    k_mean, a, b = mesh_harmonic_part(k, teeth, samples_per_rev)
    orders = teeth * np.arange(1, a.size + 1)
    scale = load_n / k_mean

    def force(theta: FloatArray) -> FloatArray:
        phase = np.multiply.outer(theta, orders)
        return scale * (np.cos(phase) @ a + np.sin(phase) @ b)

    return force


class _Dynamics:
    """Everything periodic in the revolution for one stiffness function: the RK4 maps, one
    block operator per block phase, k(θ) and the ideal secondary force over a revolution."""

    def __init__(self, k: Stiffness, params: MeshParameters, *, block_samples: int,
                 teeth: int, ideal: bool) -> None:
        self.maps = RevolutionMaps.build(params, k)
        spr = params.samples_per_rev
        self.k = k(params.sample_angles(0, spr))
        nodes = None
        self.ideal_force = np.zeros(spr)
        if ideal:
            frac = node_fractions(params.substeps)
            theta_nodes = params.sample_angles(0, spr)[:, None] + (
                2 * np.pi * frac[None, :] / spr)
            nodes = ideal_secondary_force(k, teeth=teeth, samples_per_rev=spr,
                                          load_n=params.load_n)(theta_nodes)
            self.ideal_force = nodes[:, 0]
        self.offsets = self.maps.offsets(params.load_n, nodes)
        self.ops = [BlockOperator.build(self.maps, start, block_samples)
                    for start in range(0, spr, block_samples)]


class GearPlant:
    """The mesh model with actuators and sensors, stepped in blocks of ``block_samples``.

    Parameters (keyword-only, SI units)
    ----------
    stiffness : callable
        k(θ) (N/m) of the shaft angle (rad), periodic in one revolution
        (:mod:`meshguard.common.model.stiffness`), from ``fault_onset_rev`` on.
    healthy_stiffness : callable, optional
        k(θ) before ``fault_onset_rev`` (default: ``stiffness`` throughout).
    fault_onset_rev : int
        First revolution of ``stiffness`` (0: from the start).
    mass_kg, damping_ratio, k0_n_per_m, load_n : float
        The mesh of eq. 2.10: m, ζ = c/(2√(k0 m)), the mean stiffness k0 (the start is the
        static deflection F/k0) and the load F.
    teeth : int
        Teeth of the gear (the mesh orders of the ideal secondary force).
    shaft_hz : float
        Shaft speed.
    samples_per_rev, block_samples : int
        Samples per revolution, and per :meth:`step` (must divide it).
    substeps_per_sample : int
        RK4 steps per sample.
    initial_angle_rad : float
        θ0, the shaft angle of sample 0.
    pitch_radius_m, actuator_radius_m, sensor_radius_m : float
        r0 (where the mesh force acts), r (the three actuators) and the accelerometers'
        radius.
    pressure_angle_deg : float
        φ, the line of action.
    gear_mass_kg : float
        Mass of the instrumented gear (its centre's motion).
    gravity_m_per_s2, noise_rms_m_per_s2 : float
        Gravity seen by the rotating sensors; white noise on each reading.
    seed : int
        Of the noise generator: one (3, B) draw per block.
    ideal_control : bool
        Apply the secondary force of eq. 2.22 in closed form instead of the actuators'.
    """

    def __init__(self, *, stiffness: Stiffness, mass_kg: float, damping_ratio: float,
                 k0_n_per_m: float, load_n: float, teeth: int, shaft_hz: float,
                 samples_per_rev: int, block_samples: int, pitch_radius_m: float,
                 actuator_radius_m: float, sensor_radius_m: float, pressure_angle_deg: float,
                 gear_mass_kg: float, healthy_stiffness: Stiffness | None = None,
                 fault_onset_rev: int = 0, substeps_per_sample: int = 4,
                 initial_angle_rad: float = 0.0, gravity_m_per_s2: float = 9.81,
                 noise_rms_m_per_s2: float = 0.0, seed: int = 0,
                 ideal_control: bool = False) -> None:
        if block_samples < 1 or samples_per_rev % block_samples:
            raise ValueError(f"Parameter {block_samples=} does not divide {samples_per_rev=}!")
        self.params = MeshParameters(
            mass_kg=mass_kg,
            damping_n_s_per_m=2.0 * damping_ratio * math.sqrt(k0_n_per_m * mass_kg),
            load_n=load_n, shaft_rad_per_s=2 * math.pi * shaft_hz,
            samples_per_rev=samples_per_rev, substeps=substeps_per_sample,
            initial_angle_rad=initial_angle_rad,
        )
        def dynamics(k: Stiffness) -> _Dynamics:
            return _Dynamics(k, self.params, block_samples=block_samples, teeth=teeth,
                             ideal=ideal_control)

        self._after = dynamics(stiffness)
        self._before = self._after
        if fault_onset_rev > 0 and healthy_stiffness is not None:
            self._before = dynamics(healthy_stiffness)
        self.fault_onset_rev = fault_onset_rev
        self.block_samples = block_samples
        self.samples_per_rev = samples_per_rev
        self.fs_hz = shaft_hz * samples_per_rev
        self.next_index = 0
        self.state = np.array([load_n / k0_n_per_m, 0.0])
        self.gear_mass_kg = gear_mass_kg
        self.gravity_m_per_s2 = gravity_m_per_s2
        self.noise_rms_m_per_s2 = noise_rms_m_per_s2
        self._rng = np.random.default_rng(seed)
        self._gain = sensors.torsional_gain(sensor_radius_m, pitch_radius_m, pressure_angle_deg)
        phi = math.radians(pressure_angle_deg)
        self._geometry = {"r": actuator_radius_m, "r0": pitch_radius_m, "phi": phi}
        self._line = np.array([[math.sin(phi)], [math.cos(phi)]])
        self._theta_rev = self.params.sample_angles(0, self.samples_per_rev)
        self._trig = sensors.sensor_trig(self._theta_rev)
        self._cache_drive: FloatArray | None = None
        self._cache_dyn: _Dynamics | None = None
        self._cache: tuple[FloatArray, FloatArray, FloatArray] = (np.zeros(0),) * 3

    @property
    def rev(self) -> int:
        """The revolution the next block belongs to."""
        return self.next_index // self.samples_per_rev

    def _drive_terms(self, drive: FloatArray | None, dyn: _Dynamics
                     ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Line-of-action force (spr,), actuator centre force (2, spr) and RK4 offsets
        (spr, 2) of a drive, computed once per drive: the plant holds each drive for whole
        revolutions, reconstructing it band-limited between samples."""
        if drive is None:
            spr = self.samples_per_rev
            return np.zeros(spr), np.zeros((2, spr)), dyn.offsets
        if self._cache_drive is not drive or self._cache_dyn is not dyn:
            held, cx, cy = actuators.equivalent_secondary_force(
                drive, self._theta_rev, **self._geometry)
            nodes = bandlimited_nodes(held, self.params.substeps)
            offsets = dyn.offsets + dyn.maps.offsets(0.0, nodes)
            self._cache_drive, self._cache_dyn = drive, dyn
            self._cache = (held, np.stack([cx, cy]), offsets)
        return self._cache

    def step(self, drive: FloatArray | None = None) -> PlantBlock:
        """Advance one block under ``drive``: the actuator forces (3, samples_per_rev), N, of
        the current revolution; None → zero."""
        p, block = self.params, self.block_samples
        start = self.next_index
        dyn = self._after if self.rev >= self.fault_onset_rev else self._before
        offset = start % self.samples_per_rev
        sl = slice(offset, offset + block)
        held_rev, act_xy_rev, offsets = self._drive_terms(drive, dyn)
        held = held_rev[sl]
        states = dyn.ops[offset // block].propagate(self.state, offsets[sl])
        self.state = states[-1]
        self.next_index = start + block
        x, v = states[:-1, 0], states[:-1, 1]
        delta_f = held + dyn.ideal_force[sl]
        accel = (p.load_n + delta_f - p.damping_n_s_per_m * v - dyn.k[sl] * x) / p.mass_kg
        centre = (self._line * (held - p.mass_kg * accel) + act_xy_rev[:, sl]) / self.gear_mass_kg
        torsional = self._gain * accel
        trig = (self._trig[0][:, sl], self._trig[1][:, sl])
        readings = sensors.readings(trig, torsional, centre[0], centre[1],
                                    self.gravity_m_per_s2)
        if self.noise_rms_m_per_s2 > 0:
            readings += self.noise_rms_m_per_s2 * self._rng.standard_normal(readings.shape)
        theta = self.params.sample_angles(start, block)
        return PlantBlock(start, theta, x, accel, dyn.k[sl], delta_f, torsional, centre,
                          readings)
