"""Record a closed-loop cracked run, replay its sensor stream through the DAQ bridge
(``mcap:``) with no controller: the monitor raises the same tooth-fault alarm, at the same
revolution and angle. Real processes on a real router."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Alert, decode
from meshguard.common.wire.run_file import recorded_info
from tests.closed_loop import toml
from tests.conftest import Spawn, wait_alive

ONSET = 30
REVS = 50


class Alarms:
    """The tooth-fault alarms of rig1 as the viewer hears them."""

    def __init__(self, client: zenoh.Session) -> None:
        self.inbox = Inbox("test-alarms")
        self.sub = client.declare_subscriber(keys.topic("rig1", keys.MONITOR_ALERTS),
                                             self.inbox.callback)
        self.seen: list[Alert] = []

    def first(self, timeout: float) -> Alert:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for item in self.inbox.drain():
                alert = decode(item.payload, Alert)
                if alert.kind == "tooth_fault" and not alert.cleared:
                    self.seen.append(alert)
            if self.seen:
                return self.seen[0]
            time.sleep(0.05)
        raise AssertionError(f"no tooth_fault alarm within {timeout} s")

    def close(self) -> None:
        self.sub.undeclare()


def test_a_replayed_recording_raises_the_same_alarm(router: str, spawn: Spawn,
                                                     client: zenoh.Session,
                                                     tmp_path: Path) -> None:
    run = tmp_path / "run.mcap"
    live_cfg, replay_cfg = tmp_path / "live.toml", tmp_path / "replay.toml"
    live_cfg.write_text(toml({
        "plant": {"scenario": "cracked", "fault_onset_rev": ONSET},
        "sensors": {"noise_rms_m_per_s2": 0.07},
        "monitor": {"data_dir": str(tmp_path / "live")}}))
    replay_cfg.write_text(toml({"monitor": {"data_dir": str(tmp_path / "replay")}}))
    common = ("--router", router)
    spawn("run", "allocator", *common, "--config", str(live_cfg))
    spawn("run", "controller", *common, "--config", str(live_cfg), "--mode", "adaptive")
    spawn("run", "monitor", *common, "--config", str(live_cfg))
    recorder = spawn("record", *common, "--rig", "rig1", "--out", str(run))
    for service in ("allocator", "controller", "monitor", "record"):
        wait_alive(client, "rig1", service, timeout=60)
    alarms = Alarms(client)
    plant = spawn("run", "plant", *common, "--config", str(live_cfg), "--lockstep", "--speed",
                  "0", "--revs", str(REVS))
    live = alarms.first(120)
    assert plant.wait(timeout=120) == 0
    spawn.stop_all()  # the recorder writes its summary on SIGTERM
    assert recorder.returncode == 0
    alarms.close()
    info = recorded_info(run)
    assert info is not None and info.channel_mountings == ("gear_tangential",) * 3

    replayed = Alarms(client)
    spawn("run", "monitor", *common, "--config", str(replay_cfg))
    wait_alive(client, "rig1", "monitor", timeout=60)
    spawn("run", "daq", *common, "--config", str(replay_cfg), "--source", f"mcap:{run}",
          "--order-tracking", "none", "--speed", "10")
    again = replayed.first(120)
    print(f"live: tooth_fault rev {live.rev} at {live.angle_deg:.2f}°; replayed without the "
          f"controller: rev {again.rev} at {again.angle_deg:.2f}°")
    assert live.rev == again.rev and live.rev >= ONSET
    assert again.angle_deg == pytest.approx(live.angle_deg, abs=1.0)
    assert again.tooth == live.tooth
