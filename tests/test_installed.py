"""MeshGuard as a user installs and runs it: a wheel installed (not editable) into a fresh
virtual environment, started from directories of the user's own that hold decoy ``common/`` and
``services/`` packages, with relative paths everywhere.

The fresh environment takes its third-party packages from this test environment (a path entry,
so nothing is downloaded and this environment's editable MeshGuard is not loaded); MeshGuard
itself comes only from the wheel. One wheel and one environment serve every test here.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import site
import socket
import sqlite3
import subprocess
import sys
import time
import venv
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, free_port, gone

DECOY = 'raise ImportError("a decoy package of the user\'s: MeshGuard must never import it")\n'
BUILD_IGNORE = shutil.ignore_patterns(".git", ".venv*", "build", "*.egg-info", "__pycache__",
                                      "var", "mutants", ".*_cache", ".hypothesis")


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The ``bin/`` of a fresh venv with the wheel built from a clean copy of this tree."""
    work = tmp_path_factory.mktemp("installed")
    source = work / "source"
    shutil.copytree(ROOT, source, symlinks=True, ignore=BUILD_IGNORE)
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
                            "--disable-pip-version-check", "-w", str(work / "wheel"),
                            str(source)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-3000:]
    wheel, = (work / "wheel").glob("meshguard-*.whl")
    env = work / "venv"
    venv.EnvBuilder(with_pip=False).create(env)
    purelib = next((env / "lib").glob("python3*/site-packages"))
    (purelib / "borrowed-dependencies.pth").write_text(
        "\n".join(p for p in site.getsitepackages()) + "\n")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(env / "bin/python"),
                              "install", "--no-deps", "-q", "--disable-pip-version-check",
                              str(wheel)], capture_output=True, text=True, timeout=300)
    if "no such option: --python" in install.stderr:  # pip < 22.3: install with the target's
        install = subprocess.run([str(env / "bin/python"), "-m", "pip", "install", "--no-deps",
                                  "-q", str(wheel)], capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stderr[-3000:]
    yield env / "bin"


def user_dir(base: Path, name: str) -> Path:
    """An empty directory of the user's, with decoy ``common`` and ``services`` packages."""
    home = base / name
    for decoy in ("common", "services"):
        (home / decoy).mkdir(parents=True)
        (home / decoy / "__init__.py").write_text(DECOY)
    return home


def site_packages_files(bin_dir: Path) -> set[str]:
    lib = next((bin_dir.parent / "lib").glob("python3*/site-packages"))
    return {str(p.relative_to(lib)) for p in lib.rglob("*")}


def clean_env() -> dict[str, str]:
    """The user's environment: no PYTHONPATH, no MeshGuard variables of this test run."""
    return {k: v for k, v in os.environ.items()
            if k != "PYTHONPATH" and not k.startswith("MESHGUARD_")}


def meshguard(bin_dir: Path, cwd: Path, *args: str, timeout: float = 120
              ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(bin_dir / "meshguard"), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env=clean_env())


def until_alarm(bin_dir: Path, cwd: Path, router: str, timeout_s: float = 90
                ) -> subprocess.CompletedProcess[str]:
    """``meshguard alerts --history`` until it lists a tooth_fault alarm (or the time is up)."""
    deadline = time.monotonic() + timeout_s
    while True:
        found = meshguard(bin_dir, cwd, "alerts", "--history", "--router", router,
                          "--timeout", "2", timeout=60)
        if "tooth_fault" in found.stdout or time.monotonic() > deadline:
            return found


def write_cracked_csv(bin_dir: Path, cwd: Path, name: str) -> None:
    """A cracked gear's three accelerometers (the wheel's own ``sim``) as ``cwd/name``."""
    sim = meshguard(bin_dir, cwd, "sim", "--scenario", "cracked", "--fault-onset-rev", "30",
                    "--revs", "90", "--noise", "0.01", "--out", "sim.npz")
    assert sim.returncode == 0, sim.stderr
    with np.load(cwd / "sim.npz") as run:
        sensors = run["sensors"]
    np.savetxt(cwd / name, sensors.T, delimiter=",", header="a1,a2,a3", comments="")


def test_installed_wheel_runs_from_a_foreign_directory(installed: Path, tmp_path: Path) -> None:
    before = site_packages_files(installed)
    home = user_dir(tmp_path, "user-a")
    (home / "conf").mkdir()
    (home / "conf" / "rig.toml").write_text('[monitor]\ndata_dir = "stores/alerts"\n')
    router = f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(
        [str(installed / "meshguard"), "up", "--config", "conf/rig.toml", "--router", router,
         "--no-dashboard", "--no-exporter", "--speed", "10", "--scenario", "cracked",
         "--fault-onset-rev", "40"],
        cwd=home, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env())
    try:
        history = until_alarm(installed, home, router)
        assert "tooth_fault" in history.stdout, (history.stdout, history.stderr)
    finally:
        up.send_signal(signal.SIGTERM)
        out, err = up.communicate(timeout=60)
    assert up.returncode == 0, err[-3000:]
    assert f"state: {home / 'var' / 'meshguard'}" in out
    assert (home / "var" / "meshguard" / "credentials" / "viewer.json").is_file()
    store = home / "stores" / "alerts" / "alerts.sqlite"
    assert store.is_file(), sorted(str(p) for p in home.rglob("*"))
    assert f"alerts in {store}" in err  # the monitor logs absolute paths
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", out)]
    assert pids and all(gone(pid) for pid in pids)

    write_cracked_csv(installed, home, "run.csv")
    replay = meshguard(installed, home, "up", "--config", "conf/rig.toml", "--router", router,
                       "--no-dashboard", "--no-exporter", "--source", "csv:run.csv",
                       "--fs-hz", "5120", "--mesh-order", "16", "--shaft-rpm", "600",
                       "--order-tracking", "none", "--control", "off", "--speed", "0",
                       timeout=300)
    assert replay.returncode == 0, replay.stderr[-3000:]
    assert "daq of rig rig1 finished its source" in replay.stderr
    assert site_packages_files(installed) == before  # nothing written into site-packages

    # a second deployment in another directory shares nothing with the first
    other = user_dir(tmp_path, "user-b")
    again = meshguard(installed, other, "up", "--router", router, "--no-dashboard",
                      "--no-exporter", "--lockstep", "--speed", "0", "--revs", "30",
                      timeout=180)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "learned in this run" in again.stderr and "from an earlier run" not in again.stderr
    with sqlite3.connect(other / "var" / "meshguard" / "alerts.sqlite") as db:
        assert db.execute("SELECT COUNT(*) FROM alerts").fetchone() == (0,)


def test_installed_router_and_help_need_no_checkout(installed: Path, tmp_path: Path) -> None:
    home = user_dir(tmp_path, "user-c")
    where = subprocess.run([str(installed / "python"), "-c", "import meshguard.services.cli as m;"
                            " print(m.__file__)"], cwd=home, capture_output=True, text=True,
                           timeout=60, env=clean_env())
    assert where.stdout.startswith(str(installed.parent / "lib")), where  # the wheel's copy
    top = {p.split("/")[0] for p in site_packages_files(installed)}
    assert not top & {"common", "services", "deploy"}, top  # one import package: meshguard
    for command in ("up", "router", "status", "alerts", "echo", "notify", "record"):
        shown = meshguard(installed, home, command, "--help", timeout=60)
        assert shown.returncode == 0 and "--state-dir" in shown.stdout, (command, shown.stderr)
    made = meshguard(installed, home, "credentials", "init", "creds")
    assert made.returncode == 0, made.stderr
    port = free_port()
    # the access-control policy comes from the package (deploy/router.json5 as package data)
    router = subprocess.Popen([str(installed / "meshguard"), "router", "--listen",
                               f"tcp/127.0.0.1:{port}", "--credentials", "creds"], cwd=home,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=clean_env())
    try:
        deadline = time.monotonic() + 30
        listening = False
        while not listening and time.monotonic() < deadline and router.poll() is None:
            with socket.socket() as probe:
                listening = probe.connect_ex(("127.0.0.1", port)) == 0
        assert listening, router.communicate(timeout=10)[1] if router.poll() is not None \
            else f"nothing listens on {port}"
    finally:
        router.send_signal(signal.SIGTERM)
        router.communicate(timeout=30)
    assert router.returncode == 0
