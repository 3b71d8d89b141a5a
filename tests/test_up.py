"""``meshguard up`` and ``meshguard status`` as a user runs them."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from meshguard.services import procs
from meshguard.services.up import RestartPolicy
from tests.conftest import ROOT, free_port, gone
from tests.conftest import up_config as config

SERVICES = {"router", "plant", "allocator", "controller", "monitor"}


def meshguard(*args: str) -> list[str]:
    return [sys.executable, "-m", "meshguard.services.cli", *args]


def pids_from(lines: list[str]) -> dict[str, int]:
    """``<service> up: … (pid N)`` lines → service → pid."""
    found = {}
    for line in lines:
        m = re.match(r"(\w+) up: .*\(pid (\d+)\)", line)
        if m:
            found[m.group(1)] = int(m.group(2))
    return found


@pytest.mark.usefixtures("own_deployment")
def test_up_runs_every_service_and_exits_0_after_revs(tmp_path: Path) -> None:
    router = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(meshguard("up", "--router", router, "--config", config(tmp_path),
                                    "--no-dashboard", "--no-exporter", "--lockstep",
                                    "--speed", "0", "--revs", "30",
                                    "--scenario", "cracked", "--fault-onset-rev", "20"),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    pids = pids_from(proc.stdout.splitlines())
    assert set(pids) == SERVICES, proc.stdout
    assert all(gone(pid) for pid in pids.values())
    assert "plant of rig rig1 finished its revolutions" in proc.stderr
    assert "drained; stopping every service" in proc.stderr
    # the monitor ran in the loop (it learns over revolutions 1–16: 10 of them, the start-up
    # ringing and the adaptive transients left out, so the crack comes after)
    assert "tooth_fault rev 20" in proc.stderr


@pytest.mark.usefixtures("own_deployment")
def test_status_lists_live_services_and_sigterm_stops_everything(tmp_path: Path) -> None:
    router = f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(meshguard("up", "--router", router, "--config", config(tmp_path),
                                    "--no-dashboard", "--no-exporter", "--rig", "bench-7",
                                    "--speed", "1"),
                          cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 60
        while set(pids_from(lines)) != SERVICES and time.monotonic() < deadline:
            line = up.stdout.readline() if up.stdout else ""
            if line:
                lines.append(line.strip())
        pids = pids_from(lines)
        assert set(pids) == SERVICES, lines
        status = subprocess.run(meshguard("status", "--router", router, "--json"), cwd=ROOT,
                                capture_output=True, text=True, timeout=30)
        assert status.returncode == 0, status.stderr
        rows = json.loads(status.stdout)
        assert {(r["rig"], r["service"], r["pid"]) for r in rows} == {
            ("bench-7", s, pids[s]) for s in SERVICES - {"router"}}
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) == 0
        assert all(gone(pid) for pid in pids.values())
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
        if up.stdout:
            up.stdout.close()


def test_status_without_a_router_says_so() -> None:
    proc = subprocess.run(meshguard("status", "--router", f"tcp/127.0.0.1:{free_port()}",
                                    "--timeout", "1"), cwd=ROOT, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 1
    assert "no router at" in proc.stderr and "Traceback" not in proc.stderr


def test_restart_policy_backs_off_exponentially_and_never_gives_up() -> None:
    policy = RestartPolicy(initial_s=0.25, max_s=2.0, stable_s=60.0)
    deaths, delays = 0, []
    for _ in range(1000):  # a child that dies at once, for ever
        delay, deaths = policy.next(deaths, uptime_s=0.1)
        delays.append(delay)
    assert delays[:6] == [0.25, 0.5, 1.0, 2.0, 2.0, 2.0] and set(delays[6:]) == {2.0}
    assert deaths == 1000
    assert policy.next(deaths, uptime_s=60.0) == (0.25, 1)  # it ran a minute: afresh
    assert policy.next(3, uptime_s=59.9) == (2.0, 4)


@pytest.mark.usefixtures("own_deployment")
def test_up_rigs_2_runs_both_and_alerts_follow_every_rig(tmp_path: Path) -> None:
    """``up --rigs 2``: one router, a plant/allocator/controller/monitor set per rig, and one
    dashboard and one exporter for the run (their URLs printed), listed by ``status``;
    ``alerts --rig '*'`` prints the alerts of both; the exporter serves both rigs."""
    router = f"tcp/127.0.0.1:{free_port()}"
    dashboard, exporter = free_port(), free_port()
    up = procs.start(["up", "--router", router, "--config", config(tmp_path), "--rigs", "2",
                      "--speed", "1", "--scenario", "cracked", "--fault-onset-rev", "40",
                      "--dashboard-port", str(dashboard), "--exporter-port", str(exporter)],
                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    follower = None
    urls = {f"dashboard up: http://127.0.0.1:{dashboard}/",
            f"exporter up: http://127.0.0.1:{exporter}/metrics"}
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 120
        while not (sum(" up: rig " in line for line in lines) == 8
                   and urls <= {line.split(" (pid")[0] for line in lines}) \
                and time.monotonic() < deadline:
            line = up.stdout.readline() if up.stdout else ""
            if line:
                lines.append(line.strip())
        assert urls <= {line.split(" (pid")[0] for line in lines}, lines
        follower = procs.start(["alerts", "--router", router, "--rig", "*"],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        status = subprocess.run(meshguard("status", "--router", router, "--json"), cwd=ROOT,
                                capture_output=True, text=True, timeout=30)
        assert status.returncode == 0, status.stderr
        found = [(r["rig"], r["service"]) for r in json.loads(status.stdout)]
        assert sorted(found) == sorted([(rig, s) for rig in ("rig1", "rig2")
                                        for s in SERVICES - {"router"}]
                                       + [("rig1", "dashboard"), ("rig1", "exporter")])
        seen: set[str] = set()
        deadline = time.monotonic() + 90
        while seen != {"rig1", "rig2"} and time.monotonic() < deadline:
            line = follower.stdout.readline() if follower.stdout else ""
            if m := re.match(r"\[(rig\d) rev \d+\] ALARM tooth_fault", line):
                seen.add(m.group(1))
        assert seen == {"rig1", "rig2"}
        with urllib.request.urlopen(f"http://127.0.0.1:{exporter}/metrics", timeout=10) as r:
            metrics = r.read().decode()
        assert 'rig="rig1"' in metrics and 'rig="rig2"' in metrics
    finally:
        procs.stop([p for p in (follower, up) if p is not None], timeout_s=30)
        for p in (follower, up):
            if p is not None and p.stdout:
                p.stdout.close()


@pytest.mark.usefixtures("own_deployment")
def test_up_source_replays_a_recording_through_every_service_and_exits_0(
        tmp_path: Path) -> None:
    """``up --source``: the DAQ bridge in place of the plant; the end of the replay ends the
    run once the others drained (exit 0); a source the bridge refuses ends it with exit 2."""
    spr, shaft_hz, revs = 512, 10.0, 20
    theta = 2 * np.pi * np.arange(spr * revs) / spr
    rows = np.stack([np.cos(16 * theta + phase) for phase in (0.0, 0.1, 0.2)], axis=1)
    csv = tmp_path / "bench.csv"
    np.savetxt(csv, rows, delimiter=",", header="accel0,accel1,accel2", comments="")
    router = f"tcp/127.0.0.1:{free_port()}"
    source = ["--source", f"csv:{csv}", "--fs-hz", str(spr * shaft_hz), "--order-tracking",
              "none", "--shaft-rpm", str(60 * shaft_hz), "--speed", "0"]
    args = ["up", "--router", router, "--config", config(tmp_path), "--no-dashboard",
            "--no-exporter", "--control", "off"]
    done = subprocess.run(meshguard(*args, *source), cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    pids = pids_from(done.stdout.splitlines())
    assert set(pids) == SERVICES - {"plant"} | {"daq"}, done.stdout
    assert all(gone(pid) for pid in pids.values())
    assert "daq of rig rig1 finished its source" in done.stderr
    assert "drained; stopping every service" in done.stderr
    source[1] = f"csv:{tmp_path / 'missing.csv'}"
    refused = subprocess.run(meshguard(*args, *source), cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
    assert refused.returncode == 2, refused.stderr[-2000:]
    assert "missing.csv" in refused.stderr and "not restarting it" in refused.stderr


@pytest.mark.usefixtures("own_deployment")
def test_a_second_run_on_the_stored_baseline_raises_no_false_alarm(tmp_path: Path) -> None:
    """The second ``up`` on the same data directory judges from revolution 1 with the first
    run's stored baseline (said in its log): the plant's start-up ringing at revolution 0
    used to raise a false tooth_fault ALARM "around 0°"."""
    runs = []
    for _ in range(2):
        done = subprocess.run(meshguard(
            "up", "--router", f"tcp/127.0.0.1:{free_port()}", "--config", config(tmp_path),
            "--no-dashboard", "--no-exporter", "--lockstep", "--speed", "0", "--revs", "25"),
            cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(done.stderr)
    assert "tooth-fault baseline: the store's, from an earlier run" in runs[1]
    assert "tooth_fault" not in runs[1]
