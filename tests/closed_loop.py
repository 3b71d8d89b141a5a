"""A closed-loop run for tests: router in-process, plant/allocator/controller as processes.

Everything the services publish on the rig is recorded by a subscriber in the test process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from meshguard.common.transport.bus import Inbox
from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    AllocatorState,
    ControllerState,
    SampleBlock,
)
from tests.conftest import Spawn, until


def toml(sections: dict[str, dict[str, Any]]) -> str:
    lines = []
    for name, values in sections.items():
        lines.append(f"[{name}]")
        for key, value in values.items():
            if isinstance(value, bool):
                text = "true" if value else "false"
            elif isinstance(value, str):
                text = f'"{value}"'
            else:
                text = repr(list(value)) if isinstance(value, tuple) else repr(value)
            lines.append(f"{key} = {text}")
    return "\n".join(lines) + "\n"


@dataclass
class Record:
    controller: dict[int, ControllerState] = field(default_factory=dict)
    allocator: list[AllocatorState] = field(default_factory=list)
    drives: dict[int, ActuatorDrive] = field(default_factory=dict)
    blocks: int = 0

    def amplitude(self, rev: int, order: int) -> float:
        s = self.controller[rev]
        return float(s.error_amplitude[s.orders.index(order)])

    def force_amplitude(self, rev: int, order: int) -> float:
        s = self.controller[rev]
        i = s.orders.index(order)
        return float(np.hypot(s.command_w[i], s.command_v[i]))


class Recorder:
    """Subscribes to the rig's control topics and sensor stream in the test process."""

    def __init__(self, session: zenoh.Session, rig: str = "rig1") -> None:
        self.inbox = Inbox("recorder", maxsize=100_000)
        self.rig = rig
        for topic in (keys.CONTROL_STATE, keys.ACTUATOR_DRIVE, keys.SENSOR_ACCEL):
            session.declare_subscriber(keys.topic(rig, topic), self.inbox.callback)
        self.record = Record()

    def collect(self) -> Record:
        for item in self.inbox.drain():
            if item.key.endswith(keys.SENSOR_ACCEL):
                if self.inbox.decode(item, SampleBlock, check_seq=False) is not None:
                    self.record.blocks += 1
                continue
            msg = self.inbox.decode_one_of(item, (ControllerState, AllocatorState,
                                                  ActuatorDrive))
            if isinstance(msg, ControllerState):
                self.record.controller[msg.rev] = msg
            elif isinstance(msg, AllocatorState):
                self.record.allocator.append(msg)
            elif isinstance(msg, ActuatorDrive):
                self.record.drives[msg.rev] = msg
        return self.record


def start_loop(spawn: Spawn, router: str, tmp_path: Path, *, revs: int,
               config: dict[str, dict[str, Any]] | None = None,
               plant: tuple[str, ...] = (), controller: bool = True) -> Path:
    """Start allocator, controller and a lockstep, unpaced plant for ``revs`` revolutions."""
    path = tmp_path / "loop.toml"
    path.write_text(toml(config or {}))
    common = ("--router", router, "--config", str(path))
    spawn("run", "allocator", *common)
    if controller:
        spawn("run", "controller", *common)
    spawn("run", "plant", *common, "--lockstep", "--speed", "0", "--revs", str(revs), *plant)
    return path


def wait_for(predicate: Any, timeout: float, recorder: Recorder) -> Record:
    """Poll the recorder until ``predicate(record)`` holds; fail after ``timeout`` s."""
    def met() -> Record | None:
        record = recorder.collect()
        return record if predicate(record) else None
    return until(met, timeout, lambda: f"the condition (last controller rev "
                 f"{max(recorder.record.controller, default=None)})", interval_s=0.05)
