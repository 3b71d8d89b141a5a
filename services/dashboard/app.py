"""The dashboard's Bokeh document: one per browser page, drawn from the shared rig views.

Every model a test (or a curious user) may want carries a ``name``; from the page,
``Bokeh.documents[0].get_model_by_name("trace").data`` is what the page shows. Sources:

=============  =========================================================  ===============
name           what                                                       update
=============  =========================================================  ===============
trace          fused torsional acceleration (m/s²) vs shaft angle (deg)   replaced
spectrum       its order spectrum (m/s²), log scale, mesh orders marked   replaced
pwvd, swt      residual pseudo-WVD / SWT image (dB), angle × order        replaced
control        error amplitude per order (dB re 1 m/s²), command (N)      streamed
drive          the latest actuator forces (N) vs shaft angle              replaced
allocation     the allocator's peak force (N) vs revolution               streamed
indicator      the chosen condition indicator vs revolution               streamed
alerts         the alert list, newest first                               replaced
clock          the first and last revolution of the trace                 replaced
=============  =========================================================  ===============

Divs ``status`` (revolution, dropped frames, rejected messages), ``banner`` (active alarms),
``history_conflict`` (shown instead of the stored alerts when more than one session answered
the rig's history: RigView.history_conflict) and ``services`` (liveliness and health) hold
text.
"""

from __future__ import annotations

import html
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from bokeh.core.properties import value
from bokeh.document import Document
from bokeh.layouts import column, row
from bokeh.models import ColumnDataSource, CustomJS, LinearColorMapper, Range1d
from bokeh.models.annotations import BoxAnnotation, Span
from bokeh.models.widgets import DataTable, Div, HTMLTemplateFormatter, Select, TableColumn
from bokeh.palettes import Category10, Viridis256
from bokeh.plotting import figure

from meshguard.services.rig_view import RigView

RENDER_MS = 1000  # a page redraws once a second, whatever the bus rate
ACK_TIMEOUT_S = 10.0  # a page that has not acknowledged a redraw for this long gets the next
ALERT_MS = 100  # new alerts go to the page this often, ahead of the redraws
ALERT_QUIET_S = 2.0  # after new alerts are sent, no redraw for this long: the page shows them
STATUS_EVERY = 3  # redraws between updates of the status text (DOM changes cost the page most)
TRACE_POINTS = 1200  # drawn points of the trace (min/max decimated)
SPECTRUM_POINTS = 800
DRIVE_POINTS = 256
ROWS_PER_RENDER = 8  # history rows streamed per redraw (spread over the revolutions since)
ROLLOVER = 1500  # history rows a page keeps
ALERT_ROWS = 200
MAX_ORDERS = 4  # controlled orders drawn
WIDTH = 680  # px of a plot: fixed sizes spare the page a relayout on every redraw
SEVERITY_COLOUR = {"info": "#2c7fb8", "warning": "#e6a100", "alarm": "#d62728"}


@dataclass(frozen=True)
class Counters:
    """The hub's own counts shown on every page."""

    dropped: int
    rejected: int


class DashboardDoc:
    """One page: its sources and what was sent to it last."""

    def __init__(self, doc: Document, *, views: Callable[[], dict[str, RigView]],
                 counters: Callable[[], Counters], rig: str, force_limit_n: float) -> None:
        self.doc, self.views, self.counters = doc, views, counters
        self.rig = rig
        self.indicator = "residual_ratio"
        self._sent: dict[str, object] = {}
        self._redraws = 0  # sent to the page
        self._acked = 0  # redraws the page has applied
        self._sent_at = 0.0
        self.skipped = 0  # redraws not sent because the page had not applied the last one
        self._quiet_until = 0.0  # no redraw before this (monotonic s): new alerts go first
        colours = Category10[10]

        self.title = Div(text="<b>MeshGuard</b>", name="title")
        self.select = Select(title="rig", value=rig, options=[rig], name="rig", width=160)
        self.select.on_change("value", lambda _a, _o, new: self._switch(rig=new))
        self.status = Div(text="waiting for the bus…", name="status")
        self.banner = Div(text="", name="banner", visible=False, width=2 * WIDTH,
                          styles={"background": SEVERITY_COLOUR["alarm"], "color": "white",
                                  "padding": "6px 10px", "font-weight": "bold"})
        self.history_conflict = Div(text="", name="history_conflict", visible=False,
                                    width=2 * WIDTH,
                                    styles={"border": f"2px solid {SEVERITY_COLOUR['alarm']}",
                                            "padding": "6px 10px"})

        self.trace = ColumnDataSource({"x": [], "y": []}, name="trace")
        trace = _figure(title="torsional acceleration (fused), the last revolutions",
                        x_axis_label="shaft angle (deg) from the first one's start",
                        y_axis_label="m/s²")
        # the revolutions drawn, for a test or a script (a text on the page would cost a
        # relayout on every redraw)
        self.clock = ColumnDataSource({"first_rev": [], "last_rev": [], "redraw": []},
                                      name="clock")
        # the page acknowledges each redraw it has applied (clock.tags = [its number]), so a
        # slow page is sent the latest state when it is ready, never a growing backlog
        self.clock.js_on_change("data", CustomJS(args={"clock": self.clock}, code=(
            "const n = clock.data.redraw; if (n.length) clock.tags = [n[0]];")))
        self.clock.on_change("tags", self._on_ack)
        trace.line("x", "y", source=self.trace, line_width=1)

        self.spectrum = ColumnDataSource({"order": [], "amp": []}, name="spectrum")
        spectrum = _figure(title="order spectrum", x_axis_label="shaft order",
                          y_axis_label="m/s²", y_axis_type="log")
        spectrum.line("order", "amp", source=self.spectrum)
        self.mesh_spans = [Span(location=0, dimension="height", line_dash="dashed",
                                line_color=colours[3], line_alpha=0.6) for _ in range(3)]
        for span in self.mesh_spans:
            spectrum.add_layout(span)

        mapper = LinearColorMapper(palette=Viridis256, low=-40.0, high=0.0)
        self.images: dict[str, ColumnDataSource] = {}
        self.fault_spans: dict[str, Span] = {}
        image_figs = []
        for kernel, label in (("pwvd", "residual pseudo-WVD"), ("swt", "residual SWT")):
            src = ColumnDataSource({"image": [], "dh": [], "rev": []}, name=kernel)
            fig = _figure(title=label, x_axis_label="shaft angle (deg)",
                         y_axis_label="shaft order", x_range=(0, 360))
            fig.image(image="image", x=0, y=0, dw=360, dh="dh", source=src,
                      color_mapper=mapper)
            span = Span(location=0, dimension="height", line_color="white", line_width=2,
                        line_dash="dashed", visible=False, name=f"{kernel}_fault")
            fig.add_layout(span)
            self.images[kernel], self.fault_spans[kernel] = src, span
            image_figs.append(fig)

        slots: dict[str, list[float]] = {f"{kind}{i}": [] for kind in ("e", "c")
                                         for i in range(MAX_ORDERS)}
        self.control = ColumnDataSource({"rev": [], **slots}, name="control")
        error = _figure(title="error amplitude per order", x_axis_label="revolution",
                       y_axis_label="dB re 1 m/s²")
        command = _figure(title="commanded force per order", x_axis_label="revolution",
                         y_axis_label="N")
        self.order_lines = []
        for i in range(MAX_ORDERS):
            for fig, kind in ((error, "e"), (command, "c")):
                line = fig.line("rev", f"{kind}{i}", source=self.control, color=colours[i],
                                legend_label=f"slot {i}", visible=False)
                self.order_lines.append((i, fig, line))
        for fig in (error, command):
            fig.legend.location = "top_right"
            fig.legend.click_policy = "hide"

        self.drive = ColumnDataSource({"angle": [], "f0": [], "f1": [], "f2": []}, name="drive")
        drive = _figure(title="actuator forces (latest drive)", x_axis_label="shaft angle (deg)",
                       y_axis_label="N")
        for i in range(3):
            drive.line("angle", f"f{i}", source=self.drive, color=colours[i],
                       legend_label=f"actuator {i}")
        drive.legend.location = "top_right"

        self.allocation = ColumnDataSource({"rev": [], "peak": []}, name="allocation")
        allocation = _figure(title="allocator peak force", x_axis_label="revolution",
                            y_axis_label="N")
        allocation.line("rev", "peak", source=self.allocation, legend_label="peak")
        allocation.add_layout(Span(location=force_limit_n, dimension="width",
                                   line_color=colours[3], line_dash="dashed"))
        allocation.legend.location = "top_right"

        self.ind_select = Select(title="indicator", value=self.indicator,
                                 options=[self.indicator], name="indicator_select", width=220)
        self.ind_select.on_change("value", lambda _a, _o, new: self._switch(indicator=new))
        self.ind = ColumnDataSource({"rev": [], "value": []}, name="indicator")
        self.ind_fig = _figure(title="condition indicator", x_axis_label="revolution")
        self.ind_fig.line("rev", "value", source=self.ind)
        self.band = BoxAnnotation(fill_alpha=0.12, fill_color=colours[2], visible=False,
                                  name="band")
        self.threshold = Span(location=0, dimension="width", line_color=colours[3],
                              line_dash="dashed", visible=False, name="threshold")
        self.ind_fig.add_layout(self.band)
        self.ind_fig.add_layout(self.threshold)

        self.services = Div(text="", name="services", width=WIDTH)

        self.alerts = ColumnDataSource(
            {k: [] for k in ("id", "rev", "severity", "colour", "kind", "angle", "tooth",
                             "message")}, name="alerts")
        sev = HTMLTemplateFormatter(template='<span style="color:<%= colour %>;font-weight:'
                                             'bold"><%= value %></span>')
        table = DataTable(source=self.alerts, name="alert_table", height=240,
                          width=2 * WIDTH, index_position=None, columns=[
                              TableColumn(field="rev", title="rev", width=60),
                              TableColumn(field="severity", title="severity", formatter=sev,
                                          width=80),
                              TableColumn(field="kind", title="kind", width=140),
                              TableColumn(field="angle", title="angle (deg)", width=80),
                              TableColumn(field="tooth", title="tooth", width=50),
                              TableColumn(field="message", title="message", width=700)])

        doc.title = "MeshGuard"
        doc.add_root(column(
            row(self.title, self.select, self.status),
            self.banner,
            self.history_conflict,
            row(trace, spectrum),
            row(*image_figs),
            row(error, command),
            row(drive, allocation),
            row(column(self.ind_select, self.ind_fig),
                self.services),
            Div(text="<b>alerts</b>"), table,
            ))
        doc.add_root(self.clock)
        self.update()
        doc.add_periodic_callback(self.update, RENDER_MS)
        doc.add_periodic_callback(self.alerts_now, ALERT_MS)

    # -- switching ---------------------------------------------------------------------------
    def _switch(self, *, rig: str | None = None, indicator: str | None = None) -> None:
        """Show another rig or indicator: everything is sent afresh."""
        if rig is not None:
            self.rig = rig
        if indicator is not None:
            self.indicator = indicator
        self._sent.clear()
        for src in (self.control, self.allocation, self.ind):
            src.data = {k: [] for k in src.data}
        self.update()

    # -- drawing ----------------------------------------------------------------------------
    def _on_ack(self, _attr: str, _old: object, new: object) -> None:
        if isinstance(new, list) and new and isinstance(new[0], int):
            self._acked = max(self._acked, new[0])

    def update(self) -> None:
        """Redraw, unless the page has not applied the last redraw yet (then it is skipped
        and counted, up to ``ACK_TIMEOUT_S``); all changes of a redraw go as one message."""
        now = time.monotonic()
        if now < self._quiet_until or (self._acked < self._redraws
                                       and now - self._sent_at < ACK_TIMEOUT_S):
            self.skipped += 1
            return
        self._redraws += 1
        self._sent_at = time.monotonic()
        self.doc.hold("combine")
        try:
            self._update()
            self.clock.data = {**self.clock.data, "redraw": [self._redraws]}
        finally:
            self.doc.unhold()

    def _update(self) -> None:
        views = self.views()
        rigs = sorted(views)
        if rigs and self.select.options != rigs:
            self.select.options = rigs
        if self.rig not in views and rigs:
            self.select.value = rigs[0]  # calls _switch
            return
        view = views.get(self.rig)
        counters = self.counters()
        if view is None:
            self.status.text = (f"rig <b>{html.escape(self.rig)}</b>: nothing heard yet · "
                                f"dropped {counters.dropped} frames")
            return
        self._status(view, counters)
        # the live trace (and the clock, the page's newest revolution) every redraw, the
        # other plots in turn: each plot drawn costs the page far more than its data (the
        # first redraws, before the page acknowledges any, draw everything)
        self._trace(view)
        turn = self._redraws % 3 if self._acked else None
        if turn in (None, 0):
            self._images(view)
        if turn in (None, 1):
            self._control(view)
        if turn in (None, 2):
            self._drive(view)
            self._indicator(view)
        self._alerts(view)
        self.services.text = _services_html(view)

    def alerts_now(self) -> None:
        """Send new alerts at once (a small message), whether or not a redraw is due."""
        view = self.views().get(self.rig)
        if view is None:
            return
        self.doc.hold("combine")
        try:
            if self._alerts(view):
                self._quiet_until = time.monotonic() + ALERT_QUIET_S
        finally:
            self.doc.unhold()

    def _changed(self, key: str, token: object) -> bool:
        """Whether ``token`` differs from what was last sent under ``key`` (then remember it)."""
        if self._sent.get(key, _NOTHING) == token:
            return False
        self._sent[key] = token
        return True

    def _status(self, view: RigView, counters: Counters) -> None:
        if self._redraws % STATUS_EVERY != 1:
            return
        self.status.text = (
            f"rig <b>{html.escape(view.rig)}</b> · dropped {counters.dropped + self.skipped} "
            f"frames ({self.skipped} redraws the page was too busy for) · "
            f"rejected {counters.rejected} · lost revolutions {view.lost_revs}")

    def _trace(self, view: RigView) -> None:
        if not self._changed("trace", view.trace.last_rev):
            return
        first, x, y = view.trace_xy(TRACE_POINTS)
        self.trace.data = {"x": x, "y": y}
        self.clock.data = {"first_rev": [first], "last_rev": [view.trace.last_rev],
                           "redraw": [self._redraws]}
        order, amp = view.spectrum(SPECTRUM_POINTS)
        self.spectrum.data = {"order": order, "amp": amp}
        if self._changed("teeth", view.teeth):
            for k, span in enumerate(self.mesh_spans, start=1):
                span.location = k * view.teeth

    def _images(self, view: RigView) -> None:
        for kernel, src in self.images.items():
            frame = view.tfd.get((kernel, "residual"))
            angle = view.fault_angle(kernel)
            span = self.fault_spans[kernel]
            if angle is not None and math.isfinite(angle):
                span.location, span.visible = angle, True
            if frame is None or not self._changed(f"tfd-{kernel}", (frame.rev, frame.t_ns)):
                continue
            src.data = {"image": [frame.image.astype(np.float32)], "dh": [frame.order_max],
                        "rev": [frame.rev]}

    def _stream(self, key: str, src: ColumnDataSource, last_rev: int | None,
                rows: Callable[[int | None], dict[str, np.ndarray]]) -> None:
        """Stream the rows after those sent under ``key``; start afresh after a restart."""
        sent = self._sent.get(key)
        if last_rev is None or sent == last_rev:
            return
        if isinstance(sent, int) and last_rev < sent:
            src.data = {k: [] for k in src.data}
            sent = None
        new = rows(sent if isinstance(sent, int) else None)
        if len(new["rev"]):
            src.stream(new, rollover=ROLLOVER)
        self._sent[key] = last_rev

    def _control(self, view: RigView) -> None:
        orders = view.orders[:MAX_ORDERS]
        if self._changed("orders", orders):
            for i, fig, line in self.order_lines:
                line.visible = i < len(orders)
                for item in fig.legend.items:
                    if line in item.renderers:
                        item.visible = line.visible
                        if line.visible:
                            item.label = value(f"order {orders[i]}")

        def rows(after: int | None) -> dict[str, np.ndarray]:
            revs, cols = view.control.since(after, ROWS_PER_RENDER)
            out = {"rev": revs}
            for i in range(MAX_ORDERS):
                for kind, prefix in (("e", "err_"), ("c", "cmd_")):
                    name = f"{prefix}{orders[i]}" if i < len(orders) else ""
                    out[f"{kind}{i}"] = cols.get(name, np.full(len(revs), np.nan))
            return out

        self._stream("control", self.control, view.control.last_rev, rows)

        def alloc_rows(after: int | None) -> dict[str, np.ndarray]:
            revs, cols = view.allocation.since(after, ROWS_PER_RENDER)
            return {"rev": revs, "peak": cols.get("peak_force_n", np.full(len(revs), np.nan))}

        self._stream("allocation", self.allocation, view.allocation.last_rev, alloc_rows)

    def _drive(self, view: RigView) -> None:
        drive = view.drive
        if drive is None or not self._changed("drive", (drive.rev, drive.t_ns)):
            return
        spr = drive.forces.shape[1]
        keep = np.linspace(0, spr - 1, min(spr, DRIVE_POINTS)).astype(int)
        self.drive.data = {"angle": 360.0 * keep / spr,
                           **{f"f{i}": drive.forces[i, keep] for i in range(3)}}

    def _indicator(self, view: RigView) -> None:
        names = sorted(view.indicators.columns)
        if names and self.ind_select.options != names:
            self.ind_select.options = names
        if names and self.indicator not in names:
            self.ind_select.value = "kurtosis" if "kurtosis" in names else names[0]
            return
        name = self.indicator

        def rows(after: int | None) -> dict[str, np.ndarray]:
            revs, cols = view.indicators.since(after, ROWS_PER_RENDER)
            return {"rev": revs, "value": cols.get(name, np.full(len(revs), np.nan))}

        self._stream("indicator", self.ind, view.indicators.last_rev, rows)
        self.ind_fig.title.text = f"condition indicator: {name}"
        band = view.band(name)
        if band is not None and self._changed("band", (name, band)):
            self.band.bottom, self.band.top, self.band.visible = band.low, band.high, True
        threshold = view.threshold(name)
        if threshold is not None:
            self.threshold.location, self.threshold.visible = threshold, True
        elif self.threshold.visible:
            self.threshold.visible = False

    def _alerts(self, view: RigView) -> bool:
        """Send the alert list, banner and history conflict if they changed; whether they
        did."""
        alerts = view.alerts.newest_first()[:ALERT_ROWS]
        if not self._changed("alerts", (tuple(a.id for a in alerts), view.history_conflict)):
            return False
        conflict = view.history_conflict
        self.history_conflict.visible = conflict is not None
        self.history_conflict.text = "" if conflict is None else (
            f"<b>stored alerts not shown</b>: {html.escape(conflict)}")
        self.alerts.data = {
            "id": [a.id for a in alerts], "rev": [a.rev for a in alerts],
            "severity": ["cleared" if a.cleared else a.severity for a in alerts],
            "colour": [SEVERITY_COLOUR[a.severity] for a in alerts],
            "kind": [a.kind for a in alerts],
            "angle": ["" if a.angle_deg is None else f"{a.angle_deg:.1f}" for a in alerts],
            "tooth": ["" if a.tooth is None else str(a.tooth) for a in alerts],
            "message": [a.message for a in alerts]}
        alarms = view.alerts.alarms()
        self.banner.visible = bool(alarms)
        self.banner.text = "<br>".join(
            f"ALARM rev {a.rev}: {html.escape(a.kind)}"
            + ("" if a.angle_deg is None else f" at {a.angle_deg:.0f}°")
            + f": {html.escape(a.message)}" for a in alarms)
        return True


_NOTHING = object()


def _figure(*, title: str, x_axis_label: str, y_axis_label: str = "",
            y_axis_type: str = "linear", x_range: tuple[float, float] | None = None,
            name: str | None = None) -> figure:
    """A live plot: no toolbar (each would be DOM the page restyles on every change)."""
    fig = figure(title=title, x_axis_label=x_axis_label, y_axis_label=y_axis_label,
                 y_axis_type=y_axis_type, width=WIDTH, height=250, min_border_left=70,
                 tools="", toolbar_location=None, name=name)
    if x_range is not None:
        fig.x_range = Range1d(*x_range)
    return fig


def _services_html(view: RigView) -> str:
    """Liveliness and health of a rig's services as an HTML list."""
    lines = []
    for service, up in view.service_status().items():
        colour = "#2ca02c" if up else SEVERITY_COLOUR["alarm"]
        lines.append(f"<li><span style='color:{colour}'>●</span> {html.escape(service)}: "
                     f"{'up' if up else 'down'}</li>")
    c, a = view.controller, view.allocator
    if c is not None:
        lines.append(f"<li>controller: mode {html.escape(c.mode)}, late {c.late}, "
                     f"rejected {c.rejected}, gaps {c.gaps}"
                     f"{', DIVERGED' if c.diverged else ''}</li>")
    if a is not None:
        lines.append(f"<li>allocator: rejected {a.rejected}, stale {a.stale}"
                     f"{', clipped' if a.clipped else ''}"
                     f"{', WATCHDOG' if a.watchdog else ''}</li>")
    return "<b>services</b><ul style='margin:4px 0'>" + "".join(lines) + "</ul>"
