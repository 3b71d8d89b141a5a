"""The dashboard in a real browser (Debian's chromium + chromium-driver, driven by Selenium)
over a running system: every plot has data, the fault alert shows within 3 s with its angle,
a page opened later shows the stored history, and the page's JS heap stays bounded; a history
answered by two sessions is named on the page, not merged.

Everything is asserted from the page itself: the Bokeh document's models as the browser holds
them (``Bokeh.documents[0].get_model_by_name(...)``), not the server's logs. The screenshot
of the first test lands in the test's tmp dir; ``MESHGUARD_SCREENSHOT=docs/img/dashboard.png``
copies it there as well.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from meshguard.common.transport.bus import Inbox, ZenohBus
from meshguard.common.transport.viewer import ZenohViewerBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Alert, ControllerState, decode, decode_any
from tests.conftest import Spawn, free_port, until, wait_alive
from tests.test_monitor_process import start
from tests.test_viewer_bus import HISTORY, Answerer, stored

CHROMIUM, DRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
ONSET = 60  # revolutions: 6 s at 10 × real time, the page is open by then
CHROME_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--window-size=1400,1900",
                "--disable-renderer-backgrounding", "--disable-background-timer-throttling",
                "--disable-backgrounding-occluded-windows")
PLOTS = ("trace", "spectrum", "pwvd", "swt", "control", "drive", "allocation", "indicator")
PAGE_STATE = """
const doc = (window.Bokeh && Bokeh.documents.length) ? Bokeh.documents[0] : null;
if (!doc) return null;
const get = (n) => doc.get_model_by_name(n);
const finite = (a) => Array.from(a || []).filter(Number.isFinite).length;
const d = (n) => get(n).data;
const alerts = d('alerts');
return {
  trace: finite(d('trace').y), spectrum: finite(d('spectrum').amp),
  pwvd: d('pwvd').image.length ? d('pwvd').image[0].length : 0,
  swt: d('swt').image.length ? d('swt').image[0].length : 0,
  control: finite(d('control').e0) + finite(d('control').c0),
  drive: finite(d('drive').f0), allocation: finite(d('allocation').peak),
  indicator: finite(d('indicator').value),
  pwvd_fault: get('pwvd_fault').visible ? get('pwvd_fault').location : null,
  alert_ids: Array.from(alerts.id), alert_angles: Array.from(alerts.angle),
  alert_kinds: Array.from(alerts.kind),
  banner: get('banner').visible ? get('banner').text : '',
  services: get('services').text, status: get('status').text,
  last_rev: d('clock').last_rev.length ? d('clock').last_rev[0] : null,
  scripts: Array.from(document.scripts).map((s) => s.src).filter((s) => s),
};
"""


def unnice(root: int) -> None:
    """Give chromium's processes (below chromedriver ``root``) the default priority: it
    lowers its page renderer's (nice 5), which on a loaded machine starves the page."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    todo = [root]
    while todo:
        pid = todo.pop()
        todo += children.get(pid, [])
        with contextlib.suppress(OSError):
            if os.getpriority(os.PRIO_PROCESS, pid) > 0:
                os.setpriority(os.PRIO_PROCESS, pid, 0)


@pytest.fixture
def browser() -> Iterator[Any]:
    if not (CHROMIUM.exists() and DRIVER.exists()):
        pytest.skip("needs Debian's chromium and chromium-driver (make test installs them: "
                    "scripts/ensure-chromium.sh)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="meshguard-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*CHROME_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(options=options, service=Service(str(DRIVER)))
    unnice(driver.service.process.pid)
    driver.set_script_timeout(20)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def wait_for(what: str, fn: Callable[[], Any], timeout: float, interval: float = 0.1) -> Any:
    """:func:`tests.conftest.until`, read as "wait for WHAT", polling the page less often."""
    return until(fn, timeout, what, interval_s=interval)


def wait_port(port: int, timeout: float = 60.0) -> None:
    def listening() -> bool:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return True
        except OSError:
            return False
    wait_for(f"dashboard on port {port}", listening, timeout, interval=0.2)


def dashboard(spawn: Spawn, router: str, client: zenoh.Session) -> str:
    """Start ``meshguard run dashboard``; return its URL once it listens."""
    port = free_port()
    spawn("run", "dashboard", "--router", router, "--port", str(port))
    wait_port(port)
    wait_alive(client, "rig1", "dashboard", timeout=60)
    return f"http://127.0.0.1:{port}/"


ALERT_IDS = """
const doc = Bokeh.documents[0];
return Array.from(doc.get_model_by_name('alerts').data.id);
"""


def page(driver: Any) -> dict[str, Any] | None:
    state: dict[str, Any] | None = driver.execute_script(PAGE_STATE)
    return state


def open_page(driver: Any, url: str) -> dict[str, Any]:
    driver.get(url)
    unnice(driver.service.process.pid)  # the page's renderer exists now
    state: dict[str, Any] = wait_for("the Bokeh document on the page", lambda: page(driver), 60)
    return state


class AlertWatch:
    """The test's own subscriber: when each alert reached the bus."""

    def __init__(self, session: zenoh.Session) -> None:
        self.inbox = Inbox("test-alerts")
        self.seen: dict[str, tuple[Alert, float]] = {}
        session.declare_subscriber(keys.topic("rig1", keys.MONITOR_ALERTS), self.inbox.callback)

    def tooth_fault(self) -> tuple[Alert, float] | None:
        for item in self.inbox.drain():
            alert = decode(item.payload, Alert)
            self.seen.setdefault(alert.id, (alert, time.monotonic()))
        return next((v for v in self.seen.values() if v[0].kind == "tooth_fault"), None)


def test_dashboard_shows_the_system_and_the_fault_alert_within_3_s(
        router: str, spawn: Spawn, client: zenoh.Session, browser: Any, tmp_path: Path
) -> None:
    watch = AlertWatch(client)
    url = dashboard(spawn, router, client)
    first = open_page(browser, url)
    assert first["scripts"] and all(s.startswith(url + "static/") for s in first["scripts"]), \
        first["scripts"]  # Bokeh's JS comes from the dashboard itself: no internet needed
    start(spawn, router, client, tmp_path, {"plant": {"scenario": "cracked",
                                                      "fault_onset_rev": ONSET}},
          revs=None, plant=("--speed", "10"))
    alert, raised = wait_for("the monitor's tooth-fault alert", watch.tooth_fault, 180)
    wait_for("the alert on the page",
             lambda: alert.id in browser.execute_script(ALERT_IDS), 30, interval=0.05)
    delay = time.monotonic() - raised
    shown = page(browser)
    assert shown is not None
    print(f"tooth-fault alert of rev {alert.rev} on the page {delay:.2f} s after it reached "
          f"the bus")
    row = shown["alert_ids"].index(alert.id)
    assert shown["alert_kinds"][row] == "tooth_fault"
    assert float(shown["alert_angles"][row]) == pytest.approx(190.0, abs=5.0)
    assert float(shown["alert_angles"][row]) == pytest.approx(alert.angle_deg, abs=0.05)
    assert "ALARM" in shown["banner"] and "tooth_fault" in shown["banner"]

    state = wait_for("data in every plot and the fault angle marked on the images",
                     lambda: (s := page(browser)) and all(s[p] > 0 for p in PLOTS)
                     and s["pwvd_fault"] is not None and abs(s["pwvd_fault"] - 190) < 5 and s,
                     60)
    for service in ("plant", "allocator", "controller", "monitor", "dashboard"):
        assert f"{service}: up" in state["services"]
    assert "dropped" in state["status"]
    shot = tmp_path / "dashboard.png"
    browser.save_screenshot(str(shot))
    if os.environ.get("MESHGUARD_SCREENSHOT"):
        shutil.copy(shot, os.environ["MESHGUARD_SCREENSHOT"])

    # a dashboard started after the alert learns it from the monitor's stored history
    later = open_page(browser, dashboard(spawn, router, client))
    assert later is not None
    history = wait_for("the stored alert on a page opened later",
                       lambda: (s := page(browser)) and alert.id in s["alert_ids"] and s, 30)
    row = history["alert_ids"].index(alert.id)
    assert float(history["alert_angles"][row]) == pytest.approx(alert.angle_deg, abs=0.05)
    assert delay <= 3.0  # last, so a slow page still reports what else it shows


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_page_heap_stays_bounded_over_60_s_at_10x(
        router: str, spawn: Spawn, client: zenoh.Session, browser: Any, tmp_path: Path
) -> None:
    """60 s of streaming at 10 × real time: the JS heap (after a forced GC) grows ≤ 50 %, and
    the page keeps up with the bus."""
    url = dashboard(spawn, router, client)
    start(spawn, router, client, tmp_path, {"plant": {"scenario": "cracked",
                                                      "fault_onset_rev": 200}},
          revs=None, plant=("--speed", "10"))
    latest = Inbox("test-state")
    client.declare_subscriber(keys.topic("rig1", keys.CONTROL_STATE), latest.callback)
    open_page(browser, url)
    wait_for("data in every plot",
             lambda: (s := page(browser)) and all(s[p] > 0 for p in PLOTS), 120)

    def heap() -> float:
        browser.execute_cdp_cmd("HeapProfiler.collectGarbage", {})
        return float(browser.execute_cdp_cmd("Runtime.getHeapUsage", {})["usedSize"])

    bus_rev = -1

    def bus() -> int:
        revs = [m.rev for m in (decode_any(i.payload) for i in latest.drain())
                if isinstance(m, ControllerState)]
        return max([bus_rev, *revs])

    def lag() -> tuple[int, str]:
        """Revolutions between the bus and the page now, and the page's status line."""
        nonlocal bus_rev
        bus_rev = bus()
        status = page(browser)
        assert bus_rev >= 0 and status is not None
        return bus_rev - int(status["last_rev"]), str(status["status"])

    before = heap()
    t0 = time.monotonic()
    samples, lags = [], []
    while time.monotonic() - t0 < 60.0:
        time.sleep(5.0)  # the measurement's sampling period, not a synchronisation
        # the lag before the forced GC: a full collection (the test's own) stalls the page
        lags.append(lag())
        samples.append(heap())
    after = heap()
    print(f"JS heap {before / 1e6:.1f} MB → {after / 1e6:.1f} MB after 60 s at 10× "
          f"(samples {[round(s / 1e6, 1) for s in samples]})")
    print(f"page behind the bus by {[n for n, _ in lags]} revolutions; {lags[-1][1]}")
    assert after <= 1.5 * before
    # 3 s at 10 ×, every time: it drops what it cannot draw instead of falling behind
    assert max(n for n, _ in lags) <= 300


HISTORY_CONFLICT = """
const doc = Bokeh.documents[0];
const conflict = doc.get_model_by_name('history_conflict');
return {visible: conflict.visible, text: conflict.text,
        alert_ids: Array.from(doc.get_model_by_name('alerts').data.id)};
"""


def test_a_history_from_two_answerers_is_named_on_the_page_not_merged(
        router: str, creds: Path, spawn: Spawn, client: zenoh.Session, browser: Any) -> None:
    """rig1's history answered by the monitor (3 alerts) and by a second session with its
    credentials (200 forged ones): the page names both sessions and lists no alert."""
    with ZenohBus(router, "rig1", "monitor", creds) as monitor, \
            ZenohBus(router, "rig1", "monitor", creds) as forger, \
            ZenohViewerBus(router, "alerts", creds) as viewer:
        answerers = [Answerer(monitor, HISTORY, stored("rig1", 3, said="real")),
                     Answerer(forger, HISTORY, stored("rig1", 200, said="forged"))]
        try:
            until(lambda: len(viewer.get(keys.topic("rig1", HISTORY))) == 203)
            open_page(browser, dashboard(spawn, router, client))
            shown = wait_for("the conflict on the page", lambda: (
                s := browser.execute_script(HISTORY_CONFLICT)) and s["visible"] and s, 60)
            assert "stored alerts not shown" in shown["text"]
            for bus in (monitor, forger):
                assert str(bus.session.zid()) in shown["text"], shown["text"]
            assert shown["alert_ids"] == []
        finally:
            for answerer in answerers:
                answerer.stop()
