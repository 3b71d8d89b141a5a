"""A history from one monitor only (issue 15): the judgement of a query's replies
(common/wire/history.py), and ``meshguard alerts --history`` against a real monitor with a
second session answering its history beside it (the dashboard's side: test_viewer_bus.py, and
the page in test_dashboard_browser.py)."""

from __future__ import annotations

import io
import json
import os
import threading
from pathlib import Path
from typing import NamedTuple

from meshguard.common.config import Config, override
from meshguard.common.transport.bus import ZenohBus
from meshguard.common.transport.viewer import ZenohViewerBus
from meshguard.common.wire import history, keys
from meshguard.common.wire.messages import Alert
from meshguard.services import alerts
from meshguard.services.monitor.service import MonitorNode
from tests.conftest import Spawn, until
from tests.test_viewer_bus import HISTORY, TIMEOUT_S, Answerer, stored


class R(NamedTuple):
    key: str
    replier: str


def test_one_answerer_per_rig_is_merged_and_several_are_named() -> None:
    h = keys.history_reply
    one = history.judge([R(h("rig1", 0), "a"), R(h("rig2", 0), "a"), R(h("rig1", 1), "a")])
    assert one.conflicts == () and [r.key for r in one.kept()] == [
        h("rig1", 0), h("rig1", 1), h("rig2", 0)]
    # a forger on the same keys, and an answerer zenoh could not name: a rig of its own each
    two = history.judge([R(h("rig1", 0), "m"), *(R(h("rig1", i), "f") for i in range(3)),
                         R(h("rig2", 0), "m"), R(h("rig2", 1), ""), R(h("rig3", 0), "m")])
    assert [r.key for r in two.kept()] == [h("rig3", 0)]
    assert two.conflicts == (history.Conflict("rig1", (("f", 3), ("m", 1))),
                             history.Conflict("rig2", (("", 1), ("m", 1))))
    line = two.conflicts[0].describe({"m": "monitor pid 7"})
    assert line.startswith("rig rig1: the alert history came from 2 answerers, not merged: "
                           "f (3 replies), m (monitor pid 7, 1 reply);")
    assert "an unnamed session (1 reply)" in two.conflicts[1].describe()
    assert history.judge([]) == history.Judged({}, ())


def test_alerts_history_names_both_answerers_and_prints_no_forged_line(
        router: str, creds: Path, spawn: Spawn, tmp_path: Path) -> None:
    """The measured attack: a second queryable with the monitor's credentials answers rig1's
    history with 200 forged alerts beside the monitor's 5. ``meshguard alerts --history``
    prints none of them, names both sessions (the monitor by its health: its pid) on one
    stderr line and exits 3; with the forger gone it prints the monitor's 5."""
    cfg = override(Config(), monitor={"data_dir": str(tmp_path / "data")})
    stop = threading.Event()
    with ZenohBus(router, "rig1", "monitor", creds) as bus, \
            ZenohBus(router, "rig1", "monitor", creds) as forger_bus, \
            ZenohViewerBus(router, "alerts", creds) as viewer:
        node = MonitorNode(cfg, bus)
        for rev in range(5):
            node.store.add(node.alert_pub.build(
                Alert, id=f"rig1:watchdog:{rev}:raise:test", kind="watchdog",
                severity="warning", rev=rev, message="real", evidence={}))
        thread = threading.Thread(target=node.run, args=(stop,))
        thread.start()
        forger = Answerer(forger_bus, HISTORY, stored("rig1", 200, said="forged"))
        try:
            selector = keys.topic("rig1", HISTORY)
            until(lambda: len(viewer.get(selector)) == 205)  # both queryables routed
            proc = spawn("alerts", "--history", "--rig", "rig1", "--router", router, "--json")
            out, _ = proc.communicate(timeout=60)
            err = Path(spawn.logs[-1].name).read_text()
            assert proc.returncode == alerts.CONFLICT == 3, err
            assert out == ""  # not one line of either answerer's
            [line] = [text for text in err.splitlines() if "answerers" in text]
            print(line)
            monitor, forged = str(bus.session.zid()), str(forger_bus.session.zid())
            assert f"{monitor} (monitor pid {os.getpid()}, 5 replies)" in line, line
            assert f"{forged} (200 replies)" in line, line
            assert line.startswith("meshguard alerts: rig rig1: the alert history came from "
                                   "2 answerers, not merged")
            forger.stop()
            forger_bus.close()
            until(lambda: len(viewer.get(selector)) == 5)
            printed = io.StringIO()
            code = alerts.history(router, "rig1", from_rev=None, to_rev=None, severity="info",
                                  as_json=True, timeout=TIMEOUT_S, credentials=creds,
                                  out=printed)
            assert code == 0
            assert [json.loads(s)["message"] for s in printed.getvalue().splitlines()] == [
                "real"] * 5
        finally:
            stop.set()
            thread.join(timeout=TIMEOUT_S)
