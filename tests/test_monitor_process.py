"""The monitor as a real process in the closed loop: detection, location, false alarms,
restart without losing or duplicating alerts, bad input, and the alerts command."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    Alert,
    ControllerState,
    Metrics,
    SampleBlock,
    TfdFrame,
    decode,
)
from tests.closed_loop import toml
from tests.conftest import ROOT, SessionAs, Spawn, wait_alive

ONSET = 20


class MonitorRecord:
    def __init__(self, session: zenoh.Session) -> None:
        self.inbox = Inbox("monitor-test", maxsize=200_000)
        session.declare_subscriber(keys.topic("rig1", "monitor/**"), self.inbox.callback)
        self.alerts: list[Alert] = []
        self.metrics: dict[int, Metrics] = {}
        self.frames: dict[tuple[int, str, str], TfdFrame] = {}

    def collect(self) -> MonitorRecord:
        for item in self.inbox.drain():
            kind = item.key.rsplit("/", 1)[-1]
            if kind == "alerts":
                self.alerts.append(decode(item.payload, Alert))
            elif kind == "metrics":
                m = decode(item.payload, Metrics)
                self.metrics[m.rev] = m
            elif kind == "tfd":
                f = decode(item.payload, TfdFrame)
                self.frames[f.rev, f.kernel, f.signal] = f
        return self

    def wait(self, predicate: object, timeout: float) -> MonitorRecord:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self.collect()):  # type: ignore[operator]
                return self
            time.sleep(0.05)
        raise AssertionError(f"monitor condition not met in {timeout} s "
                             f"(metrics for revs {sorted(self.metrics)[:5]}…"
                             f"{max(self.metrics, default=None)}, {len(self.alerts)} alerts)")


@pytest.fixture
def record(client: zenoh.Session) -> MonitorRecord:
    return MonitorRecord(client)


def start(spawn: Spawn, router: str, client: zenoh.Session, tmp_path: Path,
          config: dict[str, dict[str, object]],
          *, revs: int | None, plant: tuple[str, ...] = ()) -> subprocess.Popen[str]:
    """Start monitor, allocator, controller and a lockstep plant; return the monitor."""
    config = {**config, "monitor": {"data_dir": str(tmp_path / "data"),
                                    **config.get("monitor", {})}}
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "monitor.toml"
    path.write_text(toml(config))
    common = ["--router", router, "--config", str(path)]
    monitor = spawn("run", "monitor", *common)
    for service in ("allocator", "controller"):
        spawn("run", service, *common)
    wait_alive(client, "rig1", "monitor")  # it must see revolution 0 on
    spawn("run", "plant", *common, "--lockstep", "--speed", "0",
          *(("--revs", str(revs)) if revs else ()), *plant)
    return monitor


@pytest.mark.parametrize("noise", [0.0, 0.0694])
@pytest.mark.parametrize("mode", ["off", "adaptive"])
def test_crack_alarm_within_two_revolutions_at_190_degrees(
        router: str, spawn: Spawn, tmp_path: Path, record: MonitorRecord,
        client: zenoh.Session, mode: str, noise: float) -> None:
    """10 % crack over 180°–200° from revolution 20, with and without 1 % sensor noise."""
    revs = 40
    start(spawn, router, client, tmp_path, {"plant": {"scenario": "cracked",
                                                      "fault_onset_rev": ONSET},
                                            "sensors": {"noise_rms_m_per_s2": noise},
                                            "controller": {"mode": mode}}, revs=revs)
    rec = record.wait(lambda r: revs - 1 in r.metrics, 120)
    tooth = [a for a in rec.alerts if a.kind == "tooth_fault"]
    assert len(tooth) == 1, tooth
    alarm = tooth[0]
    assert alarm.severity == "alarm" and ONSET <= alarm.rev <= ONSET + 2
    assert alarm.angle_deg == pytest.approx(190.0, abs=5.0)
    assert alarm.tooth == 8 and alarm.angle_span_deg is not None
    assert "Tooth 8" in alarm.message
    # both images show the fault's angle once it is there (figs 6.2c–d)
    last_frame = max(r for r, _, _ in rec.frames)
    assert last_frame > ONSET and {(k, sig) for r, k, sig in rec.frames if r == last_frame} == {
        ("pwvd", "residual"), ("swt", "residual"), ("pwvd", "torsional"), ("swt", "torsional")}
    for kernel in ("pwvd", "swt"):
        image = rec.frames[last_frame, kernel, "residual"].image
        column = np.argmax((10 ** (image / 10)).sum(axis=0))
        assert 180 <= 360 * column / image.shape[1] <= 225
    pbr = np.median([rec.metrics[r].values["signal_peak_to_background"]
                     for r in range(ONSET + 5, revs)])
    print(f"control {mode}, noise {noise} m/s²: fault peak-to-background in the whole signal "
          f"{pbr:.0f}; "
          f"alarm at rev {alarm.rev}, {alarm.angle_deg:.1f}° {alarm.angle_span_deg}")
    # the crack also moves condition indicators off the baseline learned in this run: a true
    # indicator_excursion, never before the onset; nothing else
    assert all(a.rev >= ONSET for a in rec.alerts if a.kind == "indicator_excursion")
    assert not [a for a in rec.alerts if a.kind not in ("tooth_fault", "indicator_excursion")]


def test_baseline_file_lets_a_gear_cracked_from_the_start_be_caught(
        router: str, spawn: Spawn, tmp_path: Path, record: MonitorRecord,
        client: zenoh.Session) -> None:
    """Learn the baseline on a healthy gear into a file (written once both the tooth-fault
    residual, 10 revolutions, and the indicators, 29 once the controller has converged); a
    monitor watching a gear that is cracked from revolution 0 loads it and raises the alarm
    at once."""
    baseline = tmp_path / "baseline.json"
    start(spawn, router, client, tmp_path / "healthy",
          {"monitor": {"baseline_file": str(baseline)}}, revs=40)
    record.wait(lambda r: 39 in r.metrics, 60)
    written = json.loads(baseline.read_text())
    assert written["tooth_fault"]["revs"] == 10 and written["tooth_fault"]["signal"] == "fused"
    assert list(written["channels"]) == ["fused"] and written["learned_revs"] == 29
    spawn.stop_all()
    record.metrics.clear()
    start(spawn, router, client, tmp_path / "cracked",
          {"plant": {"scenario": "cracked"}, "monitor": {"baseline_file": str(baseline)}},
          revs=10)
    rec = record.wait(lambda r: 9 in r.metrics and r.alerts, 60)
    assert rec.alerts[0].kind == "tooth_fault" and rec.alerts[0].rev <= 2


def test_saturation_and_divergence_become_alerts(
        router: str, spawn: Spawn, tmp_path: Path, record: MonitorRecord,
        client: zenoh.Session) -> None:
    """The allocator's clipping and the controller's divergence reach monitor/alerts."""
    revs = 60
    start(spawn, router, client, tmp_path,
          {"allocator": {"max_force_n": 30.0},
           "controller": {"path_phase_error_deg": 150.0}}, revs=revs)
    rec = record.wait(lambda r: revs - 1 in r.metrics, 120)
    kinds = {a.kind: a for a in rec.alerts if not a.cleared}
    assert kinds["actuator_saturation"].severity == "warning"
    assert kinds["control_diverged"].severity == "alarm"
    assert "safe state" in kinds["control_diverged"].message


def test_no_false_alarm_in_2000_noisy_healthy_revolutions(
        router: str, spawn: Spawn, tmp_path: Path, record: MonitorRecord,
        client: zenoh.Session) -> None:
    """Healthy gear, 1 % sensor noise, adaptive control from rev 10: no alert at all."""
    revs = 2000
    start(spawn, router, client, tmp_path, {"sensors": {"noise_rms_m_per_s2": 0.0694},
                                    "controller": {"control_start_rev": 10}}, revs=revs)
    rec = record.wait(lambda r: revs - 1 in r.metrics, 600)
    assert len(rec.metrics) == revs
    assert rec.alerts == []
    judged = [m.values["residual_ratio"] for m in rec.metrics.values()
              if "residual_ratio" in m.values and not m.values["control_transient"]]
    skipped = sum(m.values["control_transient"] for m in rec.metrics.values())
    print(f"healthy + 1 % noise: {len(rec.alerts)} alerts in {revs} revolutions; residual "
          f"ratio of judged revolutions: median {np.median(judged):.2f}, max "
          f"{max(judged):.2f}; {skipped:.0f} control-transient revolutions not judged")
    assert skipped <= 0.01 * revs  # it looked, rather than passing by not looking
    # the indicator baseline is learned once the controller has converged (rev < 100), and
    # every indicator of the fused signal is judged from then on
    judging = [r for r, m in rec.metrics.items() if m.values.get("indicators_judged", 0) >= 10]
    assert min(judging) < 100 and len(judging) == revs - min(judging)


def history(client: zenoh.Session) -> list[Alert]:
    replies = client.get(keys.topic("rig1", keys.MONITOR_ALERT_HISTORY), timeout=5.0)
    return [decode(r.ok.payload.to_bytes(), Alert) for r in replies if r.ok is not None]


def test_monitor_restart_loses_and_duplicates_nothing(
        router: str, spawn: Spawn, tmp_path: Path, record: MonitorRecord,
        client: zenoh.Session) -> None:
    monitor = start(spawn, router, client, tmp_path,
                    {"plant": {"scenario": "cracked", "fault_onset_rev": ONSET}}, revs=None,
                    plant=("--speed", "20"))
    rec = record.wait(lambda r: any(a.kind == "tooth_fault" for a in r.alerts), 120)
    before = history(client)
    assert [a.id for a in before] == [a.id for a in rec.alerts]
    monitor.send_signal(signal.SIGKILL)
    monitor.wait(timeout=10)
    config = tmp_path / "monitor.toml"
    spawn("run", "monitor", "--router", router, "--config", str(config))
    last = max(rec.metrics)
    rec = record.wait(lambda r: max(r.metrics) > last + 20, 120)
    after = history(client)
    ids = [a.id for a in after]
    assert len(ids) == len(set(ids))
    assert ids[: len(before)] == [a.id for a in before]
    assert not [a for a in after[len(before):] if a.kind == "tooth_fault" and not a.cleared]


def test_bad_input_on_every_monitor_topic_is_counted(
        router: str, spawn: Spawn, tmp_path: Path, record: MonitorRecord,
        client: zenoh.Session, session_as: SessionAs) -> None:
    """Malformed input from the identities that may publish there (the router drops the
    rest): rejected and counted, no alert."""
    start(spawn, router, client, tmp_path, {}, revs=60)
    record.wait(lambda r: 5 in r.metrics, 60)
    good_block = SampleBlock(rig="rig1", seq=0, first_index=0, fs_hz=5120.0,
                             samples_per_rev=512, angle_rad=0.0, samples=np.zeros((3, 64)))
    for topic, payloads in (
            (keys.SENSOR_ACCEL, [b"\x00\x01", good_block.encode().replace(b"\xa1v\x02",
                                                                        b"\xa1v\x07")]),
            (keys.CONTROL_STATE, [b"\xc1", json.dumps({"type": "controller_state"}).encode(),
                                  ControllerState(
                                      rig="rig1", seq=0, rev=1, mode="adaptive", cost=1.0,
                                      orders=(16,), error_amplitude=np.zeros(1),
                                      command_w=np.zeros(1), command_v=np.zeros(1),
                                      path_re=np.zeros(1), path_im=np.zeros(1), late=0,
                                      rejected=0, gaps=0,
                                      clipped=False, watchdog=False, diverged=False)
                                  .encode().replace(b"\xa4cost\xcb", b"\xa4cosx\xcb")])):
        owner = session_as("sensor" if topic == keys.SENSOR_ACCEL else "controller")
        pub = owner.declare_publisher(keys.topic("rig1", topic))
        for payload in payloads:
            pub.put(payload)
    rec = record.wait(lambda r: 59 in r.metrics, 60)
    assert rec.metrics[59].values["rejected"] >= 5
    assert rec.alerts == []


def test_alerts_command_prints_history(router: str, spawn: Spawn, tmp_path: Path,
                                       record: MonitorRecord, client: zenoh.Session) -> None:
    start(spawn, router, client, tmp_path,
          {"plant": {"scenario": "cracked", "fault_onset_rev": 30}}, revs=40)
    record.wait(lambda r: 39 in r.metrics, 60)
    proc = subprocess.run([sys.executable, "-m", "meshguard.services.cli", "alerts", "--history",
                           "--json", "--router", router], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [line["kind"] for line in lines] == ["tooth_fault"]
    assert lines[0]["angle_deg"] == pytest.approx(190, abs=5)
    text = subprocess.run([sys.executable, "-m", "meshguard.services.cli", "alerts", "--history",
                           "--router", router, "--severity", "alarm"], cwd=ROOT,
                          capture_output=True, text=True, timeout=30).stdout
    assert "ALARM tooth_fault at 191°: Tooth 8" in text
