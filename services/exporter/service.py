"""``meshguard run exporter``: Prometheus metrics of every rig, read-only.

A :class:`meshguard.services.rig_feed.RigFeed` (subscriptions to ``control/state``,
``monitor/alerts`` and
``monitor/metrics`` of every rig, the alert history, liveliness; nothing published) keeps a
rig view per rig; ``/metrics`` (prometheus-client's server on its own thread) renders the
views at scrape time, every series labelled with its ``rig``:

=====================================  =====================================================
series                                 labels, meaning
=====================================  =====================================================
meshguard_indicator                    name: the monitor's latest condition indicators
meshguard_error_amplitude_db           order: controller error amplitude, dB re 1 m/s²
meshguard_command_force_newtons        order: commanded force amplitude |w + i v|
meshguard_controller_mode              mode: 1 for the controller's current mode
meshguard_revolution                   the controller's latest revolution
meshguard_late_commands_total          commands the controller counted late
meshguard_rejected_messages_total      service: messages a service rejected
meshguard_dropped_messages_total       service: messages a service lost (gaps, stale)
meshguard_alerts_active                kind, severity: 1 while an alert of that kind is active
meshguard_alerts_total                 kind, severity: alerts raised (clearings not counted)
meshguard_service_up                   service: 1 while a process of it is alive
=====================================  =====================================================

The exporter's own counts (``meshguard_exporter_rejected_messages_total``,
``meshguard_exporter_lost_messages_total``) carry no rig label.
"""

from __future__ import annotations

import logging
import threading
import typing
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

from prometheus_client import start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector, CollectorRegistry

from meshguard.common.config import Config
from meshguard.common.transport.viewer import ZenohViewerBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Mode
from meshguard.services.rig_feed import RigFeed
from meshguard.services.rig_view import RigView, amplitude_db, controller_orders

log = logging.getLogger("meshguard.exporter")
TOPICS = (keys.CONTROL_STATE, keys.MONITOR_ALERTS, keys.MONITOR_METRICS)
MODES = typing.get_args(Mode)  # every controller mode, 0 or 1
PUMP_S = 0.1
PUMP_BUDGET_S = 0.05


def families(views: dict[str, RigView], *, rejected: int, lost: int) -> list[Metric]:
    """The metric families of ``views`` (pure: what ``/metrics`` shows)."""
    def gauge(name: str, doc: str, labels: tuple[str, ...] = ()) -> GaugeMetricFamily:
        return GaugeMetricFamily(name, doc, labels=("rig", *labels))

    def counter(name: str, doc: str, labels: tuple[str, ...] = ()) -> CounterMetricFamily:
        return CounterMetricFamily(name, doc, labels=("rig", *labels))

    indicator = gauge("meshguard_indicator", "latest condition indicator of the monitor "
                      "(unit in the name where it has one)", ("name",))
    error = gauge("meshguard_error_amplitude_db", "controller error amplitude per order, "
                  "dB re 1 m/s^2", ("order",))
    command = gauge("meshguard_command_force_newtons", "commanded force amplitude per order",
                    ("order",))
    mode = gauge("meshguard_controller_mode", "1 for the controller's current mode", ("mode",))
    revolution = gauge("meshguard_revolution", "the controller's latest revolution")
    late = counter("meshguard_late_commands", "control commands counted late")
    rejected_by = counter("meshguard_rejected_messages", "messages rejected by a service",
                          ("service",))
    dropped_by = counter("meshguard_dropped_messages", "messages lost by a service (gaps, "
                         "stale)", ("service",))
    active = gauge("meshguard_alerts_active", "1 while an alert of this kind is active",
                   ("kind", "severity"))
    raised = counter("meshguard_alerts", "alerts raised (clearings not counted)",
                     ("kind", "severity"))
    up = gauge("meshguard_service_up", "1 while a process of the service is alive",
               ("service",))
    for rig, view in sorted(views.items()):
        if view.metrics is not None:
            for name, value in sorted(view.metrics.values.items()):
                indicator.add_metric([rig, name], value)
        c = view.controller
        if c is not None:
            orders, err, w, v = controller_orders(c)
            for order, db, a, b in zip(orders, amplitude_db(err), w, v, strict=True):
                error.add_metric([rig, str(order)], float(db))
                command.add_metric([rig, str(order)], float(abs(complex(a, b))))
            for m in sorted({*MODES, c.mode}):
                mode.add_metric([rig, m], float(m == c.mode))
            revolution.add_metric([rig], c.rev)
            late.add_metric([rig], c.late)
            rejected_by.add_metric([rig, "controller"], c.rejected)
            dropped_by.add_metric([rig, "controller"], c.gaps)
        a_state = view.allocator
        if a_state is not None:
            rejected_by.add_metric([rig, "allocator"], a_state.rejected)
            dropped_by.add_metric([rig, "allocator"], a_state.stale)
        if view.metrics is not None and "rejected" in view.metrics.values:
            rejected_by.add_metric([rig, "monitor"], view.metrics.values["rejected"])
        for alert in view.alerts.active().values():
            active.add_metric([rig, alert.kind, alert.severity], 1.0)
        counts = Counter((a.kind, a.severity) for a in view.alerts.by_id.values()
                         if not a.cleared)
        for (kind, severity), n in sorted(counts.items()):
            raised.add_metric([rig, kind, severity], n)
        for service, alive in view.service_status().items():
            up.add_metric([rig, service], float(alive))
    own_rejected = CounterMetricFamily("meshguard_exporter_rejected_messages",
                                       "messages the exporter rejected", value=rejected)
    own_lost = CounterMetricFamily("meshguard_exporter_lost_messages",
                                   "messages the exporter lost (overflow, budget, gaps)",
                                   value=lost)
    return [indicator, error, command, mode, revolution, late, rejected_by, dropped_by, active,
            raised, up, own_rejected, own_lost]


class RigCollector(Collector):
    """Renders the feed's views at scrape time (under the lock the pump holds)."""

    def __init__(self, feed: RigFeed, lock: threading.Lock) -> None:
        self.feed, self.lock = feed, lock

    def collect(self) -> Iterator[Metric]:
        with self.lock:
            yield from families(self.feed.views, rejected=self.feed.rejected,
                                lost=self.feed.lost)


def run(cfg: Config, stop: threading.Event, credentials: Path, *,
        address: str = "127.0.0.1") -> int:
    """Serve ``/metrics`` on ``cfg.bus.exporter_port`` until ``stop``, connected as the
    read-only identity from ``credentials``."""
    port = cfg.bus.exporter_port
    lock = threading.Lock()
    with ZenohViewerBus(cfg.bus.router_endpoint, "exporter", credentials, stop=stop) as bus:
        feed = RigFeed(bus, "exporter", topics=TOPICS, new_view=lambda rig: RigView(
            rig, teeth=cfg.gear.teeth, gravity_m_per_s2=cfg.sensors.gravity_m_per_s2))
        registry = CollectorRegistry(auto_describe=False)
        registry.register(RigCollector(feed, lock))
        try:
            server, thread = start_http_server(port, addr=address, registry=registry)
        except OSError as exc:
            log.error("cannot serve on %s:%d: %s", address, port, exc)
            return 1
        bus.declare_alive(feed.health_source(cfg.rig, "exporter"))
        log.info("exporter serving http://%s:%d/metrics for every rig on %s", address, port,
                 cfg.bus.router_endpoint)
        try:
            while not stop.wait(PUMP_S):
                with lock:
                    feed.pump(PUMP_BUDGET_S)
        finally:
            server.shutdown()
            thread.join(timeout=5)
    return 0
