"""The rig view behind the dashboard and the exporter: decimation, history rings, the fused
trace and its spectrum, the alert book, liveliness."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from meshguard.common.model import sensors
from meshguard.common.wire.messages import Alert, ControllerState, SampleBlock
from meshguard.services.rig_view import (
    AlertBook,
    History,
    RigView,
    controller_orders,
    minmax_decimate,
    peak_decimate,
    spread,
)

SPR = 512


@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=3000), st.integers(2, 500))
def test_minmax_decimation_keeps_the_extremes_in_order(values: list[float], points: int) -> None:
    y = np.array(values)
    x = np.arange(len(y), dtype=float)
    dx, dy = minmax_decimate(x, y, points)
    assert len(dx) <= max(points, 2) or len(dx) == len(y)
    assert dy.max() == y.max() and dy.min() == y.min()
    assert np.all(np.diff(dx) > 0)


def test_peak_decimation_keeps_every_line_of_a_spectrum() -> None:
    orders = np.arange(1, 2049) / 4
    amp = np.full(len(orders), 1e-3)
    amp[[63, 127, 191]] = [1.0, 0.3, 0.1]  # orders 16, 32, 48
    x, y = peak_decimate(orders, amp, 100)
    assert len(x) <= 100
    for order, a in ((16, 1.0), (32, 0.3), (48, 0.1)):
        assert y[np.argmin(np.abs(x - order))] == a


def test_spread_includes_the_latest_row() -> None:
    idx = spread(1000, 8)
    assert len(idx) <= 8 and idx[-1] == 999 and idx[0] == 0
    assert list(spread(3, 8)) == [0, 1, 2]


def test_history_ring_columns_restart_and_decimation() -> None:
    h = History(capacity=100)
    for rev in range(250):
        h.append(rev, {"a": float(rev), **({"b": 1.0} if rev >= 200 else {})})
    assert len(h) == 100 and h.last_rev == 249
    revs, cols = h.since(None, 1000)
    assert list(revs) == list(range(150, 250))
    assert np.isnan(cols["b"][:50]).all() and (cols["b"][50:] == 1.0).all()
    revs, cols = h.since(240, 4)
    assert len(revs) == 4 and revs[-1] == 249 and revs[0] > 240
    assert list(cols["a"]) == list(revs)
    h.append(249, {"a": -1.0})  # the same revolution again replaces it
    assert h.last_rev == 249 and h.since(248, 10)[1]["a"][-1] == -1.0 and len(h) == 100
    h.append(3, {"a": 3.0})  # the sensor node restarted
    assert len(h) == 1 and list(h.since(None, 10)[0]) == [3]
    assert list(h.first_values("a", 10)) == [3.0]


def controller_state(orders: tuple[int, ...], **arrays: list[float]) -> ControllerState:
    fields = {name: np.asarray(arrays.get(name, [0.0] * len(orders)), dtype=float) for name in
              ("error_amplitude", "command_w", "command_v", "path_re", "path_im")}
    return ControllerState(rig="rig1", seq=0, rev=5, mode="adaptive", cost=1.0, late=0,
                           rejected=0, gaps=0, clipped=False, watchdog=False, diverged=False,
                           orders=orders, **fields)


def test_controller_orders_are_sorted() -> None:
    state = controller_state((32, 16), error_amplitude=[0.5, 1.0], command_w=[0.0, 3.0],
                             command_v=[1.0, 4.0])
    orders, err, w, v = controller_orders(state)
    assert orders == (16, 32)
    assert list(err) == [1.0, 0.5] and list(w) == [3.0, 0.0] and list(v) == [4.0, 1.0]
    view = RigView("rig1", teeth=16, gravity_m_per_s2=9.81)
    view.apply(state)
    _, cols = view.control.since(None, 10)
    assert cols["err_16"][0] == pytest.approx(0.0) and cols["err_32"][0] == pytest.approx(
        20 * np.log10(0.5))
    assert cols["cmd_16"][0] == pytest.approx(5.0)


def blocks(revs: range, torsional: np.ndarray, *, block: int = 64) -> list[SampleBlock]:
    """Sample blocks of three gear-mounted sensors that see ``torsional`` (m/s², one
    revolution, repeated) plus gravity."""
    out = []
    first = revs.start * SPR
    n = len(revs) * SPR
    index = np.arange(first, first + n)
    theta = 2 * np.pi * index / SPR
    trig = sensors.sensor_trig(theta)
    zeros = np.zeros(n)
    readings = sensors.readings(trig, np.tile(torsional, len(revs)), zeros, zeros, 9.81)
    for seq, start in enumerate(range(0, n, block)):
        out.append(SampleBlock(rig="rig1", seq=seq, first_index=first + start, fs_hz=5120.0,
                               samples_per_rev=SPR, angle_rad=float(theta[start]),
                               samples=readings[:, start:start + block]))
    return out


def test_trace_is_the_fused_torsional_signal_and_its_spectrum_shows_order_16() -> None:
    theta = 2 * np.pi * np.arange(SPR) / SPR
    signal = 0.7 * np.cos(16 * theta) + 0.1 * np.sin(48 * theta)
    view = RigView("rig1", teeth=16, gravity_m_per_s2=9.81)
    for b in blocks(range(0, 6), signal):
        view.apply(b)
    first, x, y = view.trace_xy(10_000)
    assert first == 2 and len(x) == 4 * SPR and x[0] == 0.0 and x[-1] < 4 * 360
    np.testing.assert_allclose(y, np.tile(signal, 4), atol=1e-9)
    orders, amp = view.spectrum(10_000)
    assert orders[np.argmax(amp)] == 16.0
    assert amp[np.argmin(np.abs(orders - 16))] == pytest.approx(0.7)
    assert amp[np.argmin(np.abs(orders - 48))] == pytest.approx(0.1)
    _, x, _ = view.trace_xy(500)
    assert len(x) <= 500


def test_trace_keeps_only_consecutive_revolutions() -> None:
    theta = 2 * np.pi * np.arange(SPR) / SPR
    view = RigView("rig1", teeth=16, gravity_m_per_s2=9.81)
    for b in [*blocks(range(0, 3), np.cos(16 * theta)), *blocks(range(7, 8), np.cos(theta))]:
        view.apply(b)
    first, x, _ = view.trace_xy(10_000)
    assert first == 7 and len(x) == SPR and view.lost_revs == 4


def alert(id_: str, rev: int, *, kind: str = "tooth_fault", severity: str = "alarm",
          cleared: bool = False) -> Alert:
    return Alert(rig="rig1", seq=0, id=id_, kind=kind, severity=severity, rev=rev,
                 message="m", evidence={"threshold_ratio": 1.5}, angle_deg=190.0,
                 cleared=cleared)


def test_alert_book_dedups_orders_and_knows_what_is_active() -> None:
    book = AlertBook(capacity=3)
    assert book.add(alert("a", 10))
    assert not book.add(alert("a", 10))
    book.add(alert("w", 12, kind="watchdog", severity="warning"))
    assert [a.id for a in book.newest_first()] == ["w", "a"]
    assert [a.id for a in book.alarms()] == ["a"]
    book.add(alert("a-clear", 20, severity="info", cleared=True))
    assert set(book.active()) == {"watchdog"} and book.alarms() == []
    book.add(alert("late", 30))
    assert [a.id for a in book.newest_first()] == ["late", "a-clear", "w"]  # oldest forgotten


def test_view_knows_threshold_fault_angle_and_services() -> None:
    view = RigView("rig1", teeth=16, gravity_m_per_s2=9.81)
    assert view.threshold("residual_ratio") is None and view.fault_angle("pwvd") is None
    view.apply(alert("a", 10))
    assert view.threshold("residual_ratio") == 1.5 and view.fault_angle("swt") == 190.0
    view.alive("plant", 10, True)
    view.alive("monitor", 11, True)
    view.alive("monitor", 11, False)
    assert view.service_status() == {"allocator": False, "controller": False,
                                     "monitor": False, "plant": True}
    view.alive("daq", 12, True)
    assert "plant" not in view.service_status()


def test_band_from_the_first_values() -> None:
    from meshguard.common.wire.messages import Metrics

    view = RigView("rig1", teeth=16, gravity_m_per_s2=9.81)
    for rev in range(9):
        view.apply(Metrics(rig="rig1", seq=rev, rev=rev, values={"kurtosis": 3.0 + rev % 2}))
    assert view.band("kurtosis") is None
    view.apply(Metrics(rig="rig1", seq=9, rev=9, values={"kurtosis": 4.0}))
    band = view.band("kurtosis")
    assert band is not None and band.low == pytest.approx(3.5 - 1.5) and band.high == \
        pytest.approx(3.5 + 1.5)
