"""``meshguard``: the one command-line entry point. Each subcommand only parses and wires.

Exit codes: 0 success, 1 runtime failure (reported on stderr), 2 bad usage or configuration.

Commands. Each command has one ``register(sub)`` function that adds its parser
(``sub.add_parser(...)``) and its handler (``p.set_defaults(handler=fn)``, ``fn(args) -> int``
the exit code); :data:`COMMANDS` lists them and :func:`main` calls the parsed command's
handler. A command in a module of its own (a plug-in) exposes such a ``register`` and adds
one line to :data:`COMMANDS`; it imports its heavy dependencies inside its handler, so that
``meshguard --help`` stays fast.
"""

from __future__ import annotations

import os

# One BLAS thread per process: the kernels here are small matrix products, for which
# OpenBLAS's threads only contend with the other services on the machine (measured: the
# plant's 130×128 block product went from ~5 µs to ~0.6 ms under load). Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import contextlib
import functools
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeAlias

from meshguard.common import config as config_mod
from meshguard.common.config import SCENARIOS, Config, ConfigError
from meshguard.common.errors import MeshGuardError
from meshguard.common.transport.connect import positive_seconds
from meshguard.services import (
    baseline_cmd,
    credentials_cmd,
    export,
    figures,
    notify,
    record,
    router,
)
from meshguard.services.daq_options import add_daq_options, daq_argv
from meshguard.services.options import (
    absolute,
    add_deployment_options,
    check_options,
    config_and_rig_selector,
    credentials_dir,
    load_config,
    state_dir,
)

EXAMPLES = """\
examples:
  meshguard sim --scenario healthy --revs 20 --json
  meshguard sim --scenario cracked --revs 20 --control ideal --out cracked.npz
  meshguard router &                        # the zenoh router every service connects to
  meshguard run plant --speed 1             # the simulated gear, paced to the wall clock
  meshguard echo sensor/accel --count 5     # look at the bus
  meshguard up --control adaptive --control-start-rev 10   # router + every service
  meshguard status
  meshguard alerts --rig '*'                # live fault alerts; --history for the past
"""


def _model_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", choices=SCENARIOS,
                   help="mesh stiffness: healthy k0(1+α cos Nθ) (§6.1), two-harmonic (§6.4), "
                        "cracked tooth (§6.2), dalpiaz (Dalpiaz–Meneghetti, §6.3), table "
                        "(stiffness.table_file)")
    p.add_argument("--fault-onset-rev", type=int, metavar="K",
                   help="healthy until revolution K, then the scenario's stiffness")
    p.add_argument("--noise", type=float, metavar="M_PER_S2",
                   help="rms white noise on each accelerometer, m/s²")
    p.add_argument("--seed", type=int, help="noise seed")


def _control_options(p: argparse.ArgumentParser, *, flag: str = "--mode") -> None:
    p.add_argument(flag, dest="mode", choices=("off", "fixed", "adaptive"),
                   help="off: no secondary force; fixed: ΔF = αF cos Nθ (eq. 2.22); adaptive: "
                        "gradient descent per revolution (eqs 4.1–4.5) (config: adaptive)")
    p.add_argument("--control-start-rev", type=int, metavar="K",
                   help="stay off for the first K revolutions (a baseline)")


Handler: TypeAlias = Callable[[argparse.Namespace], int]
Subparsers: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


def _add_sim(sub: Subparsers) -> None:
    sim = sub.add_parser(
        "sim", help="run the gear model offline (no bus) and summarise or save it",
        description="Integrate the mesh model m x'' + c x' + k(θ) x = F + ΔF (eq. 2.10) with "
                    "RK4 and report its steady state (the last revolution).")
    sim.add_argument("--config", metavar="FILE", help="deployment TOML")
    _model_options(sim)
    sim.add_argument("--revs", type=int, default=20, help="revolutions to simulate (20)")
    sim.add_argument("--control", choices=("off", "ideal"), default="off",
                     help="ideal: apply the secondary force of eq. 2.22 (ΔF = α F cos Nθ)")
    sim.add_argument("--out", metavar="FILE.npz", help="save t, theta, x, accel, stiffness, "
                     "secondary_force, sensors, fs, samples_per_rev")
    sim.add_argument("--json", action="store_true", help="print the summary as JSON")
    sim.set_defaults(handler=cmd_sim)


SERVICE_HELP = {
    "allocator": "control/command → actuator/drive (eqs 3.1–3.12), force and slew limits, "
                 "watchdog",
    "controller": "sensor/accel → control/command: the adaptive harmonic controller "
                  "(eqs 4.1–4.5)",
    "monitor": "sensor/accel + control/state → monitor/alerts, metrics, tfd: sliding "
               "pseudo-WVD and SWT, condition indicators, tooth-fault location (eqs 5.1–5.8)",
}


def _add_run(sub: Subparsers) -> None:
    run = sub.add_parser("run", help="run one service as this process",
                         description="Run one MeshGuard service; it connects to the router "
                                     "and stops cleanly on Ctrl-C or SIGTERM.")
    services = run.add_subparsers(dest="service", required=True, metavar="SERVICE")
    plant = services.add_parser(
        "plant", help="the simulated gear with three accelerometers and three actuators",
        description="Publish sensor/accel blocks, answer sensor/info, apply actuator/drive "
                    "once per revolution.")
    add_deployment_options(plant)
    _model_options(plant)
    plant.add_argument("--speed", type=float, default=1.0,
                       help="pace at this multiple of real time; 0 = as fast as possible (1)")
    plant.add_argument("--lockstep", action="store_true",
                       help="wait (bounded) for each revolution's drive before simulating it")
    plant.add_argument("--revs", type=int, help="stop cleanly after N revolutions")
    plant.set_defaults(handler=run_plant)
    daq = services.add_parser(
        "daq", help="the DAQ bridge: a recording replayed, or a live DAQ device (nidaqmx:, "
                    "sounddevice:), as the rig's sensor node",
        description="Read SOURCE, order-track it to the angle domain and publish it as "
                    "sensor/accel blocks (answering sensor/info). A recording's drives are "
                    "logged and ignored; it stops at the end of the replay (exit 0) unless "
                    "--loop. A live source (nidaqmx:DEVICE, sounddevice:DEVICE) acquires "
                    "continuously, tracks block by block and drives the three actuator "
                    "outputs (config [daq]: N/V gain, limits, a watchdog that zeroes them "
                    "when no valid drive came for daq.drive_watchdog_s); see docs/daq.md.",
        epilog="examples: meshguard run daq --source csv:run.csv --fs-hz 12800 --channels "
               "a1,a2,a3 --mesh-order 32 --shaft-rpm 1785 --speed 0; meshguard run daq "
               "--source nidaqmx:Dev1 --channels ai0:2 --fs-hz 25600 --mesh-order 16 "
               "--shaft-rpm 600")
    add_deployment_options(daq)
    add_daq_options(daq)
    daq.set_defaults(handler=run_daq)
    for name, text in SERVICE_HELP.items():
        svc = services.add_parser(name, help=text, description=text)
        add_deployment_options(svc)
        if name == "controller":
            _control_options(svc)
        if name == "monitor":
            svc.add_argument("--fresh-baseline", action="store_true",
                             help="ignore every stored baseline (the store's, an existing "
                                  "monitor.baseline_file) and learn afresh in this run")
        svc.set_defaults(handler=RUN_SERVICE[name])
    for name, text, port in (
            ("dashboard", "the live web dashboard of every rig (read-only: subscribes, "
                          "publishes nothing); open http://localhost:PORT/", 8080),
            ("exporter", "Prometheus metrics of every rig at http://localhost:PORT/metrics "
                         "(read-only)", 9464)):
        svc = services.add_parser(name, help=text, description=text)
        add_deployment_options(svc, rig_help="rig shown first ([a-z0-9-]+); every rig is watched")
        svc.add_argument("--port", type=int, help=f"HTTP port (config bus.{name}_port: {port})")
        svc.add_argument("--address", default="127.0.0.1",
                         help="address to listen on (127.0.0.1; 0.0.0.0 for every interface)")
        svc.set_defaults(handler=run_web)


UP_EXAMPLES = """\
examples:
  meshguard up --control adaptive --control-start-rev 10      # the simulated gear
  meshguard up --scenario cracked --fault-onset-rev 30 --revs 200 --speed 0 --lockstep
  meshguard up --source csv:run.csv.gz --fs-hz 12800 --mesh-order 32 --shaft-rpm 1785 \\
      --control off --speed 0                                  # a recording, via the DAQ bridge
  meshguard up --rigs 4 --no-dashboard
"""


def _add_up(sub: Subparsers) -> None:
    up = sub.add_parser(
        "up", help="start a router and every service as child processes",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=UP_EXAMPLES,
        description="Start a zenoh router and, per rig, a sensor node (the simulated plant,\n"
                    "or with --source the DAQ bridge), the allocator, the controller and the\n"
                    "monitor, plus one web dashboard and one Prometheus exporter, as separate\n"
                    "processes on loopback, all in this working directory (relative paths\n"
                    "resolve here). Prints the state directory (alert store, baselines, this\n"
                    "run's fresh credentials), then a line per service when it is up (with the\n"
                    "web URLs). A child that dies is restarted with back-off. Stops when the\n"
                    "sensor nodes are done (after --revs, or at the end of --source) and the\n"
                    "others have drained, or on Ctrl-C/SIGTERM (exit 0).\n"
                    "Exit 2 with one line: bad options, a taken port, or a child refusing its\n"
                    "configuration. Exit 1: the router could not start (its log says why).")
    add_deployment_options(up, router_help="endpoint of the router up starts, which every "
                                           "child connects to")
    _model_options(up)
    _control_options(up, flag="--control")
    up.add_argument("--speed", type=float, default=1.0,
                    help="sensor-node pace, × real time; 0 = unpaced (plant) / as fast as the "
                         "consumers take it (DAQ bridge) (1)")
    up.add_argument("--lockstep", action="store_true", help="plant waits for each drive")
    up.add_argument("--revs", type=int, help="stop everything after N plant revolutions")
    up.add_argument("--rigs", type=int, metavar="N", help="run N rigs, rig1 … rigN, on the "
                    "one router (a sensor node, allocator, controller and monitor each)")
    up.add_argument("--fresh-baseline", action="store_true",
                    help="the monitors learn their baseline afresh in this run, ignoring any "
                         "stored by an earlier run")
    for name, port in (("dashboard", 8080), ("exporter", 9464)):
        up.add_argument(f"--no-{name}", action="store_true", help=f"do not start the {name}")
        up.add_argument(f"--{name}-port", type=int, metavar="PORT",
                        help=f"the {name}'s HTTP port (config bus.{name}_port: {port})")
    daq = up.add_argument_group(
        "DAQ bridge (--source: a recording or live hardware in place of the simulated plant; "
        "see meshguard run daq --help)")
    add_daq_options(daq, source_required=False, pacing=False)
    daq.add_argument("--loop", action="store_true", help="replay the source over and over")
    up.set_defaults(handler=cmd_up)


def _add_status(sub: Subparsers) -> None:
    status = sub.add_parser("status", help="list the live services of each rig and their health",
                            description="List live services (rig, service, pid) from their "
                                        "liveliness tokens, with what each one's health "
                                        "query answers: uptime, messages rejected, gaps, "
                                        "the last error (--json: every counter).")
    add_deployment_options(status, rig_help="rig id, or '*' for all rigs (default '*')")
    status.add_argument("--json", action="store_true", help="print JSON")
    status.add_argument("--timeout", type=positive_seconds, default=2.0,
                        help="seconds to wait for the router and the replies (2); no router: "
                             "exit 1")
    status.set_defaults(handler=cmd_status)


def _add_alerts(sub: Subparsers) -> None:
    alerts = sub.add_parser(
        "alerts", help="follow live fault alerts, or print the stored history",
        description="Follow monitor/alerts (one line per alert), or with --history print the "
                    "alerts the monitor has stored (queryable monitor/alerts/history).")
    add_deployment_options(alerts, rig_help="rig id, or '*' for all rigs")
    alerts.add_argument("--history", action="store_true", help="print stored alerts and exit")
    alerts.add_argument("--from-rev", type=int, help="with --history: from this revolution")
    alerts.add_argument("--to-rev", type=int, help="with --history: up to this revolution")
    alerts.add_argument("--severity", choices=("info", "warning", "alarm"), default="info",
                        help="minimum severity (info)")
    alerts.add_argument("--json", action="store_true", help="one JSON object per line")
    alerts.add_argument("--timeout", type=positive_seconds, default=5.0,
                        help="with --history: seconds to wait for the monitor (5)")
    alerts.set_defaults(handler=cmd_alerts)


def _add_echo(sub: Subparsers) -> None:
    echo = sub.add_parser("echo", help="print every message on a topic as a JSON line",
                          description="Subscribe to a MeshGuard topic (e.g. sensor/accel, "
                                      "control/state, 'monitor/**') and print each decoded "
                                      "message as one JSON line; arrays are summarised.")
    echo.add_argument("key", metavar="KEY", help="topic under meshguard/<rig>/, or a full key")
    add_deployment_options(echo, rig_help="rig id, or '*' for all rigs")
    echo.add_argument("--count", type=int, help="exit after N messages")
    echo.add_argument("--timeout", type=positive_seconds, metavar="S",
                      help="give up after S seconds (exit 1 if --count not reached)")
    echo.add_argument("--full", action="store_true", help="print arrays in full")
    echo.set_defaults(handler=cmd_echo)


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command: each ``register(sub)`` in :data:`COMMANDS` adds one
    (``sub.add_parser(...)``) and sets its handler (``set_defaults(handler=fn)``, with
    ``fn(args) -> int`` the exit code)."""
    parser = argparse.ArgumentParser(
        prog="meshguard", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Active cancellation of gear-mesh vibration and gear condition "
                    "monitoring (Chen & Brennan), as services on Eclipse Zenoh.",
        epilog=EXAMPLES)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in COMMANDS:
        register(sub)
    return parser


def cmd_sim(args: argparse.Namespace) -> int:
    import numpy as np

    from meshguard.common.model.simulation import summary
    from meshguard.common.sources.plant_config import simulate_config

    cfg = load_config(args)
    if args.out and not os.path.isdir(os.path.dirname(args.out) or "."):
        raise ConfigError(f"--out {args.out}: no directory {os.path.dirname(args.out)!r}")
    result = simulate_config(cfg, args.revs, ideal_control=args.control == "ideal")
    orders = tuple(cfg.gear.teeth * n for n in (1, 2, 3))
    info: dict[str, Any] = {"scenario": cfg.plant.scenario, "control": args.control,
                            **summary(result, orders),
                            "natural_order": cfg.gear.natural_order}
    if args.out:
        arrays: dict[str, Any] = result.arrays()  # Any: savez's stubs type **kwds loosely
        np.savez(args.out, **arrays)
        info["out"] = args.out
    if args.json:
        print(json.dumps(info))
    else:
        amp = info["accel_amplitude_m_per_s2"]
        print(f"{info['scenario']} scenario, control {args.control}, {info['revs']} revs at "
              f"{info['fs_hz']:g} Hz (natural frequency {cfg.gear.natural_order:.1f} orders)")
        print("acceleration amplitude (m/s²) at orders " + ", ".join(
            f"{o}: {a:.4g}" for o, a in amp.items()))
        print(f"dominant order {info['dominant_order']}, rms {info['accel_rms_m_per_s2']:.4g}"
              f" m/s²" + (f"; saved {args.out}" if args.out else ""))
    return 0


def _with_stop(fn: Callable[[Any], int]) -> int:
    from meshguard.services.runtime import graceful_stop

    with graceful_stop() as stop:
        return fn(stop)


def run_plant(args: argparse.Namespace) -> int:
    from meshguard.services.plant.service import run as run_service
    from meshguard.services.runtime import serve, setup_logging
    from meshguard.services.sensor_wiring import NodeOptions

    cfg = load_config(args)
    setup_logging("plant")
    opts = NodeOptions(speed=args.speed, lockstep=args.lockstep, revs=args.revs)
    creds = credentials_dir(args)
    return serve("plant", cfg.bus.router_endpoint, creds,
                 lambda stop: run_service(cfg, opts, stop, creds), rig=cfg.rig)


def run_daq(args: argparse.Namespace) -> int:
    from meshguard.common.sources.live_daq import is_live_source
    from meshguard.services.daq.service import run as run_service
    from meshguard.services.daq_options import live_from_args, replay_from_args
    from meshguard.services.runtime import serve, setup_logging
    from meshguard.services.sensor_wiring import check_rows

    cfg = load_config(args)
    live = is_live_source(args.source)
    try:  # RecordingError, OrderTrackingError, LiveSourceError: one line
        node = live_from_args(args, cfg) if live else replay_from_args(args, cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    with contextlib.closing(node):  # a live node: outputs to zero, the device released
        try:
            check_rows(node)
        except ValueError as exc:  # SourceShapeError
            raise ConfigError(str(exc)) from None
        setup_logging("daq")
        creds = credentials_dir(args)
        return serve("daq", cfg.bus.router_endpoint, creds,  # live: the device paces
                     lambda stop: run_service(cfg, node, 0.0 if live else args.speed, stop,
                                              creds), rig=cfg.rig)


def run_allocator(args: argparse.Namespace) -> int:
    from meshguard.services.allocator.service import run as run_service

    return _run_service("allocator", run_service, args)


def run_controller(args: argparse.Namespace) -> int:
    from meshguard.services.controller.service import run as run_service

    return _run_service("controller", run_service, args)


def run_monitor(args: argparse.Namespace) -> int:
    from meshguard.services.monitor.service import check_baseline_file
    from meshguard.services.monitor.service import run as run_service

    check_baseline_file(load_config(args))  # a bad file: exit 2 before waiting for a router
    return _run_service("monitor", functools.partial(
        run_service, fresh_baseline=args.fresh_baseline), args)


def _run_service(name: str, run_service: Callable[[Config, Any, Path], int],
                 args: argparse.Namespace) -> int:
    from meshguard.services.runtime import serve, setup_logging

    cfg = load_config(args)
    creds = credentials_dir(args)
    setup_logging(name)
    return serve(name, cfg.bus.router_endpoint, creds,
                 lambda stop: run_service(cfg, stop, creds), rig=cfg.rig)


def run_web(args: argparse.Namespace) -> int:
    """``meshguard run dashboard|exporter``: a read-only web service of every rig."""
    import importlib

    from meshguard.services.runtime import serve, setup_logging

    cfg = load_config(args)
    if args.port is not None:
        cfg = config_mod.override(cfg, bus={f"{args.service}_port": args.port})
    setup_logging(args.service)
    web = importlib.import_module(f"meshguard.services.{args.service}.service")
    creds = credentials_dir(args)
    return serve(args.service, cfg.bus.router_endpoint, creds,
                 lambda stop: web.run(cfg, stop, creds, address=args.address))


RUN_SERVICE: dict[str, Handler] = {
    "allocator": run_allocator, "controller": run_controller, "monitor": run_monitor}


def cmd_echo(args: argparse.Namespace) -> int:
    from meshguard.services import echo

    cfg, rig = config_and_rig_selector(args, default=None)
    return _with_stop(lambda stop: echo.run(cfg.bus.router_endpoint, args.key, rig,
                                            count=args.count, timeout=args.timeout,
                                            full=args.full, stop=stop,
                                            credentials=credentials_dir(args)))


def _passthrough(args: argparse.Namespace, flags: dict[str, str]) -> list[str]:
    """Command-line flags for a child from this command's parsed ``args``."""
    out: list[str] = []
    for dest, flag in flags.items():
        value = getattr(args, dest, None)
        if value is True:
            out.append(flag)
        elif value is not None and value is not False:  # 0 is a value (0 == False)
            out += [flag, str(value)]
    return out


PLANT_FLAGS = {"scenario": "--scenario", "fault_onset_rev": "--fault-onset-rev",
               "noise": "--noise", "seed": "--seed", "lockstep": "--lockstep", "revs": "--revs"}


def cmd_up(args: argparse.Namespace) -> int:
    from meshguard.services import up
    from meshguard.services.runtime import setup_logging

    cfg = load_config(args)
    if args.rigs is not None and args.rig:
        raise ConfigError(f"--rigs {args.rigs}: not with --rig (the rigs are rig1 … rigN)")
    state = state_dir(args)
    common = ["--router", cfg.bus.router_endpoint, "--state-dir", str(state),
              *(["--config", str(absolute(args.config))] if args.config else [])]
    argv = {"allocator": ["run", "allocator", *common],
            "controller": ["run", "controller", *common, *_passthrough(
                args, {"mode": "--mode", "control_start_rev": "--control-start-rev"})],
            "monitor": ["run", "monitor", *common,
                        *_passthrough(args, {"fresh_baseline": "--fresh-baseline"})]}
    if args.source is None:
        argv["plant"] = ["run", "plant", *common, "--speed", str(args.speed),
                         *_passthrough(args, PLANT_FLAGS)]
    else:
        plant_only = [flag for flag in _passthrough(args, PLANT_FLAGS) if flag in
                      PLANT_FLAGS.values()]
        if plant_only:
            raise ConfigError(f"{', '.join(plant_only)}: options of the simulated plant, not "
                              f"of --source")
        argv["daq"] = ["run", "daq", *common, *daq_argv(args)]
    web_urls = {}
    for name in ("dashboard", "exporter"):
        if getattr(args, f"no_{name}"):
            continue
        port = getattr(args, f"{name}_port") or getattr(cfg.bus, f"{name}_port")
        if not 1 <= port <= 65535:
            raise ConfigError(f"--{name}-port {port}: a TCP port, 1–65535")
        argv[name] = ["run", name, *common, "--port", str(port)]
        web_urls[name] = ("127.0.0.1", port, f"http://127.0.0.1:{port}/"
                          + ("metrics" if name == "exporter" else ""))
    setup_logging("up")
    rigs = [cfg.rig] if args.rigs is None else [f"rig{i}" for i in range(1, args.rigs + 1)]
    return up.run(cfg.bus.router_endpoint, rigs, argv, web_urls=web_urls,
                  credentials=credentials_dir(args), state_dir=state)


def cmd_status(args: argparse.Namespace) -> int:
    import time

    from meshguard.common.wire import health
    from meshguard.services import up

    cfg, rig = config_and_rig_selector(args, default="*")
    from meshguard.services.runtime import graceful_stop

    with graceful_stop() as stop:
        found = up.status(cfg.bus.router_endpoint, rig, timeout_s=args.timeout,
                          credentials=credentials_dir(args), stop=stop)
    if args.json:
        print(json.dumps(found))
    elif not found:
        print(f"no live services for rig {rig!r} on {cfg.bus.router_endpoint}")
    else:
        print("\n".join(health.table(found, time.time_ns())))
    return 0


def cmd_alerts(args: argparse.Namespace) -> int:
    from meshguard.services import alerts

    cfg, rig = config_and_rig_selector(args, default=None)
    if args.history:
        return alerts.history(cfg.bus.router_endpoint, rig, from_rev=args.from_rev,
                              to_rev=args.to_rev, severity=args.severity, as_json=args.json,
                              timeout=args.timeout,
                              credentials=credentials_dir(args))
    return _with_stop(lambda stop: alerts.follow(cfg.bus.router_endpoint, rig,
                                                 severity=args.severity, as_json=args.json,
                                                 stop=stop,
                                                 credentials=credentials_dir(args)))


# One register function per command, in --help order; a plug-in command module adds
# its own ``register(sub)`` here.
COMMANDS: list[Callable[[Subparsers], None]] = [
    _add_sim, router.register, credentials_cmd.register, _add_run, _add_up, _add_status,
    _add_alerts, _add_echo, notify.register, record.register, export.register,
    baseline_cmd.register, figures.register,
]


def process_title(args: argparse.Namespace) -> str:
    """What ``ps`` shows for this process: ``meshguard monitor rig1``, ``meshguard up``."""
    what: str = args.service if args.command == "run" else args.command
    rig = getattr(args, "rig", None)
    return " ".join(["meshguard", what, *([rig] if rig else [])])


def main(argv: Sequence[str] | None = None) -> int:
    import setproctitle

    args = build_parser().parse_args(argv)
    if argv is None:  # the process's own command line (not a call from Python): say what runs
        setproctitle.setproctitle(process_title(args))
    handler: Handler = args.handler
    try:
        check_options(args)
        return handler(args)
    except MeshGuardError as exc:  # one line; 2: wrong input, 1: at run time (errors.py)
        print(f"meshguard {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
