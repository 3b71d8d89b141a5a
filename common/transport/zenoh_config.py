"""Zenoh session configurations: clients of the router and the router itself, with the
transport security of ZENOH_NOTES.md (user/password authentication, TLS, mutual TLS) and the
router's access control.

The keys are zenoh 1.10's and are checked by zenoh when a configuration is built (an unknown
or mistyped key raises :class:`zenoh.ZError`):

- client identity: ``transport.auth.usrpwd.{user,password}``;
- router: ``transport.auth.usrpwd.dictionary_file`` (one ``user:password`` a line),
  ``access_control`` (from the router's JSON5 file, ``deploy/router.json5``);
- TLS: ``transport.link.tls.root_ca_certificate`` (the CA that signed the other side),
  ``listen_certificate``/``listen_private_key`` (router) or ``connect_certificate``/
  ``connect_private_key`` (a client, or a router dialling another router), ``enable_mtls``
  (both sides present certificates).

Nothing here reads credentials: :mod:`meshguard.common.transport.credentials` finds the files and
calls these.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

SCOUTING_OFF = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


@dataclass(frozen=True)
class Tls:
    """TLS files of one side of a link.

    ``root_ca`` verifies the other side's certificate; ``certificate``/``private_key`` are this
    side's own (a router's listening certificate, or a client's certificate for mutual TLS).
    ``mutual``: a router requires every client to present a certificate signed by ``root_ca``;
    a client presents its own (zenoh sends none without it).
    """

    root_ca: Path
    certificate: Path | None = None
    private_key: Path | None = None
    mutual: bool = False


def _endpoints(value: str | Sequence[str]) -> list[str]:
    return [value] if isinstance(value, str) else list(value)


def _transport(*, user: str | None, password: str | None, users_file: Path | None,
               tls: Tls | None, listening: bool) -> dict[str, Any]:
    """Authentication and TLS settings as ``{zenoh config path: value}``."""
    out: dict[str, Any] = {}
    if user is not None:
        out["transport/auth/usrpwd/user"] = user
        out["transport/auth/usrpwd/password"] = password or ""
    if users_file is not None:
        out["transport/auth/usrpwd/dictionary_file"] = str(users_file)
    if tls is not None:
        link = "transport/link/tls"
        out[f"{link}/root_ca_certificate"] = str(tls.root_ca)
        # a router presents its listening certificate when it dials another router too
        sides = ("listen", "connect") if listening else ("connect",)
        for side in sides:
            if tls.certificate is not None:
                out[f"{link}/{side}_certificate"] = str(tls.certificate)
            if tls.private_key is not None:
                out[f"{link}/{side}_private_key"] = str(tls.private_key)
        if tls.mutual:
            out[f"{link}/enable_mtls"] = True
    return out


def _insert(conf: zenoh.Config, settings: dict[str, Any]) -> zenoh.Config:
    for path, value in settings.items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def client_config(endpoint: str | Sequence[str], *, user: str | None = None,
                  password: str | None = None, tls: Tls | None = None,
                  connect_timeout_ms: int = -1) -> zenoh.Config:
    """A client of the router at ``endpoint`` (``tcp/host:port`` or ``tls/host:port``) that
    waits for it (``connect_timeout_ms = -1``: forever) and reconnects after losing it
    (ZENOH_NOTES.md). ``user``/``password``: the identity the router's access control knows
    it by; ``tls``: the CA that signed the router's certificate and, for mutual TLS, this
    client's certificate and key."""
    conf: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": _endpoints(endpoint), "timeout_ms": connect_timeout_ms,
                    "retry": RETRY},
        "scouting": SCOUTING_OFF,
    }
    return _insert(zenoh.Config.from_json5(json.dumps(conf)),
                   _transport(user=user, password=password, users_file=None, tls=tls,
                              listening=False))


def router_config(listen: str | Sequence[str] | None = None, *, config_file: Path | None = None,
                  users_file: Path | None = None, tls: Tls | None = None,
                  connect: Sequence[str] = (), user: str | None = None,
                  password: str | None = None) -> zenoh.Config:
    """A router session (a Python session in router mode is a router).

    ``config_file``: a zenoh JSON5 file (``deploy/router.json5``: listen endpoints, scouting
    off, the access-control policy); the other arguments override or add to it. ``listen``:
    the endpoints to listen on (default: the file's). ``users_file``: the ``user:password``
    dictionary every client must authenticate against. ``tls``: the router's certificate,
    key and CA (``mutual``: clients must present certificates too). ``connect``: other routers
    to link with (a mesh), as the identity ``user``/``password``.
    """
    conf = (zenoh.Config.from_file(str(config_file)) if config_file is not None
            else zenoh.Config())
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("scouting", json.dumps(SCOUTING_OFF))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(_endpoints(listen)))
    if connect:
        # a router opens whether or not its peers are up, and keeps dialling them
        conf.insert_json5("connect", json.dumps(
            {"endpoints": list(connect), "exit_on_failure": False, "retry": RETRY}))
    return _insert(conf, _transport(user=user, password=password, users_file=users_file,
                                    tls=tls, listening=True))


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a router configuration listens on."""
    value = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(value, dict):  # zenoh's per-mode form {router: [...], peer: [...]}
        value = value.get("router", [])
    return [str(v) for v in value]
