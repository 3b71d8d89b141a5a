"""``meshguard figures`` as a process: every PNG is a real picture, and results.json holds the
report's key numbers within tolerance of the closed forms."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from meshguard.common.config import GearConfig
from meshguard.common.model import actuators, closed_forms

ROOT = Path(__file__).resolve().parent.parent
FIGURES = ["2.3", "3.2", *(f"6.1{c}" for c in "abcdef"), *(f"6.2{c}" for c in "abcdef"),
           "6.3a", "6.3b", *(f"6.4{c}" for c in "abcd")]


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("figures")
    proc = subprocess.run(
        [sys.executable, "-m", "meshguard.services.cli", "figures", "--out", str(directory),
        "--quick",
         "--dpi", "50"], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    assert "figures: 100%" in proc.stderr  # the progress bar ran to the end
    return directory


@pytest.fixture(scope="module")
def results(out: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads((out / "results.json").read_text())
    return {figure["id"]: figure for figure in data["figures"]}


def number(results: dict[str, Any], figure: str, name: str) -> float:
    matches = [n for n in results[figure]["numbers"] if n["name"].startswith(name)]
    assert len(matches) == 1, (figure, name, [n["name"] for n in results[figure]["numbers"]])
    return float(matches[0]["value"])


@pytest.mark.timeout(900)
def test_every_figure_is_a_real_image(out: Path, results: dict[str, Any]) -> None:
    from matplotlib import image

    assert sorted(results) == sorted(FIGURES)
    for fig in FIGURES:
        assert results[fig]["png"] == f"fig-{fig}.png"
        pixels = image.imread(out / f"fig-{fig}.png")
        assert pixels.ndim == 3 and pixels.shape[0] > 100 and pixels.shape[1] > 200, fig
        rgb = pixels[..., :3].reshape(-1, 3)
        assert float(rgb.std()) > 0.02, f"fig {fig} is blank"
        assert len(np.unique(np.round(rgb * 255), axis=0)) > 20, f"fig {fig} has no content"
        ink = np.mean(rgb.min(axis=1) < 0.5)  # dark pixels: axes, curves, images
        assert ink > 0.01, f"fig {fig} has almost nothing drawn"
    readme = (out / "README.md").read_text()
    for fig in FIGURES:
        assert f"![Fig. {fig}](fig-{fig}.png)" in readme


@pytest.mark.timeout(900)
def test_key_numbers_match_the_closed_forms(results: dict[str, Any]) -> None:
    gear = GearConfig()
    # eq. 2.22: the force ratio that cancels the mesh harmonic is α (0.2 healthy, 0.1 cracked)
    assert closed_forms.force_ratio(0.2) == pytest.approx(0.2, rel=1e-12)
    assert number(results, "2.3", "force ratio") == pytest.approx(0.2, rel=1e-12)
    assert number(results, "6.1e", "ΔF/F at order 16") == pytest.approx(0.2, rel=1e-9)
    assert number(results, "6.4c", "ΔF/F at order 16") == pytest.approx(0.2, rel=1e-9)
    assert number(results, "6.4c", "ΔF/F at order 32") == pytest.approx(0.05, rel=1e-9)
    assert number(results, "6.2e", "ΔF/F at order 16") == pytest.approx(0.1, rel=0.05)
    # fig. 2.3: Δf = α f cancels the response except at the parametric instability NΛ = 2
    assert number(results, "2.3", "largest peak-to-peak ξ/f with Δf = α f") < 1e-5
    assert number(results, "2.3", "peak-to-peak ξ/f with Δf = α f near") > 1.0
    # eq. 3.12: the largest actuator force per unit P0
    bound = actuators.max_force_ratio(0.1, 0.15, math.radians(20.0))
    assert number(results, "3.2", "max |f_i/P0|") == pytest.approx(bound, rel=1e-5)
    assert number(results, "3.2", "largest equilibrium residual") < 1e-9
    # order 16 dominates the healthy gear, in the spectrum and in the WVD and SWT
    for fig, name in (("6.1b", "dominant order"), ("6.1c", "order of the largest WVD"),
                      ("6.1d", "order of the largest SWT"), ("6.4b", "dominant order")):
        assert number(results, fig, name) == 16, fig
    assert number(results, "6.1f", "attenuation at order 16") > 100.0
    # the natural frequency √(k0/m) is 102.7 shaft orders; the crack rings there
    natural = math.sqrt(gear.k0_n_per_m / gear.mass_kg) / (2 * math.pi * gear.shaft_hz)
    assert natural == pytest.approx(102.7, abs=0.05)
    assert number(results, "6.2b", "natural frequency") == pytest.approx(natural, rel=1e-12)
    assert abs(number(results, "6.2b", "strongest non-mesh order") - natural) <= 1.0
    # the fault is located at the crack (180°–200°, ringing after each step)
    for fig in ("6.2c", "6.2d"):
        assert 180.0 <= number(results, fig, "fault angle") <= 225.0, fig


def test_parametric_sweep_matches_the_lti_closed_form_for_small_alpha() -> None:
    """For small α eq. 2.11 is nearly LTI: ξ ≈ f + Re(C_1 e^{jNΛτ} / (1 − r² + j2ζr)), so the
    peak-to-peak is 2|C_1|/|1 − r² + j2ζr| with C_1 = a_1 f (eq. 2.21b) — and with
    Δf = α f it vanishes (eq. 2.22)."""
    from meshguard.services.report_figures import parametric_peak_to_peak

    alpha, zeta = 0.01, 0.05
    ratio = np.array([0.3, 0.7, 1.6])
    pp = parametric_peak_to_peak(ratio, alpha=alpha, damping_ratio=zeta, force_fraction=0.0,
                                 steps=8192)
    a = closed_forms.compliance_coefficients(alpha, 1)
    expected = 2 * abs(a[1]) / np.abs(1 - ratio**2 + 2j * zeta * ratio)
    np.testing.assert_allclose(pp, expected, rtol=0.03)  # O(α) coupling to order 2 NΛ
    cancelled = parametric_peak_to_peak(ratio, alpha=alpha, damping_ratio=zeta,
                                        force_fraction=1.0, steps=8192)
    assert np.all(cancelled < 1e-6 * expected)
