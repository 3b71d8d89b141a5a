"""The options every command that touches a deployment shares, declared and read in one place.

``--config FILE``, ``--rig RIG``, ``--router ENDPOINT``, ``--credentials DIR`` and
``--state-dir DIR`` (:func:`add_deployment_options`), and :func:`load_config`, the one way a
command turns them into its :class:`~meshguard.common.config.Config`.

Paths. Every relative path a user gives, on the command line or inside the TOML file, resolves
against the working directory of the command that reads it (``meshguard up`` runs its
children in its own working directory, so a run sees the same files wherever it was started).
:func:`load_config` makes them absolute once, so the services log and use absolute paths.

State. One state directory per deployment holds the credential set ``meshguard up`` makes
(``<state>/credentials``), the monitor's alert store and baselines (``<state>/alerts.sqlite``,
unless ``monitor.data_dir`` names another directory) and the notifier's marks: ``--state-dir``,
else ``$MESHGUARD_STATE_DIR``, else ``./var/meshguard``. Two deployments in two directories
share nothing.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from meshguard.common import config as config_mod
from meshguard.common.config import DEFAULT_STATE_DIR, Config, ConfigError
from meshguard.common.transport import credentials
from meshguard.common.transport.connect import endpoint
from meshguard.common.wire import keys

STATE_DIR_ENV = "MESHGUARD_STATE_DIR"


def add_state_options(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--credentials DIR`` and ``--state-dir DIR``: where a command finds its identity and
    its deployment's state."""
    p.add_argument(
        "--credentials", metavar="DIR", type=Path,
        help="credential directory with this command's identity file (default: "
             f"${credentials.DIRECTORY_ENV}, else <state-dir>/credentials, the set "
             "`meshguard up` makes for its run; `meshguard credentials init DIR` makes one)")
    p.add_argument(
        "--state-dir", metavar="DIR", type=Path,
        help=f"the deployment's state: credentials, alert store, baselines (default: "
             f"${STATE_DIR_ENV}, else ./{DEFAULT_STATE_DIR})")


def add_deployment_options(p: argparse.ArgumentParser, *,
                           rig_help: str = "rig id ([a-z0-9-]+)",
                           router_help: str = "zenoh router to connect to") -> None:
    """The options of a command that connects to a deployment's router."""
    p.add_argument("--config", metavar="FILE", help="deployment TOML (default: built-in "
                   "defaults, the report's parameters; every key: deploy/meshguard.toml)")
    p.add_argument("--rig", help=f"{rig_help}; overrides the config file")
    p.add_argument("--router", metavar="ENDPOINT", type=endpoint,
                   help=f"{router_help} (default from config: tcp/127.0.0.1:7447)")
    add_state_options(p)


OPTION_RANGES: dict[str, tuple[float, float]] = {
    "revs": (1, 10**9), "count": (1, 10**9), "rigs": (1, 1000), "pulses_per_rev": (1, 10**4),
    "speed": (0.0, 1e4),  # × real time; 0 = unpaced
}
"""The allowed range of every numeric option that has one, by its ``dest``."""


def check_options(args: argparse.Namespace) -> None:
    """:class:`ConfigError` for the first option of ``args`` out of its range
    (:data:`OPTION_RANGES`, checked like the TOML's keys: ``config.check_range``)."""
    for dest, (lo, hi) in OPTION_RANGES.items():
        value = getattr(args, dest, None)
        if value is not None:
            config_mod.check_range("--" + dest.replace("_", "-"), value, lo, hi)


def absolute(path: str | Path) -> Path:
    """``path`` against the working directory (no symlinks resolved, ``~`` expanded)."""
    return Path(os.path.abspath(Path(path).expanduser()))


def state_dir(args: argparse.Namespace) -> Path:
    """The deployment's state directory, absolute: ``--state-dir``, ``$MESHGUARD_STATE_DIR``,
    else ``./var/meshguard``."""
    given = getattr(args, "state_dir", None)
    return absolute(given or os.environ.get(STATE_DIR_ENV) or DEFAULT_STATE_DIR)


def credentials_dir(args: argparse.Namespace) -> Path:
    """The credential directory, absolute: ``--credentials``, ``$MESHGUARD_CREDENTIALS``, else
    ``<state-dir>/credentials``."""
    given = getattr(args, "credentials", None) or os.environ.get(credentials.DIRECTORY_ENV)
    return absolute(given) if given else state_dir(args) / credentials.STATE_SUBDIR


def load_config(args: argparse.Namespace, **sections: Any) -> Config:
    """The config file (if any) with the command line's overrides applied and every path made
    absolute (:func:`~meshguard.common.config.with_paths`).

    The overrides are the common options ``args`` has (``--rig``, ``--router``, the model's and
    the controller's) and ``sections`` (``plant={...}`` and the like)."""
    file = getattr(args, "config", None)
    cfg = config_mod.load(None if file is None else absolute(file))
    given = {
        "plant": {"scenario": getattr(args, "scenario", None),
                  "fault_onset_rev": getattr(args, "fault_onset_rev", None)},
        "sensors": {"noise_rms_m_per_s2": getattr(args, "noise", None),
                    "seed": getattr(args, "seed", None)},
        "bus": {"router_endpoint": getattr(args, "router", None)},
        "controller": {"mode": getattr(args, "mode", None),
                       "control_start_rev": getattr(args, "control_start_rev", None)},
    }
    for name, values in sections.items():
        given[name] = {**given.get(name, {}), **values}
    cfg = config_mod.override(cfg, rig=getattr(args, "rig", None), **given)
    return config_mod.with_paths(cfg, base=Path.cwd(), state_dir=state_dir(args))


def config_and_rig_selector(args: argparse.Namespace, *, default: str | None
                            ) -> tuple[Config, str]:
    """The config, and the rig a listening command selects: ``--rig`` (an id or ``*``), else
    ``default``, else the config's rig."""
    cfg = load_config(argparse.Namespace(**{**vars(args), "rig": None}))
    rig = args.rig or default or cfg.rig
    try:
        keys.check_rig(rig)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return cfg, rig
