"""Deployment configuration: one TOML file loaded into frozen, validated objects.

Every field carries its SI unit in its name and an allowed range. Unknown keys, values out of
range and values of the wrong type raise :class:`ConfigError`, whose message names the key, the
value and what is allowed. The defaults are the report's parameters (Chen & Brennan, §6:
m = 12 kg, ζ = 0.03, F = 500 N, k0 = 5·10⁸ N/m, α = 0.2, N = 16, 600 RPM, 512 samples per
revolution; §3.2: φ = 20°, r = 0.1 m, r0 = 0.15 m).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from meshguard.common.errors import MeshGuardError
from meshguard.common.model.stiffness import SCENARIOS
from meshguard.common.monitoring.indicator_baseline import MIN_LEARNING_TSAS

RIG_ID = re.compile(r"^[a-z0-9-]{1,32}$")
DEFAULT_STATE_DIR = "var/meshguard"
"""The state directory of a deployment that names none: relative to the working directory."""


class ConfigError(MeshGuardError, ValueError):
    """A configuration key is unknown, of the wrong type or out of its allowed range."""


def _num(default: float, lo: float, hi: float, doc: str = "") -> Any:
    """A numeric field with an inclusive allowed range ``[lo, hi]``."""
    return field(default=default, metadata={"range": (lo, hi), "doc": doc})


def _choice(default: str, choices: tuple[str, ...]) -> Any:
    return field(default=default, metadata={"choices": choices})


@dataclass(frozen=True)
class GearConfig:
    """The gear pair and its one-degree-of-freedom mesh model (eq. 2.10)."""

    mass_kg: float = _num(12.0, 1e-3, 1e4, "equivalent mass m of the meshing gears")
    damping_ratio: float = _num(0.03, 0.0, 1.0, "ζ = c / (2√(k0 m))")
    load_n: float = _num(500.0, 0.0, 1e6, "constant mesh load F")
    k0_n_per_m: float = _num(5e8, 1e3, 1e12, "mean mesh stiffness k0")
    alpha: float = _num(0.2, 0.0, 0.9, "stiffness modulation index α")
    teeth: int = _num(16, 1, 200, "number of teeth N")
    speed_rpm: float = _num(600.0, 1.0, 60000.0, "shaft speed")
    samples_per_rev: int = _num(512, 16, 65536, "samples per shaft revolution")
    pressure_angle_deg: float = _num(20.0, 0.0, 45.0, "pressure angle φ")
    pitch_radius_m: float = _num(0.15, 1e-3, 10.0, "r0: where the mesh force acts")
    actuator_radius_m: float = _num(0.1, 1e-3, 10.0, "r: radius of the three actuators")
    sensor_radius_m: float = _num(0.1, 1e-3, 10.0, "radius of the three accelerometers")
    gear_mass_kg: float = _num(48.0, 1e-3, 1e5, "mass of the instrumented gear (centre motion)")
    initial_angle_deg: float = _num(0.0, 0.0, 360.0, "θ0, shaft angle of sample 0")

    @property
    def shaft_hz(self) -> float:
        return self.speed_rpm / 60.0

    @property
    def fs_hz(self) -> float:
        return self.shaft_hz * self.samples_per_rev

    @property
    def damping_n_s_per_m(self) -> float:
        return 2.0 * self.damping_ratio * math.sqrt(self.k0_n_per_m * self.mass_kg)

    @property
    def natural_order(self) -> float:
        """Undamped natural frequency √(k0/m) expressed in shaft orders."""
        return math.sqrt(self.k0_n_per_m / self.mass_kg) / (2 * math.pi * self.shaft_hz)


@dataclass(frozen=True)
class StiffnessConfig:
    """Shapes of k(θ) beyond the healthy ``k0(1 + α cos Nθ)`` (report §6.2–6.4)."""

    alpha2: float = _num(0.05, 0.0, 0.9, "second-harmonic index α2 (§6.4)")
    crack_depth: float = _num(0.1, 0.0, 0.99, "relative stiffness loss over the crack span")
    crack_start_deg: float = _num(180.0, 0.0, 360.0, "crack span start (shaft angle)")
    crack_end_deg: float = _num(200.0, 0.0, 720.0, "crack span end (shaft angle)")
    crack_profile: str = _choice("step", ("step", "smooth"))
    dm_double_fraction: float = _num(0.4, 0.05, 0.95, "Dalpiaz–Meneghetti: 1st half-sine span")
    dm_double_amplitude: float = _num(0.3, 0.0, 0.9, "DM: 1st half-sine height / k0")
    dm_single_amplitude: float = _num(0.1, 0.0, 0.9, "DM: 2nd half-sine height / k0")
    table_file: str = field(default="", metadata={"doc": "two-column text file: θ_deg k_n_per_m"})


@dataclass(frozen=True)
class IntegratorConfig:
    substeps_per_sample: int = _num(4, 1, 64, "RK4 steps per output sample")


@dataclass(frozen=True)
class SensorConfig:
    noise_rms_m_per_s2: float = _num(0.0, 0.0, 1e6, "white noise added to each accelerometer")
    seed: int = _num(0, 0, 2**63 - 1, "noise generator seed")
    gravity_m_per_s2: float = _num(9.81, 0.0, 100.0, "gravity, seen by the rotating sensors")


@dataclass(frozen=True)
class PlantConfig:
    scenario: str = _choice("healthy", SCENARIOS)
    block_samples: int = _num(64, 1, 65536, "samples per published sensor block")
    fault_onset_rev: int = _num(0, 0, 10**9, "healthy before this revolution, faulty from it")
    lockstep_timeout_s: float = _num(2.0, 0.01, 600.0, "wait for a revolution's drive")
    lockstep_start_timeout_s: float = _num(30.0, 0.1, 3600.0, "wait for the first drive")
    sensors: tuple[int, ...] = field(default=(0, 1, 2), metadata={
        "range": (0, 2), "doc": "which of the three tangential accelerometers the simulated "
                                "bench has (rows published, e.g. [0]: one sensor, no fusion)"})


@dataclass(frozen=True)
class AllocatorConfig:
    max_force_n: float = _num(1000.0, 0.0, 1e7, "per-actuator force limit")
    max_slew_n_per_s: float = _num(1e7, 0.0, 1e12, "per-actuator slew-rate limit")
    watchdog_revs: int = _num(3, 1, 10000, "sensor revolutions without a valid command before "
                              "the allocator ramps the drive to zero; without a valid drive "
                              "for one more, the sensor node ramps it by itself")


@dataclass(frozen=True)
class ControllerConfig:
    mode: str = _choice("adaptive", ("off", "fixed", "adaptive"))
    orders: tuple[int, ...] = field(default=(16, 32, 48), metadata={"range": (1, 32768)})
    step_size: float = _num(0.8, 0.0, 2.0, "normalised gradient step μ")
    leakage: float = _num(0.0, 0.0, 1.0, "effort weighting (leak per revolution)")
    delay_revs: int = _num(1, 0, 100, "extra revolutions between computing and applying")
    control_start_rev: int = _num(0, 0, 10**9, "controller stays off before this revolution")
    identify: bool = field(default=False)
    path_phase_error_deg: float = _num(0.0, -180.0, 180.0, "deliberate error of the initial "
                                       "secondary-path estimate (robustness tests)")
    divergence_revs: int = _num(5, 2, 1000, "rising-cost revolutions that mean divergence")
    recover_revs: int = _num(100, 0, 10**6, "clean revolutions in the safe state before it "
                             "is left (doubling after each recovery; 0: it latches)")
    max_recoveries: int = _num(3, 0, 1000, "times the safe state is left before it latches")
    error_channel: str = field(default="", metadata={
        "doc": "sensor channel to cancel when the stream has no three tangential sensors to "
               "fuse (its secondary path is then measured: probe, identification)"})
    probe_force_n: float = _num(50.0, 0.001, 1e6, "probe amplitude per order while the path "
                                "to error_channel is measured")
    probe_hold_revs: int = _num(2, 2, 1000, "revolutions each probe value is held")


@dataclass(frozen=True)
class MonitorConfig:
    window_samples: int = _num(512, 16, 1048576, "analysis window, whole revolutions "
                               "ending with the latest (512: one revolution)")
    hop_samples: int = _num(8, 1, 65536, "TFD time step inside a window")
    tfd_every_revs: int = _num(10, 1, 100000, "publish the TFD images of every n-th "
                               "revolution (1 s of images at 600 RPM; the fault detector "
                               "runs every revolution)")
    kernel: str = _choice("pwvd", ("wvd", "pwvd", "spwvd", "choi_williams"))
    baseline_revs: int = _num(10, 1, 100000, "revolutions used to learn the baseline")
    fault_floor_m_per_s2: float = _num(0.01, 0.0, 1e6, "residual rms below which no tooth "
                                       "fault is raised, whatever the baseline")
    data_dir: str = field(default="", metadata={
        "doc": "alert store and baselines directory (empty: the deployment's state directory, "
               "--state-dir)"})
    baseline_file: str = field(default="", metadata={
        "doc": "healthy baseline (JSON, format meshguard.indicator_baseline): used if it "
               "exists, else learned in this run and written there; never the store's"})
    channels: tuple[str, ...] = field(default=(), metadata={
        "doc": "signals to analyse: channel names of sensor_info and/or 'fused' (the "
               "three-sensor torsional signal); empty: fused if the stream has the three "
               "tangential sensors, else every channel"})
    tsa_revs: int = _num(10, 1, 1000, "revolutions in the time-synchronous average of the "
                         "condition indicators (K)")
    indicator_learn_revs: int = _num(0, 0, 100000, "revolutions the indicator baseline is "
                                     "learned from when none is given (0: the minimum, "
                                     "tsa_revs + 19)")
    learn_max_step_ratio: float = _num(0.1, 0.0, 1e6, "an indicator baseline learned in "
                                       "this run comes from consecutive revolutions whose "
                                       "applied command changed by at most this fraction "
                                       "(Σ|ΔC| / Σ|C|): not from a converging controller "
                                       "(with 1 % sensor noise the converged one changes its "
                                       "command by 3 % a revolution, at most 6 %)")
    indicator_floor_rms: float = _num(1e-3, 0.0, 1e6, "TSA rms (the signal's unit) below "
                                      "which a signal's indicators are not judged (a "
                                      "signal at round-off has no shape)")
    excursion_scale_units: float = _num(6.0, 1e-3, 1e6, "an indicator is out beyond this "
                                        "many baseline scales (1.4826·MAD) from its median")
    excursion_min_ratio: float = _num(1.5, 1.0, 1e6, "... and beyond this ratio to (or its "
                                      "inverse below) the median")
    excursion_raise_revs: int = _num(12, 1, 100000, "consecutive revolutions out before an "
                                     "indicator_excursion (should exceed tsa_revs)")
    excursion_clear_revs: int = _num(12, 1, 100000, "consecutive revolutions back before it "
                                     "clears")
    excursion_clear_scale_units: float = _num(3.0, 0.0, 1e6, "back: within this many scales")

    @property
    def store_dir(self) -> Path:
        """Where the alert store and the baselines live: ``data_dir``, else the default state
        directory (:func:`with_paths` puts the deployment's there)."""
        return Path(self.data_dir or DEFAULT_STATE_DIR)

    @property
    def learn_revs(self) -> int:
        """Revolutions an online indicator baseline is learned from (at least 20 TSAs)."""
        return self.indicator_learn_revs or self.tsa_revs + MIN_LEARNING_TSAS - 1


@dataclass(frozen=True)
class DaqConfig:
    """The live DAQ sources (``nidaqmx:DEVICE``, ``sounddevice:DEVICE``): input range, the
    drive outputs and their watchdog (common/sources/live_daq.py)."""

    ai_max_v: float = _num(10.0, 0.01, 100.0, "nidaqmx: analog-input range ± this")
    ao_channels: str = field(default="ao0:2", metadata={
        "doc": "nidaqmx: the three drive outputs (sounddevice: its first three outputs)"})
    ao_max_v: float = _num(10.0, 0.01, 100.0, "drive output limit ± this (sound: 1 = full "
                           "scale)")
    drive_n_per_v: float = _num(100.0, -1e7, 1e7, "actuator amplifier gain (negative: "
                                "inverting; not 0)")
    drive_watchdog_s: float = _num(0.5, 0.01, 600.0, "outputs to zero when no valid drive "
                                   "came for this long")
    read_s: float = _num(0.02, 0.001, 1.0, "samples read (and outputs written) per acquisition")
    output_lead_s: float = _num(0.1, 0.001, 10.0, "output samples queued ahead of the inputs")


@dataclass(frozen=True)
class BusConfig:
    router_endpoint: str = field(default="tcp/127.0.0.1:7447")
    dashboard_port: int = _num(8080, 1, 65535, "dashboard HTTP port")
    exporter_port: int = _num(9464, 1, 65535, "Prometheus exporter HTTP port")


@dataclass(frozen=True)
class Config:
    """The whole deployment. ``Config()`` is the report's default system."""

    rig: str = "rig1"
    gear: GearConfig = field(default_factory=GearConfig)
    stiffness: StiffnessConfig = field(default_factory=StiffnessConfig)
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    allocator: AllocatorConfig = field(default_factory=AllocatorConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    daq: DaqConfig = field(default_factory=DaqConfig)

    def __post_init__(self) -> None:
        if not RIG_ID.match(self.rig):
            raise ConfigError(f"rig = {self.rig!r}: must match [a-z0-9-]{{1,32}}")
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            if dataclasses.is_dataclass(section):
                _validate_section(f.name, section)
        st = self.stiffness
        if st.crack_end_deg <= st.crack_start_deg:
            raise ConfigError(
                f"stiffness.crack_end_deg = {st.crack_end_deg}: must exceed "
                f"crack_start_deg = {st.crack_start_deg}"
            )
        if self.plant.scenario == "table" and not st.table_file:
            raise ConfigError("plant.scenario = 'table' needs stiffness.table_file")
        if self.monitor.window_samples % self.gear.samples_per_rev:
            raise ConfigError(
                f"monitor.window_samples = {self.monitor.window_samples}: must be a whole "
                f"number of revolutions (a multiple of gear.samples_per_rev = "
                f"{self.gear.samples_per_rev})")
        if len(set(self.plant.sensors)) != len(self.plant.sensors):
            raise ConfigError(f"plant.sensors = {list(self.plant.sensors)}: a sensor is "
                              f"listed twice")
        _check_monitor(self.monitor)
        nyquist = self.gear.samples_per_rev // 2
        for order in self.controller.orders:
            if order >= nyquist:
                raise ConfigError(
                    f"controller.orders contains {order}: must be below the Nyquist order "
                    f"{nyquist} (samples_per_rev / 2)"
                )


def _check_monitor(mon: MonitorConfig) -> None:
    if mon.indicator_learn_revs and mon.learn_revs < mon.tsa_revs + MIN_LEARNING_TSAS - 1:
        raise ConfigError(
            f"monitor.indicator_learn_revs = {mon.indicator_learn_revs}: at least tsa_revs + "
            f"{MIN_LEARNING_TSAS - 1} = {mon.tsa_revs + MIN_LEARNING_TSAS - 1} "
            f"({MIN_LEARNING_TSAS} TSAs), or "
            "0 for that minimum")
    if mon.excursion_clear_scale_units > mon.excursion_scale_units:
        raise ConfigError(
            f"monitor.excursion_clear_scale_units = {mon.excursion_clear_scale_units}: must "
            f"not exceed excursion_scale_units = {mon.excursion_scale_units}")
    if len(set(mon.channels)) != len(mon.channels) or not all(mon.channels):
        raise ConfigError(f"monitor.channels = {list(mon.channels)!r}: distinct, non-empty "
                          "names")


def _validate_section(name: str, section: Any) -> None:
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        key = f"{name}.{f.name}"
        _check_type(key, value, f.type)
        if "choices" in f.metadata and value not in f.metadata["choices"]:
            raise ConfigError(f"{key} = {value!r}: must be one of {f.metadata['choices']}")
        if "range" in f.metadata:
            for v in value if isinstance(value, tuple) else (value,):
                check_range(key, v, *f.metadata["range"], shown=value)


def check_range(key: str, value: float, lo: float, hi: float, *, shown: Any = None) -> None:
    """The one range check, for the TOML's keys and the command line's options alike:
    :class:`ConfigError` naming ``key``, the value (``shown``, default ``value``) and the
    inclusive range ``[lo, hi]`` unless ``lo ≤ value ≤ hi`` and finite.

    >>> check_range("--revs", 0, 1, 10**9)
    Traceback (most recent call last):
    ...
    meshguard.common.config.ConfigError: --revs = 0: allowed range is [1, 1000000000]
    """
    if not (lo <= value <= hi) or (isinstance(value, float) and not math.isfinite(value)):
        raise ConfigError(f"{key} = {value if shown is None else shown!r}: allowed range is "
                          f"[{lo}, {hi}]")


_TYPES: dict[str, type | tuple[type, ...]] = {
    "float": (int, float),
    "int": int,
    "str": str,
    "bool": bool,
}


def _check_type(key: str, value: Any, annotation: Any) -> None:
    if annotation == "tuple[str, ...]":
        if not isinstance(value, tuple) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{key} = {value!r}: must be a list of strings")
        return
    if isinstance(annotation, str) and annotation.startswith("tuple"):
        if not isinstance(value, tuple) or not value or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(f"{key} = {value!r}: must be a non-empty list of integers")
        return
    expected = _TYPES.get(annotation if isinstance(annotation, str) else annotation.__name__)
    if expected is None:  # pragma: no cover - a new field type without a checker
        raise TypeError(f"no type check for {key}: {annotation}")
    wrong_bool = isinstance(value, bool) and annotation != "bool"
    if wrong_bool or not isinstance(value, expected):
        raise ConfigError(f"{key} = {value!r}: must be of type {annotation}")


def _build(cls: Any, data: Mapping[str, Any], prefix: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(
                f"unknown key {prefix}{key!s} (known: {', '.join(sorted(known))})"
            )
        f = known[key]
        sub = f.default_factory if f.default_factory is not dataclasses.MISSING else None
        if sub is not None and dataclasses.is_dataclass(sub):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{prefix}{key} must be a table, got {value!r}")
            kwargs[key] = _build(sub, value, f"{prefix}{key}.")
        elif isinstance(value, list):
            kwargs[key] = tuple(value)
        elif f.type == "float" and isinstance(value, int) and not isinstance(value, bool):
            kwargs[key] = float(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def from_mapping(data: Mapping[str, Any]) -> Config:
    """Build a validated :class:`Config` from nested tables (as TOML parses them)."""
    cfg: Config = _build(Config, data, "")
    return cfg


def load(path: str | Path | None = None) -> Config:
    """Load a TOML file; ``None`` gives the defaults. Raises :class:`ConfigError`."""
    if path is None:
        return Config()
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return from_mapping(data)


def with_paths(cfg: Config, *, base: Path, state_dir: Path) -> Config:
    """``cfg`` with every path absolute, the one rule for paths in a TOML file and on the
    command line alike: a relative path is relative to ``base``, the working directory of the
    command that reads it (not to the file's directory); an empty ``monitor.data_dir`` is the
    deployment's ``state_dir``.

    >>> cfg = with_paths(override(Config(), monitor={"baseline_file": "b.json"}),
    ...                  base=Path("/home/op"), state_dir=Path("/home/op/var/meshguard"))
    >>> cfg.monitor.baseline_file, cfg.monitor.data_dir
    ('/home/op/b.json', '/home/op/var/meshguard')
    """
    def resolve(path: str) -> str:
        return path and os.path.abspath(base / Path(path).expanduser())

    mon, st = cfg.monitor, cfg.stiffness
    return dataclasses.replace(
        cfg,
        monitor=dataclasses.replace(mon, data_dir=resolve(mon.data_dir or str(state_dir)),
                                    baseline_file=resolve(mon.baseline_file)),
        stiffness=dataclasses.replace(st, table_file=resolve(st.table_file)))


def override(cfg: Config, **sections: Any) -> Config:
    """Return ``cfg`` with fields replaced, e.g. ``override(cfg, plant={"scenario": "cracked"})``.

    ``rig=`` may be given as a plain string. Values are validated like the file's.
    """
    merged: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        current = getattr(cfg, f.name)
        if dataclasses.is_dataclass(current):
            values = {g.name: getattr(current, g.name) for g in dataclasses.fields(current)}
            values.update({k: v for k, v in sections.get(f.name, {}).items() if v is not None})
            merged[f.name] = values
        else:
            new = sections.get(f.name)
            merged[f.name] = current if new is None else new
    unknown = set(sections) - set(merged)
    if unknown:
        raise ConfigError(f"unknown config section(s): {', '.join(sorted(unknown))}")
    return from_mapping(merged)


__all__ = [
    "DEFAULT_STATE_DIR",
    "MIN_LEARNING_TSAS",
    "SCENARIOS",
    "AllocatorConfig",
    "BusConfig",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "DaqConfig",
    "GearConfig",
    "IntegratorConfig",
    "MonitorConfig",
    "PlantConfig",
    "SensorConfig",
    "StiffnessConfig",
    "check_range",
    "from_mapping",
    "load",
    "override",
    "with_paths",
]

