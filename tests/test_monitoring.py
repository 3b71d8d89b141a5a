"""One revolution of condition monitoring: the TFD images are those of a periodic signal.

The monitor's images of the latest revolution must not depend on where in the revolution its
first sample lies: in steady state the signal repeats, so the lag window reaches circularly
across the revolution's edges (``meshguard.common.monitoring.analysis``'s module docstring). Two
checks, through the public API only: rotating the revolution rotates the images, and the images
equal the middle revolution of a TFD over three copies of it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import hilbert

from meshguard.common.config import Config
from meshguard.common.dsp import tfd
from meshguard.common.monitoring.analysis import (
    RevolutionAnalysis,
    analyse_revolution,
    image_db,
    periodic_analytic,
)
from meshguard.services.monitor.service import analysis_options

CFG = Config()
SPR = CFG.gear.samples_per_rev
HOP = CFG.monitor.hop_samples
KERNEL = CFG.monitor.kernel  # a WVD-family kernel: its lag products are what gets padded
# image → hop of its columns in samples: the residual at full hop, the whole (torsional) signal
# at half the rate. (Not the SWT images: the SWT is the WVD of the window's *linear*
# self-convolution, which is not periodic, so its images do depend on where the window starts.)
IMAGES = {(KERNEL, "residual"): HOP, (KERNEL, "torsional"): 2 * HOP}


def analyse(window: np.ndarray) -> RevolutionAnalysis:
    return analyse_revolution(window, images=True, **analysis_options(CFG))


def revolution(seed: int) -> np.ndarray:
    """One revolution of mesh acceleration, m/s²: mesh harmonics, a ringing tooth, noise."""
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * np.arange(SPR) / SPR
    teeth = CFG.gear.teeth
    x = 3.0 * np.cos(teeth * theta) + 1.0 * np.sin(2 * teeth * theta + 0.4)
    n = np.arange(SPR)
    x += 2.0 * np.exp(-(n - 100) / 6.0) * np.sin(1.3 * (n - 100)) * (n >= 100)
    return x + 0.3 * rng.standard_normal(SPR)


@pytest.mark.parametrize("image", list(IMAGES))
def test_rotating_the_revolution_rotates_its_images(image: tuple[str, str]) -> None:
    hop = IMAGES[image]
    x = revolution(1)
    columns = 3  # a rotation by whole columns: the columns fall on the same samples
    base = analyse(x).images[image]
    rotated = analyse(np.roll(x, columns * hop)).images[image]
    assert base.shape == (SPR // 2, SPR // hop)
    scale = np.abs(base).max()
    np.testing.assert_allclose(rotated, np.roll(base, columns, axis=1), rtol=0,
                               atol=1e-9 * scale)


def test_the_torsional_image_is_the_middle_of_three_periods() -> None:
    x = revolution(2)
    hop = IMAGES[KERNEL, "torsional"]
    z = np.tile(hilbert(x), 3)  # three periods of the analytic signal
    fn = {"pwvd": tfd.pwvd, "wvd": tfd.wvd, "spwvd": tfd.spwvd,
          "choi_williams": tfd.choi_williams}[KERNEL]
    tfr, t, _ = fn(z, hop=hop, n_fbins=SPR // 2, fs=CFG.gear.fs_hz)
    column = np.rint(t * CFG.gear.fs_hz)
    middle = tfr[:, (column >= SPR) & (column < 2 * SPR)]
    got = analyse(x).images[KERNEL, "torsional"]
    np.testing.assert_allclose(got, middle, rtol=0, atol=1e-9 * np.abs(middle).max())


@pytest.mark.parametrize("n", [512, 511])
def test_periodic_analytic_is_the_hilbert_analytic_signal(n: int) -> None:
    x = np.random.default_rng(n).standard_normal(n)
    np.testing.assert_allclose(periodic_analytic(np.fft.rfft(x), n), hilbert(x), atol=1e-12)


def test_image_db_averages_rows_and_clips_at_the_floor() -> None:
    tfr = np.zeros((7, 3))  # 7 rows → 3 rows of 2 (the odd last row left out)
    tfr[0:2, 0] = [4.0, -4.0]  # the magnitude is averaged: 4
    tfr[2:4, 1] = 0.4  # 0.4: -10 dB re 4
    tfr[4:6, 2] = 4e-9  # far below the floor
    tfr[6, :] = 1e3  # the dropped row does not set the peak
    db = image_db(tfr, n_orders=3, floor_db=-30.0)
    np.testing.assert_allclose(db, [[0.0, -30.0, -30.0], [-30.0, -10.0, -30.0],
                                    [-30.0, -30.0, -30.0]], atol=1e-12)
    # in dB re the peak: the image's scale (here m²/s⁴ of tiny vibrations) does not matter
    np.testing.assert_allclose(image_db(1e-6 * tfr, n_orders=3, floor_db=-30.0), db, atol=1e-9)
    assert np.all(image_db(np.zeros((4, 2)), n_orders=2) == -60.0)  # the default floor
    assert image_db(np.zeros((4, 2)), n_orders=2).shape == (2, 2)
