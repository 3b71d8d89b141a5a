"""common/wire/sensor_layout.py: which rows the controller and the monitor read."""

import numpy as np
import pytest

from meshguard.common.wire.sensor_layout import LayoutError, SensorLayout, error_rows


def test_the_plants_three_sensors_are_the_fusion_rows() -> None:
    assert SensorLayout.report().fusion_rows() == (0, 1, 2)


def test_fusion_rows_found_among_housing_channels_in_any_rotation() -> None:
    layout = SensorLayout(("h1", "t0", "h2", "t1", "t2"),
                          ("housing", "gear_tangential", "housing", "gear_tangential",
                           "gear_tangential"), (0.0, 30.0, 90.0, 150.5, 270.0))
    assert layout.fusion_rows() == (1, 3, 4)


@pytest.mark.parametrize("angles", [(0.0, 120.0, 200.0), (0.0, 0.0, 0.0), (0.0, 118.0, 240.0)])
def test_three_tangential_sensors_not_120_degrees_apart_do_not_fuse(angles: tuple) -> None:
    assert SensorLayout(("a", "b", "c"), ("gear_tangential",) * 3, angles).fusion_rows() is None


def test_housing_channels_do_not_fuse_and_rows_are_found_by_name() -> None:
    layout = SensorLayout(("a1", "a2", "a3", "a4"), ("housing",) * 4, tuple(np.zeros(4)))
    assert layout.fusion_rows() is None
    assert layout.row("a3") == 2
    with pytest.raises(LayoutError, match=r"'a9' is not in the sensor stream.*a1, a2, a3, a4"):
        layout.row("a9")


def test_the_controller_fuses_when_it_can_else_reads_its_configured_channel() -> None:
    assert error_rows(SensorLayout.report(), "accel1") == (0, 1, 2)
    housing = SensorLayout(("a1", "a2"), ("housing",) * 2, (0.0, 90.0))
    assert error_rows(housing, "a2") == (1,)
    with pytest.raises(LayoutError, match=r"no controller\.error_channel is configured"):
        error_rows(housing, "")
    with pytest.raises(LayoutError, match="'a5' is not in the sensor stream"):
        error_rows(housing, "a5")
