"""The monitor's wiring on an in-memory bus: streams of any row count, the layout asked from
``sensor/info`` per stream (skipped and counted until known, a three-row stream assumed the
report's, as the controller takes it), per-channel metrics, and ``indicator_excursion``
alerts that are stored and restored after a restart (``--fresh-baseline`` ignores the
store)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from meshguard.common.config import Config, override
from meshguard.common.transport.bus import Inbox, MemoryBus, MemoryNetwork, MemoryQuery, QueryInbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Alert, Metrics, SampleBlock, SensorInfo, decode
from meshguard.services.monitor import service
from meshguard.services.monitor.service import MonitorNode
from tests.conftest import ROOT

SPR = 512
TEETH = 16


def sensor_info(names: tuple[str, ...]) -> SensorInfo:
    c = len(names)
    return SensorInfo(
        rig="rig1", seq=0, source="daq", fs_hz=5120.0, samples_per_rev=SPR, block_samples=SPR,
        sensor_radius_m=0.1, actuator_radius_m=0.1, pitch_radius_m=0.15,
        pressure_angle_deg=20.0, gravity_m_per_s2=9.81, teeth=TEETH, speed_rpm=600.0,
        next_index=0, channel_names=names, channel_mountings=("housing",) * c,
        channel_angles_deg=np.zeros(c), channel_units=("g",) * c,
        channel_sensitivities=np.zeros(c))


class Answering(QueryInbox):
    """A sensor node's ``sensor/info`` queryable that answers at once (on the asking thread,
    as the in-memory network calls it)."""

    def __init__(self, info: SensorInfo) -> None:
        super().__init__()
        self.info, self.asked = info, 0

    def callback(self, query: MemoryQuery) -> None:  # type: ignore[override]
        self.asked += 1
        query.reply(keys.topic("rig1", keys.SENSOR_INFO), self.info.encode())
        query.drop()


class Rig:
    """A monitor on an in-memory network, a sensor stream to feed it, what it publishes."""

    def __init__(self, tmp_path: Path, **monitor: object) -> None:
        self.network = MemoryNetwork()
        self.cfg = override(Config(), monitor={"data_dir": str(tmp_path / "data"),
                                               "tsa_revs": 2, **monitor})
        self.tmp_path = tmp_path
        self.out = Inbox("test", maxsize=100_000)
        self.network.bus("rig1", "viewer").subscribe("monitor/**", self.out)
        self.node = self.monitor()
        self.rng = np.random.default_rng(0)
        self.sensor: MemoryBus | None = None
        self.new_stream()

    def monitor(self, *, fresh: bool = False) -> MonitorNode:
        return MonitorNode(self.cfg, self.network.bus("rig1", "monitor"), fresh_baseline=fresh)

    def new_stream(self, info: SensorInfo | None = None) -> None:
        """A (re)started sensor node: a new epoch, indices from 0; answering ``info``."""
        if self.sensor is not None:
            self.sensor.close()  # the node before it is gone, and its queryable with it
        bus = self.sensor = self.network.bus("rig1", "daq")
        if info is not None:
            bus.queryable(keys.SENSOR_INFO, Answering(info))
        self.pub = bus.publisher(keys.SENSOR_ACCEL, control=False)
        self.rev = 0

    def feed(self, revs: int, rows: int, *, impact_on: int | None = None) -> None:
        theta = 2 * np.pi * np.arange(SPR) / SPR
        for _ in range(revs):
            samples = np.cos(TEETH * theta) + 0.05 * self.rng.standard_normal((rows, SPR))
            if impact_on is not None:
                samples[impact_on, 40:48] += 3.0 * np.exp(-np.arange(8) / 2.0)
            self.pub.send(SampleBlock, first_index=self.rev * SPR, fs_hz=5120.0,
                          samples_per_rev=SPR, angle_rad=0.0, samples=samples)
            self.rev += 1
            self.node.on_block(self.node.samples.next_revolutions(timeout=0))

    def published(self) -> tuple[dict[int, Metrics], list[Alert]]:
        metrics, alerts = {}, []
        for item in self.out.drain():
            if item.key.endswith("metrics"):
                m = decode(item.payload, Metrics)
                metrics[m.rev] = m
            elif item.key.endswith("alerts"):
                alerts.append(decode(item.payload, Alert))
        return metrics, alerts


@pytest.fixture(autouse=True)
def ask_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """No wait between two sensor/info queries, and none for an answer that cannot come."""
    monkeypatch.setattr(service, "INFO_RETRY_S", 0.0)
    monkeypatch.setattr(service, "INFO_TIMEOUT_S", 0.01)


@pytest.mark.parametrize("rows", [1, 4, 16])
def test_every_channel_of_any_stream_is_published(tmp_path: Path, rows: int) -> None:
    names = tuple(f"ch{i}" for i in range(rows))
    rig = Rig(tmp_path)
    rig.new_stream(sensor_info(names))
    rig.feed(3, rows)
    metrics, _ = rig.published()
    last = metrics[2].values
    assert {f"kurtosis@{n}" for n in names} <= last.keys()
    assert last["kurtosis"] == last["kurtosis@ch0"]  # the primary: the first channel
    assert all(np.isfinite(v) for v in last.values())
    assert last["layout_unknown_revs"] == 0


def test_unanswered_stream_is_skipped_and_counted_until_it_is_described(tmp_path: Path
                                                                        ) -> None:
    rig = Rig(tmp_path)  # no sensor/info queryable yet
    rig.feed(5, 4)
    assert rig.published()[0] == {} and rig.node.layout_unknown_revs == 5
    answering = Answering(sensor_info(("a1", "a2", "a3", "a4")))
    rig.network.bus("rig1", "daq").queryable(keys.SENSOR_INFO, answering)
    rig.feed(3, 4)
    metrics, _ = rig.published()
    assert sorted(metrics) == [5, 6, 7] and metrics[7].values["layout_unknown_revs"] == 5
    assert answering.asked == 1  # once known, not asked again


@pytest.mark.parametrize(("rows", "analysed"), [(3, True), (4, False)])
def test_only_an_unanswered_three_row_stream_is_assumed_the_reports(
        tmp_path: Path, rows: int, analysed: bool) -> None:
    rig = Rig(tmp_path)
    rig.feed(2, rows)
    metrics, _ = rig.published()
    assert ("kurtosis@fused" in metrics[1].values) if analysed else metrics == {}


def test_a_new_stream_is_described_afresh(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.new_stream(sensor_info(("a1", "a2", "a3", "a4")))
    rig.feed(3, 4)
    rig.new_stream(sensor_info(("mic",)))  # another sensor node: one row now
    rig.feed(3, 1)
    metrics, _ = rig.published()  # revolution 2 of the new stream replaced the old one's
    assert metrics[2].values.keys() >= {"kurtosis@mic", "kurtosis"}
    assert "kurtosis@a3" not in metrics[2].values


def test_excursion_raised_named_stored_and_restored(tmp_path: Path) -> None:
    rig = Rig(tmp_path)
    rig.new_stream(sensor_info(("a1", "a2")))
    learn = rig.cfg.monitor.learn_revs
    rig.feed(learn, 2)  # healthy: the indicator baseline is learned in this run
    assert rig.node.judge is not None
    rig.feed(20, 2, impact_on=1)
    _, alerts = rig.published()
    raised = [a for a in alerts if a.kind == "indicator_excursion"]
    assert raised and all(a.severity == "alarm" and not a.cleared for a in raised)
    keys_named = {k for a in raised for k in a.evidence if "@" in k}
    assert keys_named and all(k.endswith("@a2") for k in keys_named)
    first = raised[0]
    indicator = next(k for k in first.evidence if "@" in k).split("@")[0]
    assert f"Indicator {indicator} of a2" in first.message
    assert {"baseline_median", "baseline_scale", "scale_units"} <= first.evidence.keys()
    assert len({a.id for a in raised}) == len(raised)
    active = set(rig.node.judge.active)
    rig.node.store.close()
    again = rig.monitor()  # restarted: the store's baseline, the raised excursions
    assert again.judge is not None and set(again.judge.active) == active
    assert "earlier run" in again.choice.describe()
    again.store.close()
    fresh = rig.monitor(fresh=True)
    assert fresh.judge is None and "--fresh-baseline" in fresh.choice.describe()


@pytest.mark.parametrize(("text", "words"), [
    ("{not json", "not a baseline file"),
    ('{"median_m_per_s2": 0.05, "scaled_mad_m_per_s2": 0.01, "revs": 10}',
     "tooth-fault-only baseline of an earlier MeshGuard")])
def test_a_bad_baseline_file_is_one_line_and_exit_2(tmp_path: Path, text: str, words: str
                                                    ) -> None:
    """Before any connection (no router here): one line naming the file, exit 2."""
    bad = tmp_path / "baseline.json"
    bad.write_text(text)
    config = tmp_path / "monitor.toml"
    config.write_text(f'[monitor]\nbaseline_file = "{bad}"\ndata_dir = "{tmp_path}"\n')
    done = subprocess.run([sys.executable, "-m", "meshguard.services.cli", "run", "monitor",
    "--config",
                           str(config), "--router", "tcp/127.0.0.1:9"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and words in lines[0], lines


def test_run_monitor_takes_fresh_baseline() -> None:
    from meshguard.services.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["run", "monitor", "--fresh-baseline"]).fresh_baseline is True
    assert parse(["run", "monitor"]).fresh_baseline is False


@pytest.mark.parametrize(("names", "learned"), [(("a1", "a2"), True), (("b1", "b2"), False)])
def test_a_restarted_stream_of_the_same_signals_goes_on_learning(
        tmp_path: Path, names: tuple[str, ...], learned: bool) -> None:
    rig = Rig(tmp_path)
    rig.new_stream(sensor_info(("a1", "a2")))
    rig.feed(10, 2)
    rig.new_stream(sensor_info(names))  # the sensor node restarted
    rig.feed(rig.cfg.monitor.learn_revs - 10, 2)
    assert (rig.node.judge is not None) == learned



def test_a_second_stream_on_the_same_indices_or_a_jumped_block_restarts_nothing(
        tmp_path: Path) -> None:
    """The measured failure: a second stream on the same indices restarted the monitor's
    stream 3 136 times in 5 s. Now the monitor's clock stays with the stream it had (as the
    controller's does): every revolution of it is analysed once, in order, and the other
    stream's blocks and a block jumped by 10⁷ revolutions are counted, never the clock."""
    rig = Rig(tmp_path)
    rig.feed(3, 3)
    other = rig.network.bus("rig1", "plant").publisher(keys.SENSOR_ACCEL, control=False)
    quarter = SPR // 4
    wave = np.cos(TEETH * 2 * np.pi * np.arange(SPR) / SPR) * np.ones((3, 1))
    for rev in range(3, 9):  # the second stream interleaved block by block (a mirror)
        for k in range(4):
            for pub, scale in ((rig.pub, 1.0), (other, 1.5)):
                pub.send(SampleBlock, first_index=rev * SPR + k * quarter, fs_hz=5120.0,
                         samples_per_rev=SPR, angle_rad=2 * np.pi * k / 4,
                         samples=scale * wave[:, k * quarter:(k + 1) * quarter])
                rig.node.on_block(rig.node.samples.next_revolutions(timeout=0))
    rig.rev = 9
    rig.pub.send(SampleBlock, first_index=10**7 * SPR, fs_hz=5120.0, samples_per_rev=SPR,
                 angle_rad=0.0, samples=np.zeros((3, SPR)))
    rig.node.on_block(rig.node.samples.next_revolutions(timeout=0))
    rig.feed(2, 3)
    metrics, _ = rig.published()
    assert sorted(metrics) == list(range(11))
    samples = rig.node.samples
    assert samples.restarts == 0 and samples.clock_state.other_blocks == 24
    assert samples.rejects.counts["clock_jump"] == 1
    counters = rig.node.bus.health().counters
    assert counters["other_stream_blocks"] == 24 and counters["sensor_conflicts"] == 1
