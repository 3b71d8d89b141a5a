"""A sensor node moves its actuators only by drives for the stream it publishes (issue 15,
item 4), without a router: the pure rule (common/control/drive_schedule.py) and the wiring
of services/sensor_wiring.py on an in-memory bus."""

from __future__ import annotations

import threading

import numpy as np

from meshguard.common.config import Config
from meshguard.common.control.drive_schedule import drives_this_stream
from meshguard.common.sources.sensor_node import PlantNode
from meshguard.common.transport.bus import MemoryNetwork
from meshguard.common.wire import keys
from meshguard.common.wire.messages import ActuatorDrive
from meshguard.services.sensor_wiring import NodeOptions, SensorWiring

SPR = 512


def test_a_drive_applies_to_its_own_stream_or_to_none_named() -> None:
    assert drives_this_stream(9, 9) and drives_this_stream(0, 9)
    assert not drives_this_stream(8, 9) and not drives_this_stream(9, 8)


def test_the_node_ignores_and_counts_drives_for_another_stream() -> None:
    """Drives for revolution 0 of another stream (the node before a restart), of none named
    and of its own: only the last two reach the plant; the first is rejected as ``stream``."""
    cfg = Config()
    network = MemoryNetwork()
    wiring = SensorWiring(cfg, network.bus("rig1", "plant"), PlantNode(cfg), "plant",
                          NodeOptions(speed=0.0, revs=1))
    pub = network.bus("rig1", "allocator").publisher(keys.ACTUATOR_DRIVE, control=True)
    own = wiring.accel.epoch
    for stream in (own ^ 1, 0, own):
        pub.send(ActuatorDrive, rev=0, forces=np.full((3, SPR), 100.0), command_seq=-1,
                 stream_epoch=stream)
    wiring.run(threading.Event())
    assert wiring.node.info().drives_applied == 2
    assert dict(wiring.drives.rejects.counts) == {"stream": 1}
    assert wiring.bus.health().counters["rejected/stream"] == 1
