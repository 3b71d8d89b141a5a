"""``meshguard router``: the zenoh router every service connects to (a Python session in router
mode, ZENOH_NOTES.md), with user/password authentication and the access-control policy of
``deploy/router.json5`` on.

``--credentials DIR`` gives the ``user:password`` dictionary (``DIR/router-users.txt``) and, for
``tls/`` endpoints, the router's certificate (mutual TLS); ``--connect`` links it with other
routers (a mesh, over ``tls/``: the routers recognise each other by their certificates).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path

import zenoh

from meshguard.common.config import ConfigError
from meshguard.common.transport import credentials
from meshguard.common.transport.connect import EndpointError, endpoint, zenoh_message
from meshguard.common.transport.zenoh_config import listen_endpoints, router_config
from meshguard.services.options import absolute, add_state_options, credentials_dir
from meshguard.services.package_data import deploy_file

log = logging.getLogger("meshguard.router")
DEFAULT_POLICY = deploy_file("router.json5")

DESCRIPTION = """\
Run the zenoh router every MeshGuard service connects to as a client (zenoh's router is a
Python session in router mode; no zenohd needed). Every client must authenticate with a
user and password from the credential directory, and the access-control policy of --config
(deny by default) allows each identity only its own topics: only the allocator may put
actuator/drive, only the controller control/command, viewers put nothing."""

EPILOG = """\
examples:
  meshguard credentials init /etc/meshguard/credentials --tls --tls-host bench-pc
  meshguard router --credentials /etc/meshguard/credentials
  meshguard router --credentials DIR --listen tls/0.0.0.0:7448 --listen tcp/127.0.0.1:7447
  meshguard router --credentials DIR --connect tls/bench-pc:7448   # a mesh of two routers
"""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``router`` subcommand to the ``meshguard`` parser."""
    p = sub.add_parser("router", help="run the zenoh router, with authentication and access "
                                      "control", description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_state_options(p)  # credentials: router-users.txt; ca.pem, router-*.pem for tls/
    p.add_argument("--config", metavar="FILE.json5", type=Path, default=DEFAULT_POLICY,
                   help="zenoh router configuration with the access-control policy "
                        "(default: the installed deploy/router.json5)")
    p.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="endpoint to listen on, tcp/HOST:PORT or tls/HOST:PORT; repeatable "
                        "(default: the config file's, tcp/127.0.0.1:7447)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help="another router to link with (a mesh), tls/HOST:PORT; repeatable")
    p.add_argument("--no-auth", action="store_true",
                   help="development only: no authentication and no access control (anyone "
                        "who reaches the port can move the actuators)")
    p.set_defaults(handler=run_command)


def configure(args: argparse.Namespace) -> zenoh.Config:
    """The router configuration the command line asks for; ConfigError or EndpointError (one
    line) if it is inconsistent, an endpoint malformed or a file missing."""
    listen = [endpoint(e) for e in args.listen] if args.listen else None
    connect = [endpoint(e) for e in args.connect]
    if args.no_auth:
        if args.credentials is not None:
            raise ConfigError("--no-auth and --credentials contradict each other")
        return router_config(listen or ["tcp/127.0.0.1:7447"], connect=connect)
    for other in connect:
        if not other.startswith("tls/"):
            raise ConfigError(f"--connect {other}: a router-to-router link must be tls/ "
                              f"(the routers recognise each other by their certificates; "
                              f"zenoh's user/password authenticates only the dialling side)")
    if not args.config.is_file():
        raise ConfigError(f"--config {args.config}: no such file")
    return credentials.router_config_for(credentials_dir(args), config_file=absolute(args.config),
                                         listen=listen, connect=connect)


def serve(conf: zenoh.Config, stop: threading.Event) -> int:
    """Serve as the router configured by ``conf`` until ``stop`` is set."""
    endpoints = ", ".join(listen_endpoints(conf))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        log.error("cannot start the router on %s: %s (is another one running?)", endpoints,
                  zenoh_message(exc))
        return 1
    with session:
        log.info("router listening on %s", endpoints)
        stop.wait()
    return 0


def run_command(args: argparse.Namespace) -> int:
    """``meshguard router``: exit 0 when stopped, 1 if it cannot start, 2 on bad usage."""
    from meshguard.services.runtime import graceful_stop, setup_logging

    try:
        conf = configure(args)
    except (ConfigError, EndpointError) as exc:
        print(f"meshguard router: error: {exc}", file=sys.stderr)
        return 2
    setup_logging("router")
    with graceful_stop() as stop:
        return serve(conf, stop)
