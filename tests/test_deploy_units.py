"""The systemd units of deploy/systemd: ``systemd-analyze verify`` accepts every one, and each
gives its service the identity the router's policy expects.

``verify`` insists that ExecStart's binary exists, so each unit is verified as a temporary copy
whose ``/opt/meshguard/venv/bin/meshguard`` is replaced by this environment's ``meshguard`` entry
point (or the Python interpreter where that is absent); nothing else is changed.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from meshguard.common import config as config_mod
from meshguard.common.transport import credentials
from meshguard.common.transport.connect import parse_endpoint
from meshguard.services.cli import build_parser
from tests.conftest import ROOT

UNITS = sorted((ROOT / "deploy" / "systemd").glob("*.service"))
INSTALLED = "/opt/meshguard/venv/bin/meshguard"
TEMPLATE = re.compile(r"meshguard-(?P<service>[a-z]+)@\.service")


def directives(unit: Path) -> dict[str, list[str]]:
    """``Key=value`` lines of a unit, every value of a repeated key."""
    out: dict[str, list[str]] = {}
    for line in unit.read_text().splitlines():
        if "=" in line and not line.startswith(("#", ";", "[")):
            key, value = line.split("=", 1)
            out.setdefault(key.strip(), []).append(value.strip())
    return out


def test_there_is_a_unit_per_service_and_one_for_the_router() -> None:
    names = {u.name for u in UNITS}
    assert "meshguard-router.service" in names
    for service in ("plant", "daq", "allocator", "controller", "monitor", "dashboard"):
        assert f"meshguard-{service}@.service" in names


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (no systemd on this machine)")
@pytest.mark.parametrize("unit", UNITS, ids=[u.name for u in UNITS])
def test_systemd_analyze_verify_accepts_the_unit(unit: Path, tmp_path: Path) -> None:
    entry = Path(sys.executable).with_name("meshguard")
    binary = entry if entry.exists() else Path(sys.executable)
    copy = tmp_path / unit.name
    copy.write_text(unit.read_text().replace(INSTALLED, str(binary)))
    target = copy.with_name(unit.name.replace("@.", "@rig1.")) if "@." in unit.name else copy
    result = subprocess.run(["systemd-analyze", "verify", "--man=no", str(target)],
                            capture_output=True, text=True, timeout=60)
    # verify only warns (exit 0) about a directive it cannot parse: any output is a failure
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


@pytest.mark.parametrize("unit", [u for u in UNITS if TEMPLATE.fullmatch(u.name)],
                         ids=lambda u: u.name)
def test_a_service_unit_runs_one_rig_with_its_identity(unit: Path) -> None:
    match = TEMPLATE.fullmatch(unit.name)
    assert match
    identity = credentials.identity_of(match["service"])
    d = directives(unit)
    assert d["Restart"] == ["on-failure"]
    assert d["StartLimitIntervalSec"] and d["StartLimitBurst"]
    assert d["EnvironmentFile"] == ["/etc/meshguard/%i.env"]
    assert d["LoadCredential"] == [f"{identity}.json:/etc/meshguard/credentials/{identity}.json"]
    (exec_start,) = d["ExecStart"]
    assert exec_start.startswith(f"{INSTALLED} run {match['service']} --rig %i ")
    assert "--credentials %d" in exec_start


def test_the_router_unit_loads_the_files_the_router_reads() -> None:
    d = directives(ROOT / "deploy" / "systemd" / "meshguard-router.service")
    loaded = {v.split(":", 1)[0] for v in d["LoadCredential"]}
    assert loaded == {credentials.USERS_FILE, "mesh.json", credentials.CA_FILE,
                      credentials.ROUTER_CERT_FILE, credentials.ROUTER_KEY_FILE}
    (exec_start,) = d["ExecStart"]
    argv = exec_start.replace("$MESHGUARD_ROUTER_ARGS", "").split()[1:]
    args = build_parser().parse_args(argv)
    assert str(args.credentials) == "%d" and args.command == "router"


HOSTS = sorted(p for p in (ROOT / "deploy" / "hosts").iterdir() if p.is_dir())


def env_file(path: Path) -> dict[str, str]:
    return {k: v[-1] for k, v in directives(path).items()}


@pytest.mark.parametrize("host", HOSTS, ids=[h.name for h in HOSTS])
def test_a_host_example_has_what_its_units_read(host: Path) -> None:
    """Each unit the host's README enables exists, finds its variables in the host's env file,
    and its identity's file is among the credentials the README says to copy there; the rig's
    TOML loads."""
    readme = (host / "README.md").read_text()
    enabled = re.findall(r"meshguard-([a-z]+)@(\w+)\.service", readme)
    assert enabled, "the README names no unit"
    copied = set(re.search(r"credentials: `([^`]+)`", readme)[1].split())  # type: ignore[index]
    for service, rig in enabled:
        assert (ROOT / "deploy" / "systemd" / f"meshguard-{service}@.service").is_file()
        env = env_file(host / f"{rig}.env")
        assert {"MESHGUARD_ROUTER", "MESHGUARD_CONFIG", f"MESHGUARD_{service.upper()}_ARGS"} \
            <= set(env)
        assert f"{credentials.identity_of(service)}.json" in copied
        assert config_mod.load(host / Path(env["MESHGUARD_CONFIG"]).name).rig == rig
        if env["MESHGUARD_ROUTER"].startswith("tls/"):
            identity = credentials.identity_of(service)
            assert {"ca.pem", f"{identity}-cert.pem", f"{identity}-key.pem"} <= copied
            assert (host / f"meshguard-{service}@.service.d" / "tls.conf").is_file()
    if "meshguard-router.service" in readme:
        assert {credentials.USERS_FILE, "mesh.json", "ca.pem", "router-cert.pem",
                "router-key.pem"} <= copied
        argv = env_file(host / "router.env")["MESHGUARD_ROUTER_ARGS"].split()
        args = build_parser().parse_args(["router", *argv])
        for endpoint in [*args.listen, *args.connect]:
            parse_endpoint(endpoint)
        assert all(e.startswith("tls/") for e in args.connect)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (no systemd on this machine)")
def test_systemd_analyze_verify_accepts_the_tls_drop_ins(tmp_path: Path) -> None:
    """The dashboard host's drop-ins, verified beside (a copy of) the unit they extend."""
    binary = Path(sys.executable).with_name("meshguard")
    for dropin in sorted((ROOT / "deploy" / "hosts").glob("*/*.service.d")):
        unit = ROOT / "deploy" / "systemd" / dropin.name.removesuffix(".d")
        (tmp_path / unit.name).write_text(unit.read_text().replace(
            INSTALLED, str(binary if binary.exists() else Path(sys.executable))))
        shutil.copytree(dropin, tmp_path / dropin.name)
        target = tmp_path / unit.name.replace("@.", "@rig1.")
        result = subprocess.run(["systemd-analyze", "verify", "--man=no", str(target)],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 0 and not result.stderr.strip(), result.stderr
