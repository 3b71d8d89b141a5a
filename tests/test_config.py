"""Configuration: defaults are the report's, bad values name the key, value and range."""

from __future__ import annotations

from pathlib import Path

import pytest

from meshguard.common import config


def test_defaults_are_the_reports_parameters() -> None:
    g = config.Config().gear
    assert (g.mass_kg, g.damping_ratio, g.load_n, g.k0_n_per_m, g.alpha, g.teeth,
            g.speed_rpm, g.samples_per_rev) == (12.0, 0.03, 500.0, 5e8, 0.2, 16, 600.0, 512)
    assert (g.pressure_angle_deg, g.actuator_radius_m, g.pitch_radius_m) == (20.0, 0.1, 0.15)
    assert g.fs_hz == 5120.0


def test_shipped_config_loads(tmp_path: Path) -> None:
    shipped = Path(__file__).parent.parent / "deploy" / "meshguard.toml"
    assert config.load(shipped) == config.Config()


@pytest.mark.parametrize(("toml", "message"), [
    ("[gear]\nmass_kg = -1\n", "gear.mass_kg = -1.0: allowed range is [0.001, 10000.0]"),
    ("[gear]\nmas_kg = 1\n", "unknown key gear.mas_kg"),
    ("[gearz]\n", "unknown key gearz"),
    ("[plant]\nscenario = 'broken'\n", "plant.scenario = 'broken': must be one of"),
    ("[gear]\nteeth = 1.5\n", "gear.teeth = 1.5: must be of type int"),
    ("[gear]\nalpha = nan\n", "gear.alpha = nan: allowed range"),
    ("[controller]\norders = [16, 300]\n", "controller.orders contains 300"),
    ("rig = 'Bad Rig'\n", "rig = 'Bad Rig'"),
    ("[stiffness]\ncrack_start_deg = 200\ncrack_end_deg = 100\n", "crack_end_deg = 100.0"),
    ("[gear\n", "not valid TOML"),
])
def test_bad_config_names_key_value_and_range(tmp_path: Path, toml: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(config.ConfigError) as info:
        config.load(path)
    assert message in str(info.value)


def test_override_validates() -> None:
    cfg = config.override(config.Config(), plant={"scenario": "cracked", "fault_onset_rev": 4})
    assert cfg.plant.scenario == "cracked" and cfg.plant.fault_onset_rev == 4
    with pytest.raises(config.ConfigError, match=r"sensors\.noise_rms_m_per_s2"):
        config.override(cfg, sensors={"noise_rms_m_per_s2": -1.0})


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(config.ConfigError, match="cannot read config file"):
        config.load(tmp_path / "nope.toml")
