"""Three-accelerometer geometry and fusion, alone and inside the plant."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from meshguard.common.config import Config, override
from meshguard.common.control import allocation
from meshguard.common.model import sensors
from meshguard.common.sources.plant_config import gear_plant

finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 100), finite, finite, finite), min_size=1, max_size=20))
def test_fusion_inverts_readings(rows: list[tuple[float, float, float, float]]) -> None:
    theta, tors, cx, cy = (np.array(col) for col in zip(*rows, strict=True))
    trig = sensors.sensor_trig(theta)
    read = sensors.readings(trig, tors, cx, cy, 9.81)
    t2, x2, y2 = sensors.fuse(trig, read, 9.81)
    assert np.allclose(t2, tors, atol=1e-9)
    assert np.allclose(x2, cx, atol=1e-9)
    assert np.allclose(y2, cy, atol=1e-9)


def test_gravity_rotates_once_per_revolution() -> None:
    theta = 2 * np.pi * np.arange(512) / 512
    zero = np.zeros(512)
    read = sensors.readings(sensors.sensor_trig(theta), zero, zero, zero, 9.81)
    assert np.allclose(read[0], 9.81 * np.cos(theta))
    assert np.allclose(read.sum(axis=0), 0.0, atol=1e-12)  # cancels in the torsional sum


def test_plant_sensors_recover_model_accelerations() -> None:
    """Without noise the fused readings equal the model's torsional and centre accelerations
    to 1e-9, with the actuators driven by an allocated (so unbalanced-free) force."""
    cfg = Config()
    g = cfg.gear
    plant = gear_plant(cfg)
    theta_rev = plant.params.sample_angles(0, g.samples_per_rev)
    forces = allocation.actuator_forces(30.0 * np.cos(16 * theta_rev), theta_rev,
                                        r=g.actuator_radius_m, r0=g.pitch_radius_m,
                                        phi=math.radians(g.pressure_angle_deg))
    for _ in range(16):
        block = plant.step(forces)
        delta_f = 30.0 * np.cos(16 * block.theta)
        tors, cx, cy = sensors.fuse(sensors.sensor_trig(block.theta), block.sensors, 9.81)
        assert np.allclose(tors, block.torsional, rtol=0, atol=1e-9)
        assert np.allclose(cx, block.centre[0], rtol=0, atol=1e-9)
        assert np.allclose(cy, block.centre[1], rtol=0, atol=1e-9)
        assert np.allclose(block.secondary_force, delta_f, rtol=1e-12, atol=1e-9)
        gain = sensors.torsional_gain(g.sensor_radius_m, g.pitch_radius_m,
                                      g.pressure_angle_deg)
        assert np.allclose(tors / gain, block.accel, atol=1e-9)
        # correctly allocated actuators leave only the reaction of the mesh acceleration
        line = np.array([math.sin(math.radians(20)), math.cos(math.radians(20))])
        expected = -np.outer(line, block.accel) * g.mass_kg / g.gear_mass_kg
        assert np.allclose(block.centre, expected, atol=1e-9)


def test_allocation_error_shows_up_as_vibration() -> None:
    """Driving one actuator alone (a broken allocation) shakes the gear centre."""
    cfg = Config()
    good, bad = gear_plant(cfg), gear_plant(cfg)
    forces = np.zeros((3, cfg.gear.samples_per_rev))
    forces[0] = 50.0
    a = good.step(np.zeros_like(forces))
    b = bad.step(forces)
    assert np.abs(b.centre - a.centre).max() > 0.5
    assert np.abs(b.accel - a.accel).max() > 1e-3


def test_noise_is_seeded() -> None:
    cfg = override(Config(), sensors={"noise_rms_m_per_s2": 0.01, "seed": 7})
    one, two = gear_plant(cfg).step(), gear_plant(cfg).step()
    assert np.array_equal(one.sensors, two.sensors)
    quiet = gear_plant(Config()).step()
    assert 0.005 < np.std(one.sensors - quiet.sensors) < 0.02


def test_mesh_acceleration_of_a_revolution_is_the_models() -> None:
    """The one fusion every consumer uses: three readings that start at a shaft angle that is
    not 0 (gravity and the centre motion cancel at every angle) give the model's mesh
    acceleration x''."""
    cfg = override(Config(), gear={"initial_angle_deg": 37.0})
    g = cfg.gear
    plant = gear_plant(cfg)
    plant.step()  # start mid-way: the revolution below starts at sample 64
    blocks = [plant.step() for _ in range(g.samples_per_rev // cfg.plant.block_samples)]
    samples = np.concatenate([b.sensors for b in blocks], axis=1)
    accel = np.concatenate([b.accel for b in blocks])
    x = sensors.mesh_acceleration(
        samples, sensor_radius_m=g.sensor_radius_m, pitch_radius_m=g.pitch_radius_m,
        pressure_angle_deg=g.pressure_angle_deg)
    assert np.abs(accel).max() > 0.1
    assert np.allclose(x, accel, rtol=0, atol=1e-9)
