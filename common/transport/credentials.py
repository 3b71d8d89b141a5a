"""Identities and the credential directory every MeshGuard process reads its secrets from.

The router's access control (``deploy/router.json5``) knows six identities, one zenoh username
each; every service and tool connects as the identity of its role (:data:`SERVICE_IDENTITY`):

- ``sensor`` (the plant or the DAQ bridge): puts ``sensor/**``, hears ``actuator/drive``;
- ``allocator``: puts ``actuator/drive`` and ``control/state``; hears ``control/command`` and
  ``sensor/accel``;
- ``controller``: puts ``control/command`` and ``control/state``; hears ``sensor/accel`` and
  ``control/state``;
- ``monitor``: puts ``monitor/**`` and answers ``monitor/alerts/history``; hears
  ``sensor/accel`` and ``control/state``;
- ``viewer``: hears and asks everything under ``meshguard/**`` and puts nothing (dashboard,
  exporter, notifier, ``echo``, ``alerts``, ``status``, ``record``, ``up``'s watch);
- ``mesh``: another MeshGuard router (recognised by its certificate on a ``tls/`` link).

Each service also declares its own ``alive/<service>/*`` token and answers its own
``health/<service>`` key. A credential directory ``DIR`` (mode 0700, files 0600) holds:

- ``DIR/<identity>.json``: ``{"user": ..., "password": ..., "certificate": ...,
  "private_key": ...}`` (certificate paths relative to ``DIR``, present with TLS);
- ``DIR/router-users.txt``: the router's ``user:password`` dictionary, one identity a line;
- with TLS: ``DIR/ca.pem`` (the CA every side trusts), ``DIR/router-cert.pem`` and
  ``DIR/router-key.pem`` (the router's; also what it presents to another router),
  ``DIR/<identity>-cert.pem`` and ``DIR/<identity>-key.pem``, and ``DIR/ca-key.pem`` (keep it
  off the hosts: it signs new certificates).

:func:`init` makes a fresh set (random passwords; a throw-away CA and certificates made by
``openssl`` with ``tls=True``). Secrets never come from code or the command line.
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import shutil
import stat
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from meshguard.common.config import ConfigError
from meshguard.common.transport.connect import open_client
from meshguard.common.transport.rig_policy import RIG_BOUND_ROLES, bind_to_rigs, username
from meshguard.common.transport.zenoh_config import (
    Tls,
    client_config,
    listen_endpoints,
    router_config,
)
from meshguard.common.wire import keys

IDENTITIES = ("sensor", "allocator", "controller", "monitor", "viewer", "mesh")
CLIENT_IDENTITIES = IDENTITIES[:-1]
SERVICE_IDENTITY = {
    "plant": "sensor", "daq": "sensor",
    "allocator": "allocator", "controller": "controller", "monitor": "monitor",
    **{tool: "viewer" for tool in ("dashboard", "echo", "alerts", "status", "record",
                                   "exporter", "notifier", "notify", "up", "viewer")},
}
USERS_FILE = "router-users.txt"
CA_FILE = "ca.pem"
CA_KEY_FILE = "ca-key.pem"
ROUTER_CERT_FILE = "router-cert.pem"
ROUTER_KEY_FILE = "router-key.pem"
STATE_SUBDIR = "credentials"  # a deployment's set: <state dir>/credentials
RUN_MARKER = "made-by-meshguard-up"
DIRECTORY_ENV = "MESHGUARD_CREDENTIALS"
CERT_DAYS = 825
_HINT = "make a set with `meshguard credentials init DIR`"
_HOST = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252})|[0-9A-Fa-f:.]{2,45}")


class CredentialsError(ConfigError):
    """A credential file is missing, unreadable, malformed or readable by others."""


@dataclass(frozen=True)
class Identity:
    """One identity's secrets: the zenoh user/password and, with TLS, its certificate."""

    name: str
    user: str
    password: str
    certificate: Path | None = None
    private_key: Path | None = None


def identity_of(service: str) -> str:
    """The identity a service or tool connects as (``plant`` → ``sensor``, ``echo`` →
    ``viewer``); an identity name maps to itself."""
    if service in IDENTITIES:
        return service
    try:
        return SERVICE_IDENTITY[service]
    except KeyError:
        raise CredentialsError(f"no identity for {service!r}: one of "
                               f"{', '.join(sorted(SERVICE_IDENTITY))}") from None


def _secret_file(path: Path) -> Path:
    """``path`` if it exists and only its owner may read it; CredentialsError otherwise."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise CredentialsError(f"no credentials: {path} is missing ({_HINT})") from None
    except OSError as exc:
        raise CredentialsError(f"cannot read {path}: {exc.strerror}") from None
    if not stat.S_ISREG(mode):
        raise CredentialsError(f"{path} is not a file")
    if mode & 0o077:
        raise CredentialsError(f"{path} is readable by others (mode {stat.S_IMODE(mode):04o}):"
                               f" chmod 600 it")
    return path


def _existing(path: Path, what: str) -> Path:
    if not path.is_file():
        raise CredentialsError(f"no credentials: {path} is missing ({what})")
    return path


def identity_file(directory: Path, identity: str, rig: str | None = None) -> Path:
    """Where ``identity``'s secrets are: ``directory/<rig>/<identity>.json`` when the set binds
    that identity to ``rig`` (``init(..., rigs=...)``), else ``directory/<identity>.json``."""
    bound = Path(directory) / rig / f"{identity}.json" if rig else None
    return bound if bound is not None and bound.exists() else Path(directory) / f"{identity}.json"


def rigs_of(directory: Path) -> list[str]:
    """The rigs a credential set has bound identities for (its ``<rig>/`` folders)."""
    return sorted(d.name for d in Path(directory).iterdir()
                  if d.is_dir() and any((d / f"{r}.json").exists() for r in RIG_BOUND_ROLES))


def load_identity(directory: Path, identity: str, rig: str | None = None) -> Identity:
    """Read ``identity``'s file (:func:`identity_file`); CredentialsError naming the file if it
    is missing, malformed or readable by others."""
    path = _secret_file(identity_file(directory, identity, rig))
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CredentialsError(f"{path}: not a credentials file ({exc})") from None
    if not isinstance(data, dict):
        raise CredentialsError(f"{path}: expected a JSON object")
    user, password = data.get("user"), data.get("password")
    for field, value in (("user", user), ("password", password)):
        if not isinstance(value, str) or not value or any(c in value for c in ":\n\r"):
            raise CredentialsError(f"{path}: {field!r} must be a non-empty string without "
                                   f"':' or line breaks")
    files: dict[str, Path | None] = {}
    for field in ("certificate", "private_key"):
        value = data.get(field)
        if value is not None and not isinstance(value, str):
            raise CredentialsError(f"{path}: {field!r} must be a file name")
        files[field] = None if value is None else path.parent / value
    assert isinstance(user, str) and isinstance(password, str)
    return Identity(identity, user, password, files["certificate"], files["private_key"])


def _is_tls(endpoints: Sequence[str]) -> bool:
    return any(e.startswith("tls/") for e in endpoints)


def _own_tls(directory: Path, ident: Identity, why: str) -> Tls:
    """The CA and ``ident``'s certificate and key (mutual TLS)."""
    if ident.certificate is None or ident.private_key is None:
        raise CredentialsError(f"{Path(directory) / (ident.name + '.json')} names no "
                               f"certificate, needed for {why} (make the set with "
                               f"`meshguard credentials init DIR --tls`)")
    return Tls(root_ca=_existing(Path(directory) / CA_FILE, f"the CA, for {why}"),
               certificate=_existing(ident.certificate, f"{ident.name}'s certificate"),
               private_key=_secret_file(ident.private_key), mutual=True)


def client_config_for(directory: Path, service: str, endpoint: str, *,
                      connect_timeout_ms: int = -1, rig: str | None = None) -> zenoh.Config:
    """The client configuration of ``service`` (or an identity name) for the router at
    ``endpoint``, with its identity from ``directory`` (bound to ``rig`` where the set has
    per-rig identities): user/password always, and for a ``tls/`` endpoint the CA and the
    identity's certificate (mutual TLS).

    The one call each service or tool makes: ``zenoh.open(client_config_for(args.credentials,
    "echo", endpoint))``. Raises CredentialsError naming the file it wanted.
    """
    ident = load_identity(directory, identity_of(service), rig)
    tls = _own_tls(directory, ident, f"the TLS endpoint {endpoint}") if _is_tls([endpoint]) \
        else None
    return client_config(endpoint, user=ident.user, password=ident.password, tls=tls,
                         connect_timeout_ms=connect_timeout_ms)


def open_session_as(service: str, endpoint: str, directory: Path, *, stop: threading.Event,
                    log: logging.Logger, timeout_s: float | None = None,
                    rig: str | None = None) -> zenoh.Session:
    """A client session of ``service``'s identity (from ``directory``, bound to ``rig`` where
    the set has per-rig identities) to the router at ``endpoint``: waits up to ``timeout_s``
    (None: as long as it takes) and honours ``stop`` (common/transport/connect.py
    ``open_client``)."""
    return open_client(lambda ms: client_config_for(directory, service, endpoint,
                                                    connect_timeout_ms=ms, rig=rig),
                       endpoint, timeout_s=timeout_s, stop=stop, log=log)


def router_config_for(directory: Path, *, config_file: Path, listen: Sequence[str] | None = None,
                      connect: Sequence[str] = ()) -> zenoh.Config:
    """The router's configuration: ``config_file`` (its access-control policy) with the
    user/password dictionary of ``directory``; with ``tls/`` endpoints the router's certificate,
    key and the CA, mutual TLS required. ``connect``: other routers to link with, as the
    ``mesh`` identity. Raises CredentialsError naming a missing file."""
    directory = Path(directory)
    users = _secret_file(directory / USERS_FILE)
    try:
        conf = router_config(listen, config_file=config_file)
    except zenoh.ZError as exc:
        raise CredentialsError(f"{config_file}: not a valid zenoh router configuration: "
                               f"{str(exc).split(' at /')[0]}") from None
    endpoints = [*listen_endpoints(conf), *connect]
    tls = None
    if _is_tls(endpoints):
        why = "the router's tls/ endpoints"
        tls = Tls(root_ca=_existing(directory / CA_FILE, f"the CA, for {why}"),
                  certificate=_existing(directory / ROUTER_CERT_FILE, f"for {why}"),
                  private_key=_secret_file(directory / ROUTER_KEY_FILE), mutual=True)
    mesh = load_identity(directory, "mesh") if connect else None
    conf = router_config(listen, config_file=config_file, users_file=users, tls=tls,
                         connect=connect, user=mesh.user if mesh else None,
                         password=mesh.password if mesh else None)
    rigs = rigs_of(directory)
    if rigs:  # a set with per-rig identities: each may touch only its rig's keys
        acl = json.loads(conf.get_json("access_control"))
        conf.insert_json5("access_control", json.dumps(bind_to_rigs(acl, rigs)))
    return conf


def _write_secret(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def _openssl(openssl: str, *args: str, cwd: Path) -> None:
    try:
        subprocess.run([openssl, *args], cwd=cwd, check=True, capture_output=True, text=True,
                       timeout=60)
    except subprocess.CalledProcessError as exc:
        last = (exc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise CredentialsError(f"openssl {args[0]} failed: {last}") from None


_EC = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")


def _make_certificates(directory: Path, hosts: Sequence[str], openssl: str) -> list[Path]:
    """A throw-away CA, the router's certificate (valid for ``hosts``, for serving and for
    dialling other routers) and one client certificate per client identity, all by openssl."""
    for host in hosts:
        if not _HOST.fullmatch(host):
            raise CredentialsError(f"TLS host {host!r}: expected a host name or an IP address")
    if shutil.which(openssl) is None:
        raise CredentialsError(f"TLS certificates need {openssl!r}, which is not installed")
    _openssl(openssl, "req", "-x509", *_EC, "-keyout", CA_KEY_FILE, "-out", CA_FILE,
             "-days", str(CERT_DAYS), "-subj", "/CN=meshguard-ca",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=directory)
    made = [directory / CA_FILE, directory / CA_KEY_FILE]
    sans = ",".join(f"IP:{h}" if h.replace(".", "").isdigit() or ":" in h else f"DNS:{h}"
                    for h in hosts)
    leaves = {"router": sans, **{i: f"DNS:{i}" for i in CLIENT_IDENTITIES}}
    for name, san in leaves.items():
        cert, key, csr, ext = (f"{name}-cert.pem", f"{name}-key.pem", f"{name}.csr",
                               f"{name}.ext")
        (directory / ext).write_text(
            f"subjectAltName={san}\nbasicConstraints=critical,CA:FALSE\n"
            f"keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
        _openssl(openssl, "req", "-new", *_EC, "-keyout", key, "-out", csr,
                 "-subj", f"/CN={name}", cwd=directory)
        _openssl(openssl, "x509", "-req", "-in", csr, "-CA", CA_FILE, "-CAkey", CA_KEY_FILE,
                 "-set_serial", f"0x{secrets.token_hex(16)}", "-days", str(CERT_DAYS),
                 "-extfile", ext, "-out", cert, cwd=directory)
        (directory / csr).unlink()
        (directory / ext).unlink()
        made += [directory / cert, directory / key]
    for path in made:
        path.chmod(0o600)
    return made


def init(directory: Path, *, tls: bool = False, hosts: Sequence[str] = ("localhost",
                                                                          "127.0.0.1"),
         force: bool = False, openssl: str = "openssl", rigs: Sequence[str] = ()
         ) -> list[Path]:
    """Make a fresh credential set in ``directory`` (created 0700; files 0600): a random
    password per identity, the router's dictionary and, with ``tls``, a throw-away CA and
    certificates (the router's valid for ``hosts``). With ``rigs``, the service identities
    (:data:`RIG_BOUND_ROLES`) are made per rig, ``directory/<rig>/<identity>.json`` with the
    username ``<identity>@<rig>``, and none for every rig: the router lets each touch only its
    rig's keys (:mod:`~meshguard.common.transport.rig_policy`); the viewer and the mesh stay
    fleet-wide. Refuses to overwrite an existing set unless ``force`` (which removes the old
    set's identity files first). Returns the files written."""
    directory = Path(directory)
    for rig in rigs:
        if rig == "*" or not rig:
            raise CredentialsError(f"rig {rig!r}: name each rig ([a-z0-9-]{{1,32}})")
        try:
            keys.check_rig(rig)
        except ValueError as exc:
            raise CredentialsError(str(exc)) from None
    stale = [directory / f"{i}.json" for i in IDENTITIES]
    if directory.is_dir():
        stale += [d / f"{i}.json" for d in directory.iterdir() if d.is_dir()
                  for i in RIG_BOUND_ROLES]
    existing = [p for p in stale if p.exists()]
    if existing and not force:
        raise CredentialsError(f"{existing[0]} exists: a set is already there "
                               f"(`meshguard credentials init --force` replaces it)")
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        directory.chmod(0o700)
    except OSError as exc:
        raise CredentialsError(f"cannot make {directory}: {exc.strerror}") from None
    for path in existing:
        path.unlink()
    made = _make_certificates(directory, hosts, openssl) if tls else []
    users = []
    wanted: list[tuple[str, str | None]] = [
        (identity, None) for identity in IDENTITIES if not (rigs and identity in RIG_BOUND_ROLES)]
    wanted += [(identity, rig) for rig in rigs for identity in RIG_BOUND_ROLES]
    for identity, bound in wanted:
        password = secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: no ':' for the dictionary
        user = identity if bound is None else username(identity, bound)
        entry: dict[str, str] = {"user": user, "password": password}
        if tls:
            own = "router" if identity == "mesh" else identity
            up = "" if bound is None else "../"  # the role's certificate, for every rig
            entry.update(certificate=f"{up}{own}-cert.pem", private_key=f"{up}{own}-key.pem")
        home = directory if bound is None else directory / bound
        if bound is not None:
            home.mkdir(mode=0o700, exist_ok=True)
        _write_secret(home / f"{identity}.json", json.dumps(entry, indent=1) + "\n")
        made.append(home / f"{identity}.json")
        users.append(f"{user}:{password}\n")
    _write_secret(directory / USERS_FILE, "".join(users))
    made.append(directory / USERS_FILE)
    return made


def init_for_run(directory: Path, rigs: Sequence[str] = ()) -> list[Path]:
    """A fresh set for one ``meshguard up`` run in ``directory`` (its service identities bound
    to ``rigs``), replacing the previous run's.
    A set that ``up`` did not make (no ``made-by-meshguard-up`` marker: a deployment's, from
    ``meshguard credentials init``) is never replaced: CredentialsError."""
    directory = Path(directory)
    marker = directory / RUN_MARKER
    if (directory / "viewer.json").exists() and not marker.exists():
        raise CredentialsError(f"{directory} holds a credential set that `meshguard up` did not "
                               f"make; give up another directory")
    made = init(directory, force=True, rigs=rigs)
    _write_secret(marker, "this set is replaced by the next `meshguard up`\n")
    return [*made, marker]
