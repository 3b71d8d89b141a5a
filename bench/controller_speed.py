"""Harmonic controller cost per revolution: what the controller service spends on its own maths.

Run: .venv/bin/python bench/controller_speed.py
Times, in one process, the projection of one revolution onto the controlled orders
(``revolution_coefficients``, eq. 4.2) against a full ``numpy.fft.rfft`` of the same revolution
(the baseline: the obvious way to get those coefficients), and one ``HarmonicController.update``
with and without on-line identification of the secondary path. Medians of repeated runs, in µs;
at 600 RPM a revolution lasts 100 000 µs.
"""

from __future__ import annotations

import statistics
import timeit
from collections.abc import Callable

import numpy as np

from meshguard.common.control.harmonic_control import HarmonicController, revolution_coefficients

SPR = 512
ORDERS = (16, 32, 48)
G = np.array([2e-3 * np.exp(2.9j), 1e-2 * np.exp(-0.4j), 0.5j])  # a per-order path, (m/s²)/N


def median_us(fn: Callable[[], object], number: int = 200, repeat: int = 15) -> float:
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def main() -> None:
    error = np.random.default_rng(0).standard_normal(SPR)
    e = revolution_coefficients(error, ORDERS, spr=SPR)
    rfft_us = median_us(lambda: np.fft.rfft(error))
    project_us = median_us(lambda: revolution_coefficients(error, ORDERS, spr=SPR))
    print(f"projection on {len(ORDERS)} orders: {project_us:7.1f} µs "
          f"(rfft of the revolution, baseline: {rfft_us:.1f} µs, × {project_us / rfft_us:.2f})")
    for identify in (False, True):
        ctl = HarmonicController(orders=ORDERS, identify=identify)
        state = ctl.initial_state(G)
        update_us = median_us(lambda ctl=ctl, state=state: ctl.update(state, e))
        print(f"update, identify={identify!s:5}:   {update_us:7.1f} µs "
              f"(× {update_us / rfft_us:.1f} the rfft)")


if __name__ == "__main__":
    main()
