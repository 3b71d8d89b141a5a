"""Which rows of a sample block a consumer reads: the sensor node's ``sensor_info`` channels
reduced to what the controller and the monitor need.

The report's fusion (§3, :func:`meshguard.common.model.sensors.mesh_acceleration`) needs three
accelerometers tangential on the gear at 120° from each other: their mean holds the torsional
acceleration alone (centre motion and gravity cancel at every shaft angle). A bench may have them
(the simulated plant does) or not (a gearbox with housing accelerometers only, as the SpectraQuest
recordings); then a consumer reads one *configured* channel, by name.

Pure: built from a :class:`~meshguard.common.wire.messages.SensorInfo` (or the plant's default
channels when none was answered yet), no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from meshguard.common.errors import MeshGuardError
from meshguard.common.wire.messages import SensorInfo, tangential_channels

FUSION_SENSORS = 3
SPACING_TOLERANCE_DEG = 1.0  # how far from 120° apart three tangential sensors may be


class LayoutError(MeshGuardError, ValueError):
    """A configured channel that the sensor node does not have."""


@dataclass(frozen=True)
class SensorLayout:
    """The channels (rows) of one sensor stream: names, mountings, angles (degrees)."""

    names: tuple[str, ...]
    mountings: tuple[str, ...]
    angles_deg: tuple[float, ...]

    @staticmethod
    def from_info(info: SensorInfo) -> SensorLayout:
        return SensorLayout(tuple(info.channel_names), tuple(info.channel_mountings),
                            tuple(float(a) for a in info.channel_angles_deg))

    @staticmethod
    def report() -> SensorLayout:
        """The report's three tangential accelerometers (what the simulated plant has)."""
        ch = tangential_channels(FUSION_SENSORS)
        return SensorLayout(ch["channel_names"], ch["channel_mountings"],
                            tuple(float(a) for a in ch["channel_angles_deg"]))

    @property
    def channels(self) -> int:
        return len(self.names)

    def fusion_rows(self) -> tuple[int, int, int] | None:
        """Three ``gear_tangential`` rows 120° (± 1°) apart, in row order, or None when the
        stream has no such three (then only a configured channel can be read)."""
        rows = [i for i, m in enumerate(self.mountings) if m == "gear_tangential"]
        for a in range(len(rows)):
            for b in range(a + 1, len(rows)):
                for c in range(b + 1, len(rows)):
                    trio = (rows[a], rows[b], rows[c])
                    if _equally_spaced([self.angles_deg[i] for i in trio]):
                        return trio
        return None

    def row(self, name: str) -> int:
        """The row of channel ``name``; :class:`LayoutError` naming the channels there are."""
        try:
            return self.names.index(name)
        except ValueError:
            raise LayoutError(f"channel {name!r} is not in the sensor stream (its channels: "
                              f"{', '.join(self.names)})") from None


def error_rows(layout: SensorLayout, error_channel: str) -> tuple[int, ...]:
    """The rows the controller's error comes from: the three fusion rows when the stream
    has them, else the row of ``error_channel``; :class:`LayoutError` when neither."""
    fusion = layout.fusion_rows()
    if fusion is not None:
        return fusion
    if not error_channel:
        raise LayoutError(f"the sensor stream has no three tangential sensors 120° apart to "
                          f"fuse (its channels: {', '.join(layout.names)}) and no "
                          f"controller.error_channel is configured")
    return (layout.row(error_channel),)


def _equally_spaced(angles_deg: list[float]) -> bool:
    a = np.sort(np.mod(angles_deg, 360.0))
    gaps = np.diff(np.append(a, a[0] + 360.0))
    return bool(np.all(np.abs(gaps - 360.0 / FUSION_SENSORS) <= SPACING_TOLERANCE_DEG))
