"""``meshguard up``: a zenoh router and, for each rig, every service as child processes,
supervised.

Children are ``meshguard router`` and ``meshguard run <service> --rig <rig>`` with the flags
passed through; every rig gets a sensor node (the simulated plant, or with ``--source`` the
DAQ bridge replaying or reading it), an allocator, a controller and a monitor, all on the one
router; the run gets one web dashboard and one Prometheus exporter for every rig (their URLs
printed; ``--no-dashboard`` / ``--no-exporter`` leave them out). What a user can rely on:

- Everything runs in the caller's working directory, and every relative path resolves there
  (services/options.py). The deployment's state directory (``--state-dir``, else
  ``$MESHGUARD_STATE_DIR``, else ``./var/meshguard``) is printed (``state: DIR``) and given to
  every child: it holds the alert store, the baselines and the run's credentials.
- A fresh credential set for the run (common/transport/credentials.py: a random password per
  identity, 0600 files) is written to ``--credentials DIR`` (default
  ``$MESHGUARD_CREDENTIALS``, else ``<state>/credentials``) and printed (``credentials:
  DIR``); the router and every child get ``--credentials DIR``, and
  ``echo``/``alerts``/``status`` started in the same directory find it at the same default.
  A set ``up`` did not make (``meshguard credentials init``) is never replaced (exit 2).
- A taken port is refused before anything starts (exit 2): ``up`` never joins a bus it did
  not start, and a program that is not a router on the port cannot make it hang; likewise
  the dashboard's and the exporter's HTTP ports. A port taken while a dead router waits for
  its restart ends the run (exit 1).
- Every child, the router included, is restarted when it dies, after an exponential back-off
  (:class:`RestartPolicy`, up to 30 s between tries, never giving up); the reason (exit
  status or signal) and the delay are logged at each death. A child that exits with
  status 2 (its options or configuration are wrong: it said why on stderr) is not restarted,
  it ends the run (exit 2). The services reconnect to a restarted router by themselves.
- The children die with ``up``, even on ``kill -9`` (own process group, parent-death signal:
  :mod:`meshguard.services.procs`).
- The sensor nodes finishing (the plants after ``--revs``, the DAQ bridges at the end of a
  replay) end the run once the others have drained what was published: when no
  ``control/*`` or ``monitor/*`` message has come for ``DRAIN_QUIET_S`` (at most
  ``DRAIN_MAX_S``); then every service stops, exit 0. Ctrl-C / SIGTERM stop the services,
  then the router (SIGTERM, 10 s, SIGKILL); exit 0. A second Ctrl-C kills every child at
  once.

``meshguard status`` lists the live services of each rig from their liveliness tokens, with
what each one's health query answers (:func:`status`).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import subprocess
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from meshguard.common.config import ConfigError
from meshguard.common.transport import credentials as credentials_mod
from meshguard.common.transport.bus import Received
from meshguard.common.transport.connect import EndpointError, parse_endpoint
from meshguard.common.transport.viewer import Alive, ViewerBus, ZenohViewerBus
from meshguard.common.wire import keys, messages
from meshguard.services import procs
from meshguard.services.runtime import graceful_stop

log = logging.getLogger("meshguard.up")
CONSUMERS = ("allocator", "controller", "monitor")  # per rig, started before its sensor node
SENSOR_NODES = ("plant", "daq")
WEB = ("dashboard", "exporter")  # once per run, every rig
ROUTER_START_S = 20.0
SERVICES_START_S = 30.0
POLL_S = 0.05
DRAIN_QUIET_S = 2.0  # no control/monitor message for this long: the consumers are done
DRAIN_MAX_S = 60.0
BAD_CONFIG = 2  # a child's exit status for wrong options or configuration (services/cli.py)


@dataclass(frozen=True)
class RestartPolicy:
    """When to restart a child that died: ``initial_s`` after a death that followed at least
    ``stable_s`` of running, doubling with each further quick death up to ``max_s``; never
    giving up (only exit status 2, a refused configuration, is not restarted)."""

    initial_s: float = 0.25
    max_s: float = 30.0
    stable_s: float = 60.0

    def next(self, quick_deaths: int, uptime_s: float) -> tuple[float, int]:
        """``(seconds to wait before restarting, quick deaths counted after this one)`` for a
        child that died after running ``uptime_s`` seconds, ``quick_deaths`` before it."""
        streak = 0 if uptime_s >= self.stable_s else quick_deaths
        return min(self.initial_s * 2.0**min(streak, 64), self.max_s), streak + 1


@dataclass
class Child:
    service: str  # "router" or a service name
    rig: str | None
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    shows: str | None = None  # a web service: the rig it shows first (and holds its token on)
    started_at: float = 0.0  # monotonic
    quick_deaths: int = 0  # deaths in a row, each soon after its start (RestartPolicy)
    restart_at: float | None = None
    done: bool = False  # finished by itself with status 0 (a sensor node at its end)

    @property
    def label(self) -> str:
        return self.service if self.rig is None else f"{self.service} of rig {self.rig}"

    @property
    def token(self) -> tuple[str, str]:
        """``(rig, service)`` of the liveliness token it declares once up."""
        return (self.rig or self.shows or "", self.service)

    def start(self) -> None:
        self.proc = procs.start(self.argv)
        self.started_at = time.monotonic()
        self.restart_at = None


class Supervisor:
    """The children of one ``up`` run and what to do when one of them ends."""

    def __init__(self, router: Child, services: list[Child], policy: RestartPolicy,
                 port: tuple[str, int]) -> None:
        self.router, self.services, self.policy = router, services, policy
        self.port = port  # (host, port) the router listens on

    @property
    def children(self) -> list[Child]:
        return [self.router, *self.services]

    @property
    def sensor_nodes(self) -> list[Child]:
        return [c for c in self.services if c.service in SENSOR_NODES]

    def step(self, now: float) -> int | None:
        """Restart children that are due, schedule restarts for those that died; an exit code
        once the run is over (every sensor node done: 0; a port taken while the router was
        down: 1; a child that refused its configuration: 2)."""
        for child in self.children:
            if child.done or child.proc is None:
                continue
            if child.restart_at is not None:
                if now >= child.restart_at:
                    if child is self.router and not procs.port_is_free(*self.port):
                        log.error("port %d was taken while the router was down; stopping "
                                  "rather than joining a foreign bus", self.port[1])
                        return 1
                    child.start()
                    log.info("%s restarted (pid %d)", child.label, child.proc.pid)
                continue
            code = child.proc.poll()
            if code is None:
                continue
            if code == 0 and child.service in SENSOR_NODES:
                log.info("%s finished %s", child.label, "its revolutions"
                         if child.service == "plant" else "its source")
                child.done = True
                continue
            if code == BAD_CONFIG:
                log.error("%s refused its options or configuration (exit status 2, its "
                          "error is above); not restarting it", child.label)
                return BAD_CONFIG
            delay, child.quick_deaths = self.policy.next(child.quick_deaths,
                                                         now - child.started_at)
            log.warning("%s died (%s); restarting in %g s (it ran %.1f s; death %d in a row)",
                        child.label, procs.exit_reason(code), delay, now - child.started_at,
                        child.quick_deaths)
            child.restart_at = now + delay
        nodes = self.sensor_nodes
        if nodes and all(c.done for c in nodes):
            return 0
        return None

    def stop(self) -> None:
        """Sensor nodes first, then the other services (SIGTERM together, 10 s, SIGKILL),
        then the router."""
        nodes = self.sensor_nodes
        for group in (nodes, [c for c in self.services if c not in nodes], [self.router]):
            for proc in procs.stop(c.proc for c in group if c.proc is not None):
                log.warning("pid %d did not stop within %g s; killed", proc.pid,
                            procs.STOP_TIMEOUT_S)

    def kill(self) -> None:
        """SIGKILL every child now (a second Ctrl-C)."""
        for child in self.children:
            if child.proc is not None and child.proc.poll() is None:
                procs.kill(child.proc)


def plan(endpoint: str, rigs: Sequence[str], service_argv: dict[str, list[str]],
         credentials: Path) -> tuple[Child, list[Child]]:
    """The router, one child per (rig, service) for the rig services of ``service_argv``
    (the consumers, then ``plant`` or ``daq``), and one per run for its web services
    (``dashboard``, ``exporter``: ``--rig`` is the rig they show first).
    ``service_argv[service]`` gets ``--rig <rig>`` appended; every child gets
    ``--credentials <credentials>``."""
    creds = ["--credentials", str(credentials)]
    router = Child("router", None, ["router", "--listen", endpoint, *creds])
    per_rig = [n for n in (*CONSUMERS, *SENSOR_NODES) if n in service_argv]
    services = [Child(name, rig, [*service_argv[name], "--rig", rig, *creds])
                for name in per_rig for rig in rigs]
    services += [Child(name, None, [*service_argv[name], "--rig", rigs[0], *creds],
                       shows=rigs[0]) for name in WEB if name in service_argv]
    return router, services


def run(endpoint: str, rigs: Sequence[str], service_argv: dict[str, list[str]], *,
        credentials: Path, state_dir: Path,
        web_urls: dict[str, tuple[str, int, str]] | None = None,
        policy: RestartPolicy = RestartPolicy()) -> int:
    """Run the router and every rig's services until the sensor nodes are done or a signal
    stops it, with a fresh credential set for this run in ``credentials`` (printed; never
    replacing a set ``up`` did not make) and the deployment's state in ``state_dir`` (printed;
    the children get it as ``--state-dir``). ``web_urls[service] = (host, port, url)`` for each
    web service of ``service_argv``: its port is checked, its URL printed once it is up.
    Raises :class:`ConfigError` (exit 2) if a port is taken or ``credentials`` holds
    another set."""
    try:
        _, host, port = parse_endpoint(endpoint)
    except EndpointError as exc:
        raise ConfigError(str(exc)) from None
    if not procs.port_is_free(host, port):
        raise ConfigError(f"{endpoint}: port {port} is taken (another router or another "
                          f"program listens there); choose a free one with --router "
                          f"tcp/{host}:PORT")
    web_urls = web_urls or {}
    for service, (web_host, web_port, _) in web_urls.items():
        if not procs.port_is_free(web_host, web_port):
            raise ConfigError(f"the {service}'s port {web_port} is taken; choose another with "
                              f"--{service}-port PORT, or leave it out with --no-{service}")
    credentials = Path(credentials).resolve()
    credentials_mod.init_for_run(credentials, rigs)
    print(f"state: {Path(state_dir).resolve()}", flush=True)
    print(f"credentials: {credentials}", flush=True)
    router, services = plan(endpoint, rigs, service_argv, credentials)
    sup = Supervisor(router, services, policy, (host, port))
    with graceful_stop(on_force=sup.kill) as stop:
        try:
            return _run(sup, endpoint, credentials, stop,
                        {name: url for name, (_, _, url) in web_urls.items()})
        finally:
            sup.stop()


def _run(sup: Supervisor, endpoint: str, credentials: Path, stop: threading.Event,
         urls: dict[str, str]) -> int:
    router = sup.router
    router.start()
    assert router.proc is not None
    host, port = sup.port
    proc = router.proc
    if not procs.wait_for_port(host, port, timeout_s=ROUTER_START_S, stop=stop,
                               alive=lambda: proc.poll() is None):
        if stop.is_set():
            return 0
        log.error("the router did not come up on %s (%s)", endpoint,
                  "still starting" if proc.poll() is None else procs.exit_reason(proc.returncode))
        return 1
    print(f"router up: {endpoint} (pid {proc.pid})", flush=True)
    announce: queue.Queue[str] = queue.Queue()
    seen: set[Alive] = set()
    activity = _Activity()

    def on_token(token: Alive, present: bool) -> None:
        if present and token not in seen:
            seen.add(token)
            where = urls.get(token.service, f"rig {token.rig}")
            announce.put(f"{token.service} up: {where} (pid {token.pid})")

    with ZenohViewerBus(endpoint, "up", credentials, timeout_s=ROUTER_START_S,
                        stop=stop) as bus:
        bus.watch_alive(keys.alive("*", "*"), on_token, history=True)
        for topic in ("control/**", "monitor/**"):
            bus.subscribe(keys.topic("*", topic), activity)
        # the sensor nodes last, once the others listen, so no one misses revolution 0
        nodes = sup.sensor_nodes
        others = [c for c in sup.services if c not in nodes]
        for child in others:
            child.start()
        missing = procs.wait_alive(bus, {c.token for c in others},
                                   timeout_s=SERVICES_START_S, stop=stop)
        if missing:
            log.warning("not up after %g s: %s; starting the sensor nodes anyway",
                        SERVICES_START_S,
                        ", ".join(f"{s} of rig {r}" for r, s in sorted(missing)))
        for child in nodes:
            child.start()
        while not stop.is_set():
            while not announce.empty():
                print(announce.get_nowait(), flush=True)
            code = sup.step(time.monotonic())
            if code == 0:
                _drain(activity, stop)
            if code is not None:
                return code
            stop.wait(POLL_S)
    return 0


class _Activity:
    """When the last control/monitor message came (monotonic s): a subscription's receiver
    that keeps nothing else."""

    def __init__(self) -> None:
        self.last = time.monotonic()

    def push(self, item: Received) -> None:
        self.last = time.monotonic()


def _drain(activity: _Activity, stop: threading.Event) -> None:
    """Wait until no control/monitor message came for ``DRAIN_QUIET_S`` (the consumers have
    handled the last revolutions), at most ``DRAIN_MAX_S``, or ``stop``."""
    log.info("every sensor node finished; waiting for the others to drain what it published")
    deadline = time.monotonic() + DRAIN_MAX_S
    while not stop.is_set():
        now = time.monotonic()
        if now - activity.last >= DRAIN_QUIET_S:
            log.info("drained; stopping every service")
            return
        if now >= deadline:
            log.warning("still busy after %g s; stopping every service anyway", DRAIN_MAX_S)
            return
        stop.wait(min(POLL_S * 4, DRAIN_QUIET_S - (now - activity.last)))


def status(endpoint: str, rig: str, *, timeout_s: float, credentials: Path,
           stop: threading.Event | None = None) -> list[dict[str, Any]]:
    """Live services (rig, service, pid) from their liveliness tokens, sorted, each with its
    ``health`` (the reply to its ``health/<service>`` query as a dict, counters as ints; None
    when a live service did not answer within ``timeout_s``), asked as the viewer identity of
    ``credentials``. Raises :class:`~meshguard.common.transport.connect.RouterUnavailable` when no
    router answers within ``timeout_s``."""
    with ZenohViewerBus(endpoint, "status", credentials, timeout_s=timeout_s,
                        stop=stop) as bus:
        live = sorted(bus.alive(rig, timeout_s=timeout_s))
        found = _health_replies(bus, rig, timeout_s) if live else {}
    return [{**dataclasses.asdict(a), "health": found.get((a.rig, a.service, a.pid))}
            for a in live]


def _health_replies(bus: ViewerBus, rig: str, timeout_s: float
                    ) -> dict[tuple[str, str, int], dict[str, Any]]:
    """Every health reply of ``rig`` (or ``*``) by (rig, service, pid); a reply that does not
    decode, or whose service is not its key's, is logged and left out."""
    out: dict[tuple[str, str, int], dict[str, Any]] = {}
    # every process answers on its service's key: two instances of one service share it (the
    # viewer bus consolidates none away)
    for reply in bus.get(keys.health(rig), timeout=timeout_s):
        if not reply.ok:
            continue
        key = reply.key
        try:
            h = messages.decode(reply.payload, messages.Health, key=key)
        except messages.MessageError as exc:
            log.warning("health reply on %s rejected: %s", key, exc)
            continue
        if key != keys.health(h.rig, h.service):
            log.warning("health reply of %s on %s rejected: not its key", h.service, key)
            continue
        out[(h.rig, h.service, h.pid)] = {**dataclasses.asdict(h), "counters": {
            name: int(value) for name, value in h.counters.items()}}
    return out
