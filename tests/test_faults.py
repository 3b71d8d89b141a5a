"""Failure behaviour a user can rely on (issue 7, item 4), with real processes: a taken port,
no router, ``kill -9`` of ``meshguard up``, of each service and of the router under ``up``."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import zenoh

from meshguard.common.config import Config
from meshguard.common.transport.credentials import client_config_for
from meshguard.common.wire import keys
from meshguard.common.wire.messages import ActuatorDrive, Alert, ControlCommand, SampleBlock, decode
from meshguard.services import procs
from tests.conftest import ROOT, free_port, gone, until, up_config

T = TypeVar("T")
RIG = "rig1"
SERVICES = ("plant", "allocator", "controller", "monitor")
RESTART_S = 3.0  # a killed child is restarted, a restarted router carries data, within this
STARTUP_S = 30.0  # a service's own start-up (the monitor imports scipy.signal: ~2 s of CPU)


def run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(procs.meshguard_argv(*args), cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


class Up:
    """``meshguard up`` in the background, its stdout lines collected by a thread."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.log = tmp_path / "up.log"
        with open(self.log, "w") as log:
            self.proc = procs.start(["up", "--router", self.endpoint, "--config",
                                     up_config(tmp_path), "--no-dashboard", "--no-exporter",
                                     *args],
                                    stdout=subprocess.PIPE, stderr=log, text=True)
        self.lines: list[str] = []
        self.seen_restarts: set[int] = set()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.strip())

    def pids(self) -> dict[str, int]:
        """``<name> up: … (pid N)`` lines → name → the latest pid."""
        found = {}
        for line in list(self.lines):
            if m := re.match(r"(\w+) up: .*\(pid (\d+)\)", line):
                found[m.group(1)] = int(m.group(2))
        return found

    def restarted(self, service: str) -> int | None:
        """The pid of ``service``'s latest restart in up's log, once, or None."""
        label = service if service == "router" else f"{service} of rig {RIG}"
        found = re.findall(rf"{label} restarted \(pid (\d+)\)", self.log.read_text())
        pid = int(found[-1]) if found else None
        if pid is None or pid in self.seen_restarts:
            return None
        self.seen_restarts.add(pid)
        return pid

    def wait_up(self, names: set[str], timeout_s: float = 90.0) -> dict[str, int]:
        def ready() -> dict[str, int] | None:
            if self.proc.poll() is not None:
                raise AssertionError(f"up exited {self.proc.returncode}:\n"
                                     + self.log.read_text()[-2000:])
            pids = self.pids()
            return pids if names <= set(pids) else None
        return until(ready, timeout_s, f"{sorted(names)} up")

    def close(self) -> None:
        procs.stop([self.proc], timeout_s=30.0)
        for pid in self.pids().values():  # children left behind (the bug a test caught)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if self.proc.stdout:
            self.proc.stdout.close()


@pytest.fixture
def up_run(tmp_path: Path, own_deployment: Path) -> Iterator[Callable[..., Up]]:
    runs: list[Up] = []

    def start(*args: str) -> Up:
        runs.append(Up(tmp_path, *args))
        return runs[-1]
    yield start
    for run in runs:
        run.close()


class Traffic:
    """This test's view of the bus: decoded drives and sensor-block arrivals."""

    def __init__(self, session: zenoh.Session, rig: str) -> None:
        self.drives: list[tuple[float, ActuatorDrive]] = []
        self.blocks: list[tuple[float, int]] = []  # (arrival, rev)
        session.declare_subscriber(keys.topic(rig, keys.ACTUATOR_DRIVE), self._on_drive)
        session.declare_subscriber(keys.topic(rig, keys.SENSOR_ACCEL), self._on_block)

    def _on_drive(self, sample: zenoh.Sample) -> None:
        self.drives.append((time.monotonic(), decode(sample.payload.to_bytes(), ActuatorDrive)))

    def _on_block(self, sample: zenoh.Sample) -> None:
        block = decode(sample.payload.to_bytes(), SampleBlock)
        self.blocks.append((time.monotonic(), block.rev))

    def drives_after(self, t: float) -> list[ActuatorDrive]:
        return [d for arrived, d in list(self.drives) if arrived > t]


def service_pid(session: zenoh.Session, service: str) -> int | None:
    pids = [a.pid for a in procs.alive(session, RIG, timeout_s=0.5) if a.service == service]
    return pids[0] if len(pids) == 1 else None


# -- refusing what is not ours ---------------------------------------------------------------


@pytest.mark.parametrize("holder", ["program", "router"])
def test_up_refuses_a_taken_port(holder: str, router: str) -> None:
    """A port held by a program that is not a router (it used to hang `up`), or by another
    router (`up` used to join that bus): one line, exit 2, nothing started."""
    with socket.socket() as listener:
        if holder == "program":
            listener.bind(("127.0.0.1", 0))
            listener.listen()
            endpoint = f"tcp/127.0.0.1:{listener.getsockname()[1]}"
        else:
            endpoint = router
        proc = run_cli("up", "--router", endpoint, timeout=30)
    assert proc.returncode == 2, proc.stderr
    port = endpoint.rsplit(":", 1)[1]
    assert f"port {port} is taken" in proc.stderr
    assert "Traceback" not in proc.stderr and "router up" not in proc.stdout


def test_clients_without_a_router_say_so_and_exit() -> None:
    """No router: `status` and `run SERVICE` wait a bounded time, say where they waited, exit 1."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    service = subprocess.Popen(procs.meshguard_argv("run", "allocator", "--router", endpoint),
                               cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        status = run_cli("status", "--router", endpoint, "--timeout", "1", timeout=15)
        assert status.returncode == 1
        assert f"waiting for router at {endpoint} (up to 1 s)" in status.stderr
        assert f"no router at {endpoint} after 1 s" in status.stderr
        _, err = service.communicate(timeout=30)  # it waits 10 s (runtime.ROUTER_WAIT_S)
    finally:
        if service.poll() is None:
            service.kill()
            service.communicate()
    assert service.returncode == 1, err
    assert f"waiting for router at {endpoint}" in err
    assert f"no router at {endpoint} after 10 s" in err and "Traceback" not in err


def test_echo_without_a_router_exits_within_its_timeout() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = run_cli("echo", "sensor/accel", "--router", endpoint, "--timeout", "2", timeout=15)
    assert proc.returncode == 1
    assert f"no router at {endpoint}" in proc.stderr and "Traceback" not in proc.stderr


def test_sigint_while_waiting_for_the_router_stops_a_service() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(procs.meshguard_argv("run", "controller", "--router", endpoint),
                            cwd=ROOT, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    try:
        line = until(proc.stderr.readline, 30, "the waiting line")
        assert f"waiting for router at {endpoint}" in line
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


# -- kill -9 ---------------------------------------------------------------------------------


def test_kill_9_of_up_leaves_no_process(up_run: Callable[..., Up]) -> None:
    up = up_run("--speed", "1")
    pids = up.wait_up({"router", *SERVICES})
    up.proc.kill()
    until(lambda: all(gone(pid) for pid in pids.values()), 5.0,
          f"every child of the killed up gone ({pids})")


def check_watchdog(bus: Traffic, t_kill: float, watchdog_revs: int) -> None:
    """After the controller's death at ``t_kill``: a drive ramped to zero within
    ``watchdog_revs`` + 1 revolutions of the last commanded one, then commands again."""
    wd = until(lambda: [d for d in bus.drives_after(t_kill) if d.watchdog], 10,
               "a watchdog drive")[0]
    last = max(d.rev for _, d in bus.drives if not d.watchdog and d.rev < wd.rev)
    assert wd.rev <= last + watchdog_revs + 1
    assert np.all(wd.forces[:, -1] == 0.0)  # ramped to zero over that revolution
    until(lambda: [d for d in bus.drives_after(t_kill) if not d.watchdog and d.rev > wd.rev],
          20, "commands realised again after the controller's restart")


def test_kill_9_of_each_child_under_up(up_run: Callable[..., Up], own_deployment: Path
                                       ) -> None:
    """During a closed-loop run, kill -9 each service in turn: back within 3 s (liveliness);
    the controller killed → a zero drive within watchdog_revs + 1 revolutions, commands again
    after its restart; the router killed → restarted, data flows within 3 s of its return."""
    up = up_run("--speed", "1")
    router_pid = up.wait_up({"router", *SERVICES})["router"]
    with zenoh.open(client_config_for(own_deployment, "viewer", up.endpoint)) as session:
        bus = Traffic(session, RIG)
        until(lambda: len(bus.drives_after(0)) > 5, 30, "drives flowing")
        for service in ("allocator", "monitor", "controller", "plant"):
            old = until(lambda s=service: service_pid(session, s), 10, f"{service} token")
            os.kill(old, signal.SIGKILL)
            t_kill = time.monotonic()
            new = until(lambda s=service: up.restarted(s), RESTART_S,
                        f"{service} restarted by up after kill -9")
            t_new = time.monotonic()
            until(lambda s=service, n=new: service_pid(session, s) == n, STARTUP_S,
                  f"{service} (pid {new}) back on the bus")
            print(f"{service}: new process {t_new - t_kill:.2f} s, its token "
                  f"{time.monotonic() - t_kill:.2f} s after kill -9")
            if service == "controller":
                check_watchdog(bus, t_kill, Config().allocator.watchdog_revs)

        os.kill(router_pid, signal.SIGKILL)
        t_kill = time.monotonic()
        until(lambda: up.restarted("router"), RESTART_S, "router restarted by up")
        until(lambda: gone(router_pid), 5, "the killed router reaped")
        host, port = "127.0.0.1", int(up.endpoint.rsplit(":", 1)[1])
        until(lambda: procs.port_accepts(host, port), STARTUP_S, "the router back on its port")
        t_back = time.monotonic()
        until(lambda: [t for t, _ in list(bus.blocks) if t > t_back], RESTART_S,
              "sensor blocks flowing again after the router's return")
        until(lambda: {a.service for a in procs.alive(session, RIG, timeout_s=0.5)}
              >= set(SERVICES), RESTART_S, "every service reconnected")
        print(f"router listening {t_back - t_kill:.2f} s after kill -9, data "
              f"{min(t for t, _ in bus.blocks if t > t_back) - t_back:.2f} s later")
    assert up.proc.poll() is None
    log = up.log.read_text()
    assert "controller of rig rig1 died (killed by SIGKILL); restarting" in log
    assert "router died (killed by SIGKILL); restarting" in log


def test_a_second_ctrl_c_forces() -> None:
    """The first SIGINT asks for a graceful stop; a second one runs the force action (``up``:
    SIGKILL every child) and exits 130 at once."""
    script = ("import time\n"
              "from meshguard.services.runtime import graceful_stop\n"
              "with graceful_stop(on_force=lambda: print('forced', flush=True)) as stop:\n"
              "    print('running', flush=True)\n"
              "    stop.wait()\n"
              "    print('stopping', flush=True)\n"
              "    time.sleep(60)  # a slow shutdown\n")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None
    try:
        assert proc.stdout.readline().strip() == "running"
        proc.send_signal(signal.SIGINT)
        assert proc.stdout.readline().strip() == "stopping"
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 130
        assert proc.stdout.read().strip() == "forced"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()


# -- the viewer identity against the real services -------------------------------------------


def test_a_viewer_cannot_move_the_actuators_of_up(up_run: Callable[..., Up],
                                                  own_deployment: Path
                                                  ) -> None:
    """Under ``up`` (control off: every real drive is zero), the viewer identity puts valid
    drives of 500 N at the mesh order, a 900 N command and an ALARM alert, each as a
    restarted publisher (seq 0). The router drops them: no drive but zeros is ever seen (what
    the viewer hears, the plant hears: the router routes both alike), the allocator never
    realises the command, no forged alert is heard or stored. The viewer still hears every
    topic (the positive control)."""
    up = up_run("--speed", "1", "--control", "off")
    up.wait_up({"router", *SERVICES})
    spr, order = Config().gear.samples_per_rev, Config().gear.teeth
    with zenoh.open(client_config_for(own_deployment, "viewer", up.endpoint)) as session, \
            zenoh.open(client_config_for(own_deployment, "viewer", up.endpoint)) as forger:
        bus = Traffic(session, RIG)
        alerts: list[str] = []
        session.declare_subscriber(keys.topic(RIG, keys.MONITOR_ALERTS),
                                   lambda s: alerts.append(s.payload.to_bytes().decode(
                                       errors="replace")))
        until(lambda: len(bus.drives_after(0)) > 5 and len(bus.blocks) > 5, 30,
              "drives and blocks")
        now = max(rev for _, rev in bus.blocks)
        k = np.arange(spr)
        forces = np.tile(500.0 * np.cos(2 * np.pi * order * k / spr), (3, 1))
        for seq, rev in enumerate(range(now + 2, now + 12)):
            forger.put(keys.topic(RIG, keys.ACTUATOR_DRIVE), ActuatorDrive(
                rig=RIG, seq=seq, rev=rev, forces=forces, command_seq=-1).encode())
        forger.put(keys.topic(RIG, keys.CONTROL_COMMAND), ControlCommand(
            rig=RIG, seq=0, apply_from_rev=now + 2, orders=(order,), w_n=np.array([900.0]),
            v_n=np.array([0.0]), mode="fixed").encode())
        forger.put(keys.topic(RIG, keys.MONITOR_ALERTS), Alert(
            rig=RIG, seq=0, id="rig1:forged", kind="tooth_fault", severity="alarm",
            rev=now, message="forged", evidence={}).encode())
        until(lambda: max(rev for _, rev in bus.blocks) > now + 14, 30,
              "the plant past the forged revolutions")
    drives = bus.drives_after(0)
    assert {d.rev for d in drives} >= set(range(now + 2, now + 12))
    assert all(np.abs(d.forces).max() == 0.0 for d in drives)
    assert not any("forged" in a for a in alerts)
    stored = run_cli("alerts", "--history", "--json", "--router", up.endpoint, timeout=30)
    assert stored.returncode == 0, stored.stderr
    assert "forged" not in stored.stdout
