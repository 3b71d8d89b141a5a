"""``meshguard run dashboard``: the live web dashboard, a read-only subscriber of every rig.

One read-only viewer bus (``meshguard.common.transport.viewer``) feeds the rig views
(``meshguard.services.rig_feed``: subscriptions, history and sensor-info queries, liveliness;
nothing is published). A Bokeh server runs in this process on
its own thread and tornado IOLoop: every ``PUMP_MS`` a loop callback drains the bounded inboxes
into the views within a time budget (what it cannot take in time is dropped and counted), and
each page redraws from the views (``app.DashboardDoc``), decimated. Everything the views hold
is touched on the IOLoop thread only. Bokeh's JavaScript is served by the server itself, so
the page needs no internet.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from pathlib import Path

from bokeh.application import Application
from bokeh.application.handlers.function import FunctionHandler
from bokeh.document import Document
from bokeh.server.server import Server
from tornado.ioloop import IOLoop, PeriodicCallback

from meshguard.common.config import Config
from meshguard.common.transport.viewer import ViewerBus, ZenohViewerBus
from meshguard.services.rig_feed import RigFeed
from meshguard.services.rig_view import RigView

from .app import Counters, DashboardDoc

log = logging.getLogger("meshguard.dashboard")
PUMP_MS = 50
PUMP_BUDGET_S = 0.025  # half of each pump period at most goes to taking messages in
START_TIMEOUT_S = 15.0


class Hub:
    """The rig views and the feed behind every page (IOLoop thread only)."""

    def __init__(self, cfg: Config, bus: ViewerBus) -> None:
        self.cfg = cfg
        self.feed = RigFeed(bus, "dashboard", new_view=self.new_view)
        self.feed.on_alert = lambda alert, live: log.info(
            "%s alert %s (%s, rev %d)", "live" if live else "stored", alert.id, alert.severity,
            alert.rev)

    def new_view(self, rig: str) -> RigView:
        return RigView(rig, teeth=self.cfg.gear.teeth,
                       gravity_m_per_s2=self.cfg.sensors.gravity_m_per_s2)

    def pump(self) -> None:
        self.feed.pump(PUMP_BUDGET_S)

    def counters(self) -> Counters:
        return Counters(dropped=self.feed.overflow + self.feed.dropped,
                        rejected=self.feed.rejected)

    def make_document(self, doc: Document) -> None:
        DashboardDoc(doc, views=lambda: self.feed.views, counters=self.counters,
                     rig=self.cfg.rig, force_limit_n=self.cfg.allocator.max_force_n)


class WebServer:
    """The Bokeh server on a thread of its own; :meth:`start` raises OSError (port taken)."""

    def __init__(self, hub: Hub, address: str, port: int) -> None:
        self.hub, self.address, self.port = hub, address, port
        self._loop: IOLoop | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, name="dashboard-web", daemon=True)

    def start(self) -> None:
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise OSError(f"the web server did not start within {START_TIMEOUT_S} s")
        if self._error is not None:
            raise self._error

    def _serve(self) -> None:
        asyncio.set_event_loop(asyncio.new_event_loop())
        loop = IOLoop.current()
        origins = [f"{host}:{self.port}" for host in {"localhost", "127.0.0.1", self.address}]
        try:
            server = Server({"/": Application(FunctionHandler(self.hub.make_document))},
                            io_loop=loop, address=self.address, port=self.port,
                            allow_websocket_origin=origins)
            server.start()
        except BaseException as exc:  # port in use, bad address: reported by start()
            self._error = exc
            self._ready.set()
            return
        pump = PeriodicCallback(self.hub.pump, PUMP_MS)
        pump.start()
        self._loop = loop
        self._ready.set()
        loop.start()
        pump.stop()
        server.stop()
        loop.close(all_fds=False)

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.add_callback(self._loop.stop)
        self._thread.join(timeout=10)


def run(cfg: Config, stop: threading.Event, credentials: Path, *,
        address: str = "127.0.0.1") -> int:
    """Serve the dashboard on ``cfg.bus.dashboard_port`` until ``stop``, connected as the
    read-only identity from ``credentials``."""
    port = cfg.bus.dashboard_port
    with ZenohViewerBus(cfg.bus.router_endpoint, "dashboard", credentials, stop=stop) as bus:
        hub = Hub(cfg, bus)
        web = WebServer(hub, address, port)
        try:
            web.start()
        except OSError as exc:
            log.error("cannot serve on %s:%d: %s", address, port, exc)
            return 1
        bus.declare_alive(hub.feed.health_source(cfg.rig, "dashboard"))
        log.info("dashboard serving http://%s:%d/ for every rig on %s", address, port,
                 cfg.bus.router_endpoint)
        stop.wait()
        web.stop()
    return 0

