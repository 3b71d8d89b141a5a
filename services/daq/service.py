"""The DAQ bridge: a recording replayed, or a live device, as the rig's sensor node
(``meshguard run daq``).

The node is common/sources/sensor_node.py's ``ReplayNode``, or common/sources/live_node.py's
``LiveNode`` for ``nidaqmx:``/``sounddevice:`` (opened with the daq options of
services/daq_options.py), put on the bus by the sensor nodes' one wiring
(services/sensor_wiring.py, as the plant): ``sensor/accel`` blocks with the sensor-stream QoS,
``sensor/info``, ``alive/daq``; a replay is paced at ``--speed`` × real time (0: unpaced), a
live node by its device's sample clock. The valid drives are counted and offered to the
node: a replay applies nothing (it has no actuators), a live node with outputs drives them.
At the end of the replay it stops cleanly (exit 0) unless ``--loop``; a live device that
fails, or a live stream whose order tracking is lost, stops it with one error line (exit 1).
The node is closed on the way out (a live node's outputs to zero).

A sample block carries one row per channel (1 … 16, ``messages.MAX_CHANNELS``), and
``sensor/info`` describes each row (name, mounting, angle, unit, sensitivity); a source with
more channels is refused with one line (choose some with ``--channels``).
"""

from __future__ import annotations

import threading
from pathlib import Path

from meshguard.common.config import Config
from meshguard.common.sources.sensor_node import SensorNode
from meshguard.services.sensor_wiring import NodeOptions, serve_node


def run(cfg: Config, node: SensorNode, speed: float, stop: threading.Event,
        credentials: Path) -> int:
    """Publish ``node`` at ``speed`` × real time until it ends or ``stop``, then close it;
    returns a process exit code (1, with one error line, when a live device or its order
    tracking fails)."""
    return serve_node(cfg, node, "daq", NodeOptions(speed=speed), stop, credentials)
