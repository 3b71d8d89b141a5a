"""The simulated sensor node (``meshguard run plant``): a gear with three accelerometers and
three actuators.

The node is :class:`meshguard.common.sources.sensor_node.PlantNode` (the rows of the
accelerometers ``plant.sensors`` names: a simulated bench may have fewer than three; each
``actuator/drive`` applied from the first sample of the revolution it is addressed to,
common/control/drive_schedule.py), put on the bus by the sensor nodes' one wiring
(services/sensor_wiring.py: ``sensor/accel``, ``sensor/info``, ``alive/plant``, pacing at
``speed`` × real time or unpaced, ``lockstep`` with the drives, ``revs``).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from meshguard.common.config import Config
from meshguard.common.sources.sensor_node import PlantNode
from meshguard.services.sensor_wiring import NodeOptions, serve_node

log = logging.getLogger("meshguard.plant")


def run(cfg: Config, opts: NodeOptions, stop: threading.Event, credentials: Path) -> int:
    """Run the plant until ``opts.revs`` or ``stop``; returns a process exit code."""
    log.info("plant: scenario %s, %g Hz", cfg.plant.scenario, cfg.gear.fs_hz)
    return serve_node(cfg, PlantNode(cfg), "plant", opts, stop, credentials)
