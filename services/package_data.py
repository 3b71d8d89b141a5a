"""The run-time files that ship inside the package: ``deploy/``'s router policy, default TOML,
Grafana dashboard and Prometheus rules (the wheel's package data, ``meshguard/deploy/…``; in
the checkout ``meshguard/deploy`` links to ``deploy/``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def deploy_file(name: str) -> Path:
    """The path of ``deploy/<name>`` as installed, e.g. ``deploy_file("router.json5")``.

    >>> deploy_file("meshguard.toml").is_file()
    True
    """
    return Path(str(resources.files("meshguard") / "deploy" / name))
