"""The simulated gear built from a deployment configuration: the one place where the TOML's
``[gear]``, ``[stiffness]``, ``[plant]``, ``[sensors]`` and ``[integrator]`` sections become the
explicit, SI-named parameters of :class:`meshguard.common.model.gear_plant.GearPlant` and
:func:`meshguard.common.model.stiffness.for_scenario` (used by the plant service, ``meshguard
sim``, the report's figures and the sensor-node adapter)."""

from __future__ import annotations

import math
from typing import cast

from meshguard.common.config import Config, ConfigError
from meshguard.common.model import stiffness
from meshguard.common.model.gear_plant import GearPlant
from meshguard.common.model.simulation import SimResult, simulate


def gear_plant(cfg: Config, *, ideal_control: bool = False) -> GearPlant:
    """The simulated gear of ``cfg``: healthy before ``plant.fault_onset_rev``, the
    scenario's stiffness from it. ConfigError for an unreadable stiffness table."""
    g, st, p = cfg.gear, cfg.stiffness, cfg.plant
    try:
        k = stiffness.for_scenario(
            cast(stiffness.Scenario, p.scenario), k0_n_per_m=g.k0_n_per_m, alpha=g.alpha,
            teeth=g.teeth, alpha2=st.alpha2, crack_depth=st.crack_depth,
            crack_start_deg=st.crack_start_deg, crack_end_deg=st.crack_end_deg,
            crack_profile=st.crack_profile, dm_double_fraction=st.dm_double_fraction,
            dm_double_amplitude=st.dm_double_amplitude,
            dm_single_amplitude=st.dm_single_amplitude, table_file=st.table_file)
    except ValueError as exc:
        raise ConfigError(f"plant.scenario = {p.scenario!r}: {exc}") from None
    try:
        return GearPlant(
            stiffness=k, healthy_stiffness=stiffness.healthy(g.k0_n_per_m, g.alpha, g.teeth),
            fault_onset_rev=p.fault_onset_rev, mass_kg=g.mass_kg,
            damping_ratio=g.damping_ratio, k0_n_per_m=g.k0_n_per_m, load_n=g.load_n,
            teeth=g.teeth, shaft_hz=g.shaft_hz, samples_per_rev=g.samples_per_rev,
            block_samples=p.block_samples, pitch_radius_m=g.pitch_radius_m,
            actuator_radius_m=g.actuator_radius_m, sensor_radius_m=g.sensor_radius_m,
            pressure_angle_deg=g.pressure_angle_deg, gear_mass_kg=g.gear_mass_kg,
            substeps_per_sample=cfg.integrator.substeps_per_sample,
            initial_angle_rad=math.radians(g.initial_angle_deg),
            gravity_m_per_s2=cfg.sensors.gravity_m_per_s2,
            noise_rms_m_per_s2=cfg.sensors.noise_rms_m_per_s2, seed=cfg.sensors.seed,
            ideal_control=ideal_control)
    except ValueError as exc:
        raise ConfigError(f"plant.block_samples = {p.block_samples}: {exc}") from None


def simulate_config(cfg: Config, revs: int, *, ideal_control: bool = False) -> SimResult:
    """``simulation.simulate`` of :func:`gear_plant` (``meshguard sim``)."""
    return simulate(gear_plant(cfg, ideal_control=ideal_control), revs)
