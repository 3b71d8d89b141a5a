"""The "daq options": one set of command-line options for every command that reads a source
(``meshguard run daq``, ``meshguard up --source``, ``meshguard baseline learn``), and their
translation into :func:`common.sensor_node.open_replay`'s arguments.

:func:`add_daq_options` adds them to a parser; :func:`replay_from_args` opens the replay.
A child process gets the same options back with :func:`daq_argv` (what ``up`` passes on).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from common.config import Config
from common.recordings import OptionError, parse_channels

if TYPE_CHECKING:  # the sensor node pulls in scipy: not at parser-building time
    from common.sensor_node import ReplayNode

__all__ = ["DAQ_FLAGS", "add_daq_options", "daq_argv", "replay_from_args"]

SOURCES_HELP = ("csv:PATH (gzip transparently), wav:PATH, tdms:PATH, or mcap:PATH (a "
                "meshguard record run file)")
# dest → flag, for passing the options on to a child process
DAQ_FLAGS = {"source": "--source", "fs_hz": "--fs-hz", "channels": "--channels",
             "scale": "--scale", "start_s": "--start-s", "end_s": "--end-s",
             "order_tracking": "--order-tracking", "tacho_channel": "--tacho-channel",
             "pulses_per_rev": "--pulses-per-rev", "mesh_order": "--mesh-order",
             "shaft_rpm": "--shaft-rpm", "speed": "--speed", "loop": "--loop"}


def add_daq_options(p: argparse._ActionsContainer, *, source_required: bool = True,
                    pacing: bool = True) -> None:
    """Add ``--source`` and the daq options to ``p`` (``pacing``: ``--speed`` and
    ``--loop``, for the commands that stream)."""
    p.add_argument("--source", required=source_required, metavar="SOURCE", help=SOURCES_HELP)
    p.add_argument("--fs-hz", type=float, metavar="HZ",
                   help="sample rate (required for CSV; for WAV/TDMS a check of the header's)")
    p.add_argument("--channels", metavar="A1,A3",
                   help="channels to use, by name or 0-based index, in this order (all)")
    p.add_argument("--scale", metavar="K[,K...]",
                   help="multiply every (or each chosen) channel: 1/sensitivity, e.g. "
                        "1/(0.0102 V per m/s²) = 98.0 for volts → m/s² (1)")
    p.add_argument("--start-s", type=float, metavar="S", help="skip the first S seconds")
    p.add_argument("--end-s", type=float, metavar="S", help="stop at S seconds")
    p.add_argument("--order-tracking", choices=("tacho", "mesh", "none"), default="mesh",
                   help="angle from: tacho (--tacho-channel, --pulses-per-rev); mesh, "
                        "tacho-less, from the phase of mesh order --mesh-order; none, "
                        "constant --shaft-rpm (for sources already in the angle domain) "
                        "(mesh)")
    p.add_argument("--tacho-channel", metavar="NAME", help="tachometer channel (tacho)")
    p.add_argument("--pulses-per-rev", type=int, default=1, metavar="P",
                   help="tacho pulses per shaft revolution (1)")
    p.add_argument("--mesh-order", type=int, metavar="N",
                   help="gear-mesh order = teeth on the measured shaft (config gear.teeth)")
    p.add_argument("--shaft-rpm", type=float, metavar="RPM",
                   help="nominal shaft speed (mesh: the band's centre; none: the speed) "
                        "(config gear.speed_rpm)")
    if pacing:
        p.add_argument("--speed", type=float, default=1.0,
                       help="replay at this multiple of real time; 0 = as fast as the "
                            "consumers take it (1)")
        p.add_argument("--loop", action="store_true",
                       help="start over at the end instead of stopping")


def _scale(text: str | None) -> float | list[float] | None:
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise OptionError(f"--scale {text!r}: numbers separated by commas") from None
    if not all(math.isfinite(v) and v != 0 for v in values):
        raise OptionError(f"--scale {text!r}: finite, non-zero numbers")
    return values[0] if len(values) == 1 else values


def replay_from_args(args: argparse.Namespace, cfg: Config) -> ReplayNode:
    """Open ``args.source`` with the daq options (``RecordingError``/``OrderTrackingError``,
    both ``ValueError``, with one line)."""
    from common.sensor_node import Tracking, open_replay

    if args.pulses_per_rev < 1:
        raise OptionError(f"--pulses-per-rev {args.pulses_per_rev}: must be ≥ 1")
    speed = getattr(args, "speed", 1.0)
    if not (math.isfinite(speed) and speed >= 0):
        raise OptionError(f"--speed {speed}: must be ≥ 0 (0 = as fast as consumers take it)")
    tracking = Tracking(mode=args.order_tracking,
                        nominal_speed_rpm=args.shaft_rpm or cfg.gear.speed_rpm,
                        mesh_order=args.mesh_order or cfg.gear.teeth,
                        tacho_channel=args.tacho_channel, pulses_per_rev=args.pulses_per_rev)
    return open_replay(args.source, tracking=tracking,
                       samples_per_rev=cfg.gear.samples_per_rev,
                       block_samples=cfg.plant.block_samples, fs_hz=args.fs_hz,
                       channels=parse_channels(args.channels), scale=_scale(args.scale),
                       start_s=args.start_s, end_s=args.end_s,
                       loop=getattr(args, "loop", False))


def daq_argv(args: argparse.Namespace, *, skip: Sequence[str] = ()) -> list[str]:
    """The daq options of ``args`` as command-line flags (for a child process)."""
    out: list[str] = []
    for dest, flag in DAQ_FLAGS.items():
        value = getattr(args, dest, None)
        if dest in skip or value is None or value is False:  # 0 is a value (0 == False)
            continue
        out += [flag] if value is True else [flag, str(value)]
    return out
