"""Issue 15's monitor and sensor-node halves with real processes over a real router: a second
sensor stream on the same indices (one ``sensor_conflict`` alarm, raised and cleared, no
tooth fault, zero drive meanwhile), forged commands of 10⁷ N from the controller identity
(``actuator_saturation``, no tooth fault), and a restarted plant that ignores (and counts) a
drive addressed to its previous incarnation's stream.

The services run as processes (``meshguard run …``) on a paced plant; the test process
records what they publish as a viewer and forges as the identity the router lets put the key
(tests/forged.py)."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    Alert,
    AllocatorState,
    ControlCommand,
    ControllerState,
    Health,
    Message,
    Metrics,
    SampleBlock,
    decode,
    new_epoch,
)
from tests.closed_loop import toml
from tests.conftest import SessionAs, Spawn, until, wait_alive
from tests.forged import Forger, Mirror

RIG = "rig1"
SPR = 512
TIMEOUT_S = 60.0


@dataclass
class Heard:
    """Everything the test process hears of the rig, in arrival order (``blocks``: the
    latest of each stream epoch)."""

    inbox: Inbox = field(default_factory=lambda: Inbox("test", maxsize=200_000))
    alerts: list[Alert] = field(default_factory=list)
    metrics: dict[int, Metrics] = field(default_factory=dict)
    controller: list[ControllerState] = field(default_factory=list)
    allocator: list[AllocatorState] = field(default_factory=list)
    drives: list[ActuatorDrive] = field(default_factory=list)
    blocks: dict[int, SampleBlock] = field(default_factory=dict)
    samples: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    """(epoch, first_index) → the block's samples."""

    def collect(self) -> Heard:
        for item in self.inbox.drain():
            msg: Message | None
            if item.key.endswith(keys.SENSOR_ACCEL):
                block = self.inbox.decode(item, SampleBlock, check_seq=False)
                if block is not None:
                    self.blocks[block.epoch] = block
                    self.samples[block.epoch, block.first_index] = block.samples
                continue
            msg = self.inbox.decode_one_of(item, (Alert, Metrics, ControllerState,
                                                  AllocatorState, ActuatorDrive))
            if isinstance(msg, Alert):
                self.alerts.append(msg)
            elif isinstance(msg, Metrics):
                self.metrics[msg.rev] = msg
            elif isinstance(msg, ControllerState):
                self.controller.append(msg)
            elif isinstance(msg, AllocatorState):
                self.allocator.append(msg)
            elif isinstance(msg, ActuatorDrive):
                self.drives.append(msg)
        return self

    def wait(self, what: str, predicate: Callable[[Heard], Any],
             timeout_s: float = TIMEOUT_S) -> Any:
        return until(lambda: predicate(self.collect()), timeout_s, lambda: (
            f"{what} (monitor's latest rev {max(self.metrics, default=None)}, alerts "
            f"{[(a.kind, a.rev, a.cleared) for a in self.alerts]})"), interval_s=0.05)

    def kinds(self, kind: str) -> list[Alert]:
        return [a for a in self.alerts if a.kind == kind]

    def rev(self, epoch: int) -> int:
        """The latest revolution heard of stream ``epoch``."""
        return self.blocks[epoch].first_index // SPR


@pytest.fixture
def heard(client: zenoh.Session) -> Heard:
    rec = Heard()
    for topic in ("monitor/**", keys.CONTROL_STATE, keys.ACTUATOR_DRIVE, keys.SENSOR_ACCEL):
        client.declare_subscriber(keys.topic(RIG, topic), rec.inbox.callback)
    return rec


def health(session: zenoh.Session, service: str) -> dict[str, float]:
    replies = [r.ok for r in session.get(keys.health(RIG, service), timeout=5.0)
               if r.ok is not None]
    assert replies, f"no health reply from {service}"
    return decode(replies[0].payload.to_bytes(), Health).counters


def start(spawn: Spawn, router: str, client: zenoh.Session, tmp_path: Path,
          config: dict[str, dict[str, object]]) -> Callable[[], subprocess.Popen[str]]:
    """Start monitor, allocator and controller; return what starts a plant paced at real
    time (10 revolutions per second)."""
    path = tmp_path / "conflict.toml"
    path.write_text(toml({**config, "monitor": {"data_dir": str(tmp_path / "data")}}))
    common = ("--router", router, "--config", str(path))
    for service in ("monitor", "allocator", "controller"):
        spawn("run", service, *common)
    wait_alive(client, RIG, "monitor")
    return lambda: spawn("run", "plant", *common, "--speed", "1")


def judging(h: Heard, from_rev: int) -> bool:
    """The monitor judges tooth faults (its baseline is learned) from ``from_rev`` on."""
    return any(rev >= from_rev and "residual_ratio" in m.values and not
               m.values["control_transient"] for rev, m in h.metrics.items())


@pytest.mark.timeout(180)
def test_a_second_stream_is_one_sensor_conflict_alarm_and_no_tooth_fault(
        router: str, spawn: Spawn, tmp_path: Path, heard: Heard, client: zenoh.Session,
        session_as: SessionAs) -> None:
    """The measured failure: a second stream on the same indices (the sensor identity, 5 s)
    cost the monitor 3 136 stream restarts, a sensor_gap of 773 lost and a false tooth_fault
    (tooth 0, 65.9×). Now: one sensor_conflict alarm, cleared once the second stream has
    stopped; no tooth fault, no lost revolution; zero drive meanwhile."""
    start(spawn, router, client, tmp_path,
          {"controller": {"control_start_rev": 5}, "sensors": {"noise_rms_m_per_s2": 0.05}})()
    heard.wait("the loop converged and the monitor judging", lambda h: judging(h, 40))
    stream = heard.controller[-1].stream_epoch
    with Mirror(Forger(session_as("plant")), client, stream) as mirror:
        raised = heard.wait("a sensor_conflict alarm", lambda h: h.kinds("sensor_conflict"))[0]
        heard.wait("20 revolutions of the conflict",
                   lambda h: h.rev(stream) >= raised.rev + 20)
        sent = mirror.sent
    stopped = heard.rev(stream)
    cleared = heard.wait("the alarm cleared", lambda h: [
        a for a in h.kinds("sensor_conflict") if a.cleared])[0]
    heard.wait("20 revolutions more", lambda h: max(h.metrics) >= cleared.rev + 20)
    conflict = heard.kinds("sensor_conflict")
    print(f"a second stream of {sent} blocks until rev {stopped}: alarm at rev {raised.rev}, "
          f"cleared at rev {cleared.rev}; alerts {[(a.kind, a.rev) for a in heard.alerts]}")
    assert [(a.severity, a.cleared) for a in conflict] == [("alarm", False), ("info", True)]
    assert stopped < cleared.rev <= stopped + 15
    assert heard.kinds("tooth_fault") == [] and heard.kinds("sensor_gap") == []
    during = [m for rev, m in heard.metrics.items() if raised.rev <= rev < cleared.rev]
    assert len(during) >= 0.9 * (cleared.rev - raised.rev)  # metrics are DROP: one may be lost
    assert all(m.values["suspended_sensor_conflict"] == 1.0 for m in during)
    zeroed = [d for d in heard.drives if raised.rev + 3 <= d.rev <= stopped]
    assert zeroed and all(np.abs(d.forces).max() == 0.0 for d in zeroed)
    assert all(s.sensor_conflict and s.mode == "safe" for s in heard.controller
               if raised.rev + 3 <= s.rev <= stopped)
    c = health(client, "monitor")
    assert c["stream_restarts"] == 0 and c["sensor_conflicts"] == 1, c
    assert c["other_stream_blocks"] >= 0.9 * sent, c


@pytest.mark.timeout(180)
def test_forged_commands_of_ten_meganewtons_saturate_and_raise_no_tooth_fault(
        router: str, spawn: Spawn, tmp_path: Path, heard: Heard, client: zenoh.Session,
        session_as: SessionAs) -> None:
    """The measured failure: commands of 10⁷ N from the controller identity were clipped to
    1 000 N (actuator_saturation), but a false tooth_fault (10 080×) followed. Now the
    monitor does not judge while the drive is clipped, counts the drive's step back as a
    control transient, and the healthy gear raises no tooth fault (control off)."""
    start(spawn, router, client, tmp_path, {"controller": {"mode": "off"}})()
    heard.wait("the monitor judging", lambda h: judging(h, 20))
    stream = heard.controller[-1].stream_epoch
    forger = Forger(session_as("controller"), topic=keys.CONTROL_COMMAND)
    epoch, base = new_epoch(), heard.rev(stream)
    forged = 5
    for k in range(forged):
        heard.wait(f"revolution {base + k}", lambda h, k=k: h.rev(stream) >= base + k)
        forger.put(ControlCommand(rig=RIG, epoch=epoch, seq=k, apply_from_rev=base + k + 3,
                                  orders=(16,), w_n=np.array([1e7]), v_n=np.zeros(1),
                                  mode="adaptive", stream_epoch=stream))
    last = base + forged - 1 + 3
    heard.wait("the saturation cleared", lambda h: [
        a for a in h.kinds("actuator_saturation") if a.cleared])
    heard.wait("30 revolutions past the forged ones", lambda h: max(h.metrics) >= last + 30)
    clipped = sorted({a.rev for a in heard.allocator if a.clipped})
    print(f"forged commands for revs {base + 3}–{last}: clipped drives {clipped}; alerts "
          f"{[(a.kind, a.rev, a.cleared) for a in heard.alerts]}")
    assert clipped and set(clipped) <= set(range(base + 3, last + 2))
    assert 0 < max(a.peak_force_n for a in heard.allocator) <= 1000.0  # the force limit
    saturation = heard.kinds("actuator_saturation")
    assert [a.cleared for a in saturation] == [False, True]
    assert heard.kinds("tooth_fault") == []
    suspended = {rev for rev, m in heard.metrics.items()
                 if m.values.get("suspended_actuator_saturation") == 1.0}
    assert set(clipped) <= suspended
    judged = [rev for rev, m in heard.metrics.items() if rev > last + 5
              and not m.values["suspended_actuator_saturation"]
              and not m.values["control_transient"]]
    assert len(judged) >= 20  # it judges again afterwards


@pytest.mark.timeout(120)
def test_a_restarted_plant_ignores_and_counts_drives_for_the_old_stream(
        router: str, spawn: Spawn, heard: Heard, client: zenoh.Session,
        session_as: SessionAs) -> None:
    """A plant killed (-9) and started again; drives of 500 N addressed to its coming
    revolutions, but in the old plant's stream, are rejected (``stream``, counted) and move
    nothing: its blocks are those of the undriven gear; the same drives in its own stream
    move it (the check can fail)."""
    plant = spawn("run", "plant", "--router", router, "--speed", "1")
    old = heard.wait("the first plant's blocks", lambda h: next(iter(h.blocks), None))
    plant.kill()
    plant.wait(timeout=10)
    spawn("run", "plant", "--router", router, "--speed", "1")
    new = heard.wait("the new plant's blocks", lambda h: next(
        (e for e in h.blocks if e != old and h.rev(e) >= 3), None))
    forger = Forger(session_as("allocator"), topic=keys.ACTUATOR_DRIVE)
    theta = 2 * np.pi * np.arange(SPR) / SPR
    forces = np.stack([500.0 * np.cos(16 * theta)] * 3)
    base = heard.rev(new) + 3
    for seq, (stream, rev) in enumerate([(old, base), (old, base + 1), (new, base + 3)]):
        forger.put(ActuatorDrive(rig=RIG, epoch=1, seq=seq, rev=rev, forces=forces,
                                 command_seq=-1, stream_epoch=stream))
    heard.wait("the drives' revolutions heard", lambda h: h.rev(new) >= base + 4)

    def rms(rev: int) -> float:
        return float(np.sqrt(np.mean(np.concatenate(
            [heard.samples[new, rev * SPR + k] for k in range(0, SPR, 64)], axis=1) ** 2)))

    undriven = rms(base - 1)
    print(f"rms of the new plant's revolutions {base - 1}–{base + 3}: "
          f"{[round(rms(r), 3) for r in range(base - 1, base + 4)]} m/s²")
    assert rms(base) == pytest.approx(undriven, rel=1e-6)
    assert rms(base + 1) == pytest.approx(undriven, rel=1e-6)
    assert rms(base + 3) > 1.5 * undriven
    c = health(client, "plant")
    assert c["rejected/stream"] == 2 and c["drives"] == 1, c
