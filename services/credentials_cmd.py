"""``meshguard credentials``: make the credential directory the router and every service read
their identity from (common/transport/credentials.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from meshguard.common.config import ConfigError
from meshguard.common.transport import credentials

DESCRIPTION = """\
Make a fresh credential set in DIR (mode 0700, files 0600): a random password for each
identity the router's access control knows (sensor, allocator, controller, monitor, viewer,
mesh) in DIR/<identity>.json, and the router's user:password dictionary DIR/router-users.txt.
With --rigs the service identities are made per rig instead, DIR/<rig>/<identity>.json, and
the router started on DIR lets each touch only its own rig's keys: a stolen rig1 sensor
identity cannot publish for rig2. With --tls also a throw-away CA (DIR/ca.pem,
DIR/ca-key.pem) and, signed by it, the router's certificate (valid for each --tls-host) and
one client certificate per identity, made with openssl. Copy to each host only the files
its services need (docs/deploy.md); keep ca-key.pem on no host."""

EPILOG = """\
examples:
  meshguard credentials init ./creds
  meshguard credentials init ./creds --rigs rig1,rig2     # each rig's services bound to it
  meshguard credentials init /etc/meshguard/credentials --tls --tls-host bench-pc \\
      --tls-host 192.168.1.10
  meshguard router --credentials ./creds &
  meshguard echo sensor/accel --credentials ./creds --count 3
"""


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``credentials`` subcommand to the ``meshguard`` parser."""
    p = sub.add_parser("credentials", help="make the credentials the router and services use",
                       description="Manage MeshGuard's credential directories.")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    init = actions.add_parser("init", help="make a fresh credential set in DIR",
                              description=DESCRIPTION, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    init.add_argument("dir", metavar="DIR", type=Path, help="directory to create or fill")
    init.add_argument("--tls", action="store_true",
                      help="also a throw-away CA and certificates for tls/ endpoints (openssl)")
    init.add_argument("--tls-host", metavar="NAME", action="append",
                      help="a host name or IP address clients use to reach the router; "
                           "repeatable (default: localhost and 127.0.0.1)")
    init.add_argument("--rigs", dest="bound_rigs", metavar="RIG1,RIG2",
                      help="bind the service identities to these rigs: DIR/<rig>/<identity>.json "
                           "for sensor, allocator, controller and monitor, each allowed only its "
                           "own rig's keys (the viewer and the mesh stay fleet-wide)")
    init.add_argument("--force", action="store_true", help="replace an existing set")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """``meshguard credentials init``: exit 0, or 2 with one line on stderr."""
    hosts = args.tls_host or ["localhost", "127.0.0.1"]
    if args.tls_host and not args.tls:
        print("meshguard credentials: error: --tls-host needs --tls", file=sys.stderr)
        return 2
    try:
        rigs = [r.strip() for r in args.bound_rigs.split(",")] if args.bound_rigs else []
        made = credentials.init(args.dir, tls=args.tls, hosts=hosts, force=args.force,
                                rigs=rigs)
    except ConfigError as exc:
        print(f"meshguard credentials: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(made)} files to {args.dir}: "
          + ", ".join(sorted(str(p.relative_to(args.dir)) for p in made)))
    return 0
