"""The command line as a user meets it: help, errors without tracebacks, sim output, echo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from meshguard.services.cli import main
from tests.conftest import ROOT, Spawn, until


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "meshguard.services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args", [[], ["sim"], ["run"], ["run", "plant"], ["echo"],
                                  ["router"]])
def test_every_command_has_help(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([*args, "--help"])
    assert info.value.code == 0
    assert "usage: meshguard" in capsys.readouterr().out


def test_sim_json_summary() -> None:
    proc = run_cli("sim", "--scenario", "healthy", "--revs", "4", "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["dominant_order"] == 16
    assert set(info["accel_amplitude_m_per_s2"]) == {"16", "32", "48"}
    assert info["accel_amplitude_m_per_s2"]["16"] == pytest.approx(0.214, rel=1e-2)


def test_sim_ideal_writes_npz(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.npz"
    assert main(["sim", "--revs", "3", "--control", "ideal", "--out", str(out)]) == 0
    assert "saved" in capsys.readouterr().out
    data = np.load(out)
    assert set(data.files) == {"t", "theta", "x", "accel", "stiffness", "secondary_force",
                               "sensors", "fs", "samples_per_rev"}
    assert data["sensors"].shape == (3, 3 * 512)
    assert float(data["fs"]) == 5120.0 and int(data["samples_per_rev"]) == 512
    assert np.abs(data["accel"][-512:]).max() < 1e-9


@pytest.mark.parametrize(("args", "message"), [
    (["sim", "--noise", "-1"], "sensors.noise_rms_m_per_s2 = -1.0: allowed range"),
    (["sim", "--config", "/nonexistent.toml"], "cannot read config file"),
    (["echo", "sensor/accel", "--rig", "Bad!"], "rig id 'Bad!'"),
    (["status", "--router", "garbage"], "endpoint 'garbage': expected PROTOCOL/HOST:PORT"),
    (["echo", "sensor/accel", "--router", "tcp/127.0.0.1"], "missing :PORT"),
    (["run", "plant", "--router", "tcp/127.0.0.1:99999"], "port '99999' is not in 1–65535"),
    (["router", "--listen", "udp/127.0.0.1:7447"], "PROTOCOL one of tcp, tls"),
    (["up", "--router", "tcp/no host:7447"], "'no host' is not a host name"),
    (["status", "--timeout", "-1"], "'-1': must be a finite number of seconds > 0"),
    (["echo", "sensor/accel", "--timeout", "-3"], "must be a finite number of seconds > 0"),
    (["alerts", "--history", "--timeout", "0"], "must be a finite number of seconds > 0"),
    (["sim", "--out", "/missing/dir/x.npz"], "--out /missing/dir/x.npz: no directory"),
    (["up", "--rigs", "0"], "--rigs = 0: allowed range is [1, 1000]"),
    (["run", "plant", "--speed", "-1"], "--speed = -1.0: allowed range is [0.0, 10000.0]"),
    (["run", "plant", "--speed", "nan"], "--speed = nan: allowed range"),
    (["sim", "--revs", "0"], "--revs = 0: allowed range is [1, 1000000000]"),
    (["up", "--rigs", "2", "--rig", "bench"], "not with --rig"),
    (["up", "--source", "csv:x.csv", "--revs", "5", "--seed", "0"],
     "--seed, --revs: options of the simulated plant, not of --source"),
    (["up", "--dashboard-port", "70000"], "--dashboard-port 70000: a TCP port"),
])
def test_bad_input_exits_2_with_a_message(args: list[str], message: str) -> None:
    proc = run_cli(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr and ".rs:" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()[-1]) < 300  # one line says it


def test_a_bad_endpoint_in_the_config_file_exits_2(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[bus]\nrouter_endpoint = "tcp/127.0.0.1"\n')
    for args in (["up"], ["status"]):
        proc = run_cli(*args, "--config", str(path), timeout=30)
        assert proc.returncode == 2, proc.stderr
        assert "missing :PORT" in proc.stderr and "Traceback" not in proc.stderr


def test_ps_shows_what_runs(router: str, spawn: Spawn) -> None:
    """A service's process title is ``meshguard <service> <rig>``, not ``python -m ...``."""
    plant = spawn("run", "plant", "--router", router, "--rig", "bench-2")
    cmdline = Path(f"/proc/{plant.pid}/cmdline")
    shown = until(lambda: cmdline.read_bytes().replace(b"\0", b" ").strip().decode()
                  if b"python" not in cmdline.read_bytes() else "", 30, "the process title")
    assert shown == "meshguard plant bench-2"


def test_echo_prints_json_lines(router: str, spawn: Spawn) -> None:
    spawn("run", "plant", "--router", router)
    proc = run_cli("echo", "sensor/accel", "--router", router, "--count", "3", "--timeout", "30")
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == 3
    assert lines[0]["key"] == "meshguard/rig1/sensor/accel"
    assert lines[0]["type"] == "sample_block"
    assert lines[0]["samples"]["shape"] == [3, 64]
    assert [line["seq"] for line in lines] == list(range(lines[0]["seq"], lines[0]["seq"] + 3))


def test_echo_times_out_with_exit_1(router: str) -> None:
    proc = run_cli("echo", "sensor/accel", "--router", router, "--count", "1", "--timeout", "1")
    assert proc.returncode == 1
    assert "timeout" in proc.stderr
