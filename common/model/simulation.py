"""Offline runs of :class:`~meshguard.common.model.gear_plant.GearPlant` (no bus) and their order
spectra."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.model.gear_plant import GearPlant


@dataclass(frozen=True)
class SimResult:
    """A run's samples (SI units), laid out as ``meshguard sim --out`` writes them."""

    t: FloatArray  # (n,) s
    theta: FloatArray  # (n,) shaft angle, rad
    x: FloatArray  # (n,) m
    accel: FloatArray  # (n,) relative mesh acceleration, m/s²
    stiffness: FloatArray  # (n,) N/m
    secondary_force: FloatArray  # (n,) N
    sensors: FloatArray  # (3, n) m/s²
    fs: float  # Hz
    samples_per_rev: int

    def arrays(self) -> dict[str, FloatArray | float | int]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}


def simulate(plant: GearPlant, revs: int) -> SimResult:
    """Run ``plant`` (freshly built: from the static deflection ``x = F/k0``) for ``revs``
    revolutions without actuator drive."""
    if revs < 1:
        raise ValueError(f"Parameter {revs=} is not an integer >= 1!")
    n_blocks = revs * plant.samples_per_rev // plant.block_samples
    blocks = [plant.step() for _ in range(n_blocks)]

    def cat(name: str) -> FloatArray:
        return np.concatenate([getattr(b, name) for b in blocks], axis=-1)

    fs = plant.fs_hz
    return SimResult(
        t=np.arange(n_blocks * plant.block_samples) / fs, theta=cat("theta"), x=cat("x"),
        accel=cat("accel"), stiffness=cat("stiffness"),
        secondary_force=cat("secondary_force"), sensors=cat("sensors"), fs=fs,
        samples_per_rev=plant.samples_per_rev,
    )


def order_amplitudes(signal: FloatArray, samples_per_rev: int) -> FloatArray:
    """Amplitude (signal units) at shaft orders 0 … spr/2 over the last whole revolution.

    One revolution is exactly ``samples_per_rev`` samples, so every integer order falls on a
    DFT bin: no leakage, no window.
    """
    last = np.asarray(signal)[-samples_per_rev:]
    amp = np.abs(np.fft.rfft(last)) / samples_per_rev
    amp[1:] *= 2.0
    if samples_per_rev % 2 == 0:
        amp[-1] /= 2.0
    return amp


def summary(result: SimResult, orders: tuple[int, ...]) -> dict[str, object]:
    """Steady-state figures of the last revolution: order amplitudes, dominant order, rms."""
    amp = order_amplitudes(result.accel, result.samples_per_rev)
    last = result.accel[-result.samples_per_rev:]
    return {
        "revs": result.accel.size // result.samples_per_rev,
        "fs_hz": result.fs,
        "accel_amplitude_m_per_s2": {str(o): float(amp[o]) for o in orders},
        "dominant_order": int(np.argmax(amp[1:]) + 1),
        "accel_rms_m_per_s2": float(np.sqrt(np.mean(last**2))),
        "secondary_force_amplitude_n": {
            str(o): float(order_amplitudes(result.secondary_force, result.samples_per_rev)[o])
            for o in orders
        },
    }
