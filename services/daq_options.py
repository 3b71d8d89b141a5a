"""The "daq options": one set of command-line options for every command that reads a source
(``meshguard run daq``, ``meshguard up --source``, ``meshguard baseline learn``), and their
translation into :func:`meshguard.common.sources.sensor_node.open_replay`'s arguments.

:func:`add_daq_options` adds them to a parser; :func:`replay_from_args` opens the replay,
:func:`live_from_args` a live source (``nidaqmx:DEVICE``, ``sounddevice:DEVICE``: its
package imported only then, services/daq/drivers.py). A child process gets the same options
back with :func:`daq_argv` (what ``up`` passes on).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from meshguard.common.config import Config
from meshguard.common.sources.recordings import OptionError, parse_channels

if TYPE_CHECKING:  # the sensor node pulls in scipy: not at parser-building time
    from meshguard.common.sources.live_daq import LiveSource
    from meshguard.common.sources.live_node import LiveDriver, LiveNode
    from meshguard.common.sources.sensor_node import ReplayNode

__all__ = ["DAQ_FLAGS", "add_daq_options", "daq_argv", "live_from_args", "replay_from_args"]

SOURCES_HELP = ("csv:PATH (gzip transparently), wav:PATH, tdms:PATH, or mcap:PATH (a "
                "meshguard record run file); live: nidaqmx:DEVICE (NI-DAQmx analog in, e.g. "
                "nidaqmx:Dev1 --channels ai0,ai1,ai2 --fs-hz 25600; the drives on "
                "daq.ao_channels with a hardware watchdog; pip install 'meshguard[nidaqmx]') "
                "or sounddevice:DEVICE (a sound card's index or name; pip install "
                "'meshguard[sound]')")
# dest → flag, for passing the options on to a child process
DAQ_FLAGS = {"source": "--source", "fs_hz": "--fs-hz", "channels": "--channels",
             "scale": "--scale", "start_s": "--start-s", "end_s": "--end-s",
             "order_tracking": "--order-tracking", "tacho_channel": "--tacho-channel",
             "pulses_per_rev": "--pulses-per-rev", "mesh_order": "--mesh-order",
             "shaft_rpm": "--shaft-rpm", "min_speed_rpm": "--min-speed-rpm",
             "max_speed_rpm": "--max-speed-rpm", "speed": "--speed", "loop": "--loop"}


def add_daq_options(p: argparse._ActionsContainer, *, source_required: bool = True,
                    pacing: bool = True) -> None:
    """Add ``--source`` and the daq options to ``p`` (``pacing``: ``--speed`` and
    ``--loop``, for the commands that stream)."""
    p.add_argument("--source", required=source_required, metavar="SOURCE", help=SOURCES_HELP)
    p.add_argument("--fs-hz", type=float, metavar="HZ",
                   help="sample rate (required for CSV and nidaqmx; for WAV/TDMS a check of "
                        "the header's; sounddevice: the device's default)")
    p.add_argument("--channels", metavar="A1,A3",
                   help="channels to use, by name or 0-based index, in this order (all; "
                        "nidaqmx: required, ai0,ai1 or ai0:2)")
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
    p.add_argument("--min-speed-rpm", type=float, metavar="RPM",
                   help="slowest shaft speed tracked (tacho: shaft-rpm / 2)")
    p.add_argument("--max-speed-rpm", type=float, metavar="RPM",
                   help="fastest shaft speed tracked (tacho: 2 × shaft-rpm)")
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
    from meshguard.common.sources.sensor_node import Tracking, open_replay

    low, high = _speed_range(args, cfg)
    tracking = Tracking(mode=args.order_tracking,
                        nominal_speed_rpm=args.shaft_rpm or cfg.gear.speed_rpm,
                        mesh_order=args.mesh_order or cfg.gear.teeth,
                        tacho_channel=args.tacho_channel, pulses_per_rev=args.pulses_per_rev,
                        min_speed_rpm=low, max_speed_rpm=high)
    return open_replay(args.source, tracking=tracking,
                       samples_per_rev=cfg.gear.samples_per_rev,
                       block_samples=cfg.plant.block_samples, fs_hz=args.fs_hz,
                       channels=parse_channels(args.channels), scale=_scale(args.scale),
                       start_s=args.start_s, end_s=args.end_s,
                       loop=getattr(args, "loop", False))


def _speed_range(args: argparse.Namespace, cfg: Config) -> tuple[float | None, float | None]:
    """``--min/--max-speed-rpm``; for tacho tracking, which needs both, half and twice the
    nominal speed by default."""
    nominal = args.shaft_rpm or cfg.gear.speed_rpm
    tacho = args.order_tracking == "tacho"
    low = args.min_speed_rpm if args.min_speed_rpm is not None or not tacho else nominal / 2
    high = args.max_speed_rpm if args.max_speed_rpm is not None or not tacho else 2 * nominal
    return low, high


def live_from_args(args: argparse.Namespace, cfg: Config, *,
                   driver: LiveDriver | None = None) -> LiveNode:
    """Open the live source ``args.source`` (``nidaqmx:DEVICE`` or ``sounddevice:DEVICE``)
    as a :class:`~meshguard.common.sources.live_node.LiveNode` with the daq options and the
    config's ``daq``
    and ``allocator.max_force_n``. ``driver`` replaces the device (a test's fake: the
    wiring below it is the same). One-line ``ValueError``s: ``LiveSourceError``
    (``MissingExtraError``, ``DeviceUnavailableError``), ``OptionError``,
    ``OrderTrackingError``."""
    from meshguard.common.dsp.order_stream import OrderStream
    from meshguard.common.sources.live_daq import (
        DriveScaling,
        DriveWatchdog,
        nidaqmx_channels,
        parse_live_source,
    )
    from meshguard.common.sources.live_node import LiveNode
    from meshguard.common.sources.sensor_node import node_watchdog

    spec = parse_live_source(args.source)
    for flag, value in (("--loop", getattr(args, "loop", False)), ("--start-s", args.start_s),
                        ("--end-s", args.end_s)):
        if value not in (None, False):
            raise OptionError(f"{flag} is for recordings, not the live source {args.source}")
    if cfg.daq.drive_n_per_v == 0:
        raise OptionError("daq.drive_n_per_v = 0: the amplifier gain must not be 0")
    tacho = args.tacho_channel if args.order_tracking == "tacho" else None
    if args.order_tracking == "tacho" and tacho is None:
        raise OptionError("--order-tracking tacho needs --tacho-channel")
    names = parse_channels(args.channels)
    if spec.scheme == "nidaqmx":
        if names is None or args.fs_hz is None or not isinstance(spec.device, str):
            raise OptionError(f"{args.source} needs --channels (e.g. ai0,ai1,ai2) and --fs-hz")
        names = nidaqmx_channels(spec.device, names)  # physical: Dev1/ai0, ...
        tacho = None if tacho is None else nidaqmx_channels(spec.device, (tacho,))[0]
    if names is not None and tacho is not None and tacho not in names:
        names = (*names, tacho)
    max_volts = cfg.daq.ao_max_v if spec.scheme == "nidaqmx" else min(cfg.daq.ao_max_v, 1.0)
    if driver is None:
        driver = _open_driver(spec, names, args.fs_hz, cfg)
    try:
        rows = driver.channels
        tacho_name = None if tacho is None else (
            tacho.rpartition("/")[2] if spec.scheme == "nidaqmx" else f"ch{tacho}")
        if tacho_name is not None and tacho_name not in rows:
            raise OptionError(f"--tacho-channel {tacho}: not among {', '.join(rows)}")
        tacho_row = None if tacho_name is None else rows.index(tacho_name)
        low, high = _speed_range(args, cfg)
        tracker = OrderStream(fs_hz=driver.fs_hz, samples_per_rev=cfg.gear.samples_per_rev,
                              mode=args.order_tracking,
                              nominal_speed_rpm=args.shaft_rpm or cfg.gear.speed_rpm,
                              mesh_order=args.mesh_order or cfg.gear.teeth,
                              tacho_channel=tacho_row, pulses_per_rev=args.pulses_per_rev,
                              min_speed_rpm=low, max_speed_rpm=high)
        return LiveNode(driver, tracker, source=args.source,
                        block_samples=cfg.plant.block_samples,
                        scale=_row_scales(_scale(args.scale), len(rows), tacho_row),
                        scaling=DriveScaling(cfg.daq.drive_n_per_v, cfg.allocator.max_force_n,
                                             max_volts),
                        watchdog=DriveWatchdog(cfg.daq.drive_watchdog_s),
                        read_samples=max(1, round(cfg.daq.read_s * driver.fs_hz)),
                        revolution_watchdog=node_watchdog(cfg))
    except BaseException:
        driver.close()
        raise


def _row_scales(scale: float | list[float] | None, rows: int, tacho_row: int | None
                ) -> list[float] | None:
    """``--scale`` (one value, or one per published row) as one value per input row."""
    if scale is None or isinstance(scale, float):
        return None if scale is None else [scale] * rows
    published = rows - (tacho_row is not None)
    if len(scale) != published:
        raise OptionError(f"--scale has {len(scale)} values for {published} channels")
    if tacho_row is not None:
        scale = [*scale[:tacho_row], 1.0, *scale[tacho_row:]]
    return scale


def _open_driver(spec: LiveSource, names: tuple[str, ...] | None, fs_hz: float | None,
                 cfg: Config) -> LiveDriver:
    """The device of ``spec``: its package imported now (one line naming the extra when it
    is missing), then opened (one line naming the device and what was found)."""
    from meshguard.common.sources.live_daq import nidaqmx_channels
    from meshguard.services.daq.drivers import NidaqmxDriver, SoundDriver, import_extra

    module = import_extra(spec)
    if spec.scheme == "sounddevice":
        return SoundDriver(module, spec.device, names, fs_hz=fs_hz, lead_s=cfg.daq.output_lead_s)
    assert names is not None and fs_hz is not None and isinstance(spec.device, str)
    outputs = nidaqmx_channels(spec.device, (cfg.daq.ao_channels,))
    if len(outputs) != 3:
        raise OptionError(f"daq.ao_channels = {cfg.daq.ao_channels!r}: the three drive outputs "
                          "(e.g. ao0:2)")
    return NidaqmxDriver(module, spec.device, names,
                         fs_hz=fs_hz, ai_max_v=cfg.daq.ai_max_v, ao_channels=outputs,
                         ao_max_v=cfg.daq.ao_max_v, watchdog_s=cfg.daq.drive_watchdog_s,
                         lead_samples=max(1, round(cfg.daq.output_lead_s * fs_hz)))


def daq_argv(args: argparse.Namespace, *, skip: Sequence[str] = ()) -> list[str]:
    """The daq options of ``args`` as command-line flags (for a child process)."""
    out: list[str] = []
    for dest, flag in DAQ_FLAGS.items():
        value = getattr(args, dest, None)
        if dest in skip or value is None or value is False:  # 0 is a value (0 == False)
            continue
        out += [flag] if value is True else [flag, str(value)]
    return out
