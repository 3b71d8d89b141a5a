"""The router's authentication and access control (deploy/router.json5), with real routers and
real client sessions: who may connect, who may put what, who may answer and declare what,
through one router and through a mesh of two.

A denied put is dropped silently (ZENOH_NOTES.md), so every denial is asserted on the
receiver's side, after a positive control: the legitimate identity's put on the same key
reaches the same subscriber, and the forger's link has been flushed through the router.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from meshguard.common.transport import credentials
from meshguard.common.transport.credentials import CredentialsError
from meshguard.common.transport.zenoh_config import client_config
from meshguard.common.wire import keys
from tests.conftest import ROOT, Spawn, free_port

POLICY = ROOT / "deploy" / "router.json5"
RIG = "rig1"
TIMEOUT_S = 10.0
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="openssl is not installed (the mesh links are tls/)")


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("acl") / "creds"
    credentials.init(directory, tls=shutil.which("openssl") is not None)
    return directory


class Heard:
    """A subscriber's callback that records payloads and lets a test wait for one."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.payloads.append(sample.payload.to_bytes())
            self._cond.notify_all()

    def wait(self, predicate: Callable[[list[bytes]], bool], timeout: float = TIMEOUT_S
             ) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.payloads), timeout)


class Bus:
    """Client sessions of named identities on routers of one credential set; closes them."""

    def __init__(self, creds: Path, stack: ExitStack) -> None:
        self.creds = creds
        self.stack = stack

    def open(self, identity: str, endpoint: str) -> zenoh.Session:
        conf = credentials.client_config_for(self.creds, identity, endpoint,
                                             connect_timeout_ms=int(TIMEOUT_S * 1000))
        return self.stack.enter_context(zenoh.open(conf))

    def router(self, listen: list[str], connect: tuple[str, ...] = (), *,
               policy: str = "shipped") -> None:
        """A router with the shipped policy; ``policy="told"``: every client is also told of
        every subscriber (so a forger's client really sends and only the router's ingress
        rule stops it, as with a client that ignores zenoh's write-side filtering);
        ``policy="off"``: the planted bug, access control off."""
        conf = credentials.router_config_for(self.creds, config_file=POLICY, listen=listen,
                                             connect=connect)
        if policy == "off":
            conf.insert_json5("access_control/enabled", "false")
        elif policy == "told":
            acl = json.loads(conf.get_json("access_control"))
            acl["rules"].append({"id": "told", "permission": "allow", "flows": ["egress"],
                                 "messages": ["declare_subscriber"],
                                 "key_exprs": ["meshguard/**"]})
            for entry in acl["policies"]:
                entry["rules"].append("told")
            conf.insert_json5("access_control", json.dumps(acl))
        self.stack.enter_context(zenoh.open(conf))


@pytest.fixture
def bus(creds: Path) -> Iterator[Bus]:
    with ExitStack() as stack:
        yield Bus(creds, stack)


@pytest.fixture
def endpoint(bus: Bus) -> str:
    """One router with the shipped policy; its endpoint."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus.router([ep])
    return ep


@pytest.fixture(params=["shipped", "told"])
def either_endpoint(bus: Bus, request: pytest.FixtureRequest) -> str:
    """A router with the shipped policy, or with every client told of every subscriber."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus.router([ep], policy=request.param)
    return ep


def control_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher declared as the services declare theirs (common/transport/bus.py, control
    QoS)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     priority=zenoh.Priority.REAL_TIME, express=True,
                                     reliability=zenoh.Reliability.RELIABLE)


def flush(session: zenoh.Session) -> None:
    """A round trip through the router on ``session``'s link: once it returns, the router has
    handled (routed or denied) everything ``session`` sent before."""
    list(session.liveliness().get(keys.alive(RIG), timeout=TIMEOUT_S))


def put_until_heard(publisher: zenoh.Publisher, heard: Heard, tag: bytes) -> None:
    """Put numbered ``tag`` payloads until ``heard`` has one (the subscription has reached the
    publisher); fail after the timeout."""
    deadline = time.monotonic() + TIMEOUT_S
    n = 0
    while time.monotonic() < deadline:
        publisher.put(tag + b"-%d" % n)
        n += 1
        if heard.wait(lambda got: any(p.startswith(tag) for p in got), timeout=0.1):
            return
    raise AssertionError(f"the legitimate put on {publisher.key_expr} never arrived "
                         f"(positive control)")


def forged_reaches(bus: Bus, key: str, *, forger: str, legit: str, receiver: str,
                   forger_at: str, receiver_at: str) -> bool:
    """Whether ``forger``'s put on ``key`` reaches a ``receiver`` subscriber, while ``legit``'s
    put on it does (asserted): ``forger`` and ``legit`` connect at ``forger_at``, the receiver
    at ``receiver_at``. As in a real start-up, the publisher and the forger are up before the
    subscriber."""
    publisher = control_publisher(bus.open(legit, forger_at), key)
    forging = bus.open(forger, forger_at)
    heard = Heard()
    subscriber = bus.open(receiver, receiver_at).declare_subscriber(key, heard)
    put_until_heard(publisher, heard, b"legit-before")
    forging.put(key, b"forged")
    flush(forging)
    publisher.put(b"legit-after")
    assert heard.wait(lambda got: b"legit-after" in got), f"legit put on {key} lost"
    subscriber.undeclare()
    return b"forged" in heard.payloads


# (key, forger, legitimate publisher, legitimate receiver)
FORGERIES = [
    ("actuator/drive", "viewer", "allocator", "sensor"),
    ("control/command", "viewer", "controller", "allocator"),
    ("control/state", "viewer", "controller", "monitor"),
    ("control/state", "viewer", "allocator", "controller"),
    ("sensor/accel", "viewer", "sensor", "controller"),
    ("monitor/alerts", "viewer", "monitor", "viewer"),
    ("actuator/drive", "controller", "allocator", "sensor"),
    ("control/command", "allocator", "controller", "allocator"),
    ("monitor/alerts", "sensor", "monitor", "viewer"),
    ("actuator/drive", "monitor", "allocator", "sensor"),
    ("sensor/accel", "allocator", "sensor", "monitor"),
]


@pytest.mark.parametrize(("topic", "forger", "legit", "receiver"), FORGERIES)
def test_a_forbidden_put_never_reaches_the_receiver(bus: Bus, either_endpoint: str,
                                                    topic: str, forger: str, legit: str,
                                                    receiver: str) -> None:
    assert not forged_reaches(bus, keys.topic(RIG, topic), forger=forger, legit=legit,
                              receiver=receiver, forger_at=either_endpoint,
                              receiver_at=either_endpoint)


def test_the_check_sees_a_forgery_when_access_control_is_off(bus: Bus) -> None:
    """The planted bug: the same router with access control off lets the forgery through, so
    the denial tests above cannot pass vacuously."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus.router([ep], policy="off")
    assert forged_reaches(bus, keys.topic(RIG, "actuator/drive"), forger="viewer",
                          legit="allocator", receiver="sensor", forger_at=ep, receiver_at=ep)


def test_the_viewer_hears_everything(bus: Bus, endpoint: str) -> None:
    owners = {"actuator/drive": "allocator", "control/command": "controller",
              "control/state": "controller", "sensor/accel": "sensor",
              "sensor/info": "sensor", "monitor/alerts": "monitor", "monitor/tfd": "monitor"}
    publishers = {topic: control_publisher(bus.open(identity, endpoint), keys.topic(RIG, topic))
                  for topic, identity in owners.items()}
    heard = Heard()
    bus.open("viewer", endpoint).declare_subscriber("meshguard/**", heard)
    for topic, publisher in publishers.items():
        put_until_heard(publisher, heard, topic.encode())


def test_no_session_without_valid_credentials(creds: Path, endpoint: str, tmp_path: Path
                                              ) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(endpoint, connect_timeout_ms=2000))
    wrong = tmp_path / "wrong"
    wrong.mkdir(mode=0o700)
    viewer = json.loads((creds / "viewer.json").read_text())
    for name, entry in (("viewer", {**viewer, "password": viewer["password"] + "x"}),
                        ("allocator", {**viewer, "user": "intruder"})):
        (wrong / f"{name}.json").write_text(json.dumps(entry))
        (wrong / f"{name}.json").chmod(0o600)
        conf = credentials.client_config_for(wrong, name, endpoint, connect_timeout_ms=2000)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(conf)


def live_keys(session: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(keys.alive(RIG), timeout=2.0)
            if r.ok is not None}


def test_each_service_declares_only_its_own_liveliness_token(bus: Bus, endpoint: str) -> None:
    forged = {"viewer": keys.alive(RIG, "allocator", 1),
              "controller": keys.alive(RIG, "monitor", 2),
              "sensor": keys.alive(RIG, "controller", 3),
              "allocator": keys.alive(RIG, "plant", 4)}
    tokens = []  # a token lives as long as its handle
    for identity, key in forged.items():
        session = bus.open(identity, endpoint)
        tokens.append(session.liveliness().declare_token(key))
        flush(session)
    services = {"plant": "sensor", "daq": "sensor", "allocator": "allocator",
                "controller": "controller", "monitor": "monitor", "dashboard": "viewer",
                "exporter": "viewer"}
    legit = set()
    for pid, (service, identity) in enumerate(services.items(), start=100):
        tokens.append(bus.open(identity, endpoint).liveliness().declare_token(
            keys.alive(RIG, service, pid)))
        legit.add(keys.alive(RIG, service, pid))
    viewer = bus.open("viewer", endpoint)
    deadline = time.monotonic() + TIMEOUT_S
    while not legit <= (seen := live_keys(viewer)) and time.monotonic() < deadline:
        pass
    assert seen == legit


def answers(session: zenoh.Session, selector: str) -> list[bytes]:
    """Every reply (no consolidation: the forged and the legitimate one share a key)."""
    return sorted(r.ok.payload.to_bytes() for r in session.get(
        selector, timeout=2.0, consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None)


@pytest.mark.parametrize(("topic", "owner", "intruder"), [
    ("monitor/alerts/history", "monitor", "viewer"),
    ("monitor/alerts/history", "monitor", "controller"),
    ("health/allocator", "allocator", "controller"),
    ("health/monitor", "monitor", "viewer"),
    ("health/dashboard", "viewer", "sensor"),
    ("sensor/info", "sensor", "allocator"),
])
def test_only_the_owner_answers_a_query(bus: Bus, endpoint: str, topic: str, owner: str,
                                        intruder: str) -> None:
    key = keys.topic(RIG, topic)

    def replier(payload: bytes) -> Callable[[zenoh.Query], None]:
        def reply(query: zenoh.Query) -> None:
            with query:
                query.reply(key, payload)
        return reply

    forging = bus.open(intruder, endpoint)
    queryables = [forging.declare_queryable(key, replier(b"forged"))]
    flush(forging)
    queryables.append(bus.open(owner, endpoint).declare_queryable(key, replier(b"legit")))
    viewer = bus.open("viewer", endpoint)
    deadline = time.monotonic() + TIMEOUT_S
    while b"legit" not in (got := answers(viewer, keys.topic("*", topic))) \
            and time.monotonic() < deadline:
        pass
    assert got == [b"legit"]


@needs_openssl
@pytest.mark.parametrize(("topic", "forger", "legit", "receiver"), [
    ("actuator/drive", "viewer", "allocator", "sensor"),
    ("control/command", "viewer", "controller", "allocator"),
    ("actuator/drive", "controller", "allocator", "sensor"),
    ("monitor/alerts", "sensor", "monitor", "viewer"),
])
@pytest.mark.parametrize("policy", ["shipped", "told"])
def test_a_forbidden_put_is_denied_through_a_mesh(bus: Bus, topic: str, forger: str,
                                                  legit: str, receiver: str, policy: str
                                                  ) -> None:
    """Two routers linked over mutual TLS (each recognises the other by its certificate), ACL
    on both: the publisher on one, the subscriber on the other."""
    near, far, link = (f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}",
                       f"tls/localhost:{free_port()}")
    bus.router([near, link], policy=policy)
    bus.router([far], connect=(link,), policy=policy)
    assert not forged_reaches(bus, keys.topic(RIG, topic), forger=forger, legit=legit,
                              receiver=receiver, forger_at=near, receiver_at=far)
    # and the other way round: the link carries the legitimate traffic in both directions
    assert not forged_reaches(bus, keys.topic(RIG, topic), forger=forger, legit=legit,
                              receiver=receiver, forger_at=far, receiver_at=near)


@needs_openssl
def test_a_mesh_link_without_the_router_certificate_is_refused(bus: Bus, creds: Path,
                                                               tmp_path: Path) -> None:
    """A router that dials with another identity's certificate is no mesh peer: its traffic
    is denied (the mesh subject is the certificate's common name ``router``)."""
    near, far, link = (f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}",
                       f"tls/localhost:{free_port()}")
    bus.router([near, link])
    impostor = tmp_path / "impostor"
    shutil.copytree(creds, impostor)
    for suffix in ("cert", "key"):  # the viewer's certificate in the router's place
        shutil.copy(impostor / f"viewer-{suffix}.pem", impostor / f"router-{suffix}.pem")
    Bus(impostor, bus.stack).router([far], connect=(link,))
    publisher = control_publisher(bus.open("allocator", near), keys.topic(RIG, "actuator/drive"))
    heard = Heard()
    bus.open("sensor", far).declare_subscriber(keys.topic(RIG, "actuator/drive"), heard)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not heard.payloads:
        publisher.put(b"legit")
        heard.wait(bool, timeout=0.1)
    assert heard.payloads == []


def test_missing_malformed_or_exposed_files_are_named(creds: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CredentialsError, match=str(empty / "viewer.json") + " is missing"):
        credentials.client_config_for(empty, "echo", "tcp/127.0.0.1:7447")
    with pytest.raises(CredentialsError, match=str(empty / "router-users.txt")):
        credentials.router_config_for(empty, config_file=POLICY)
    bad = empty / "sensor.json"
    bad.write_text("{not json")
    bad.chmod(0o600)
    with pytest.raises(CredentialsError, match="not a credentials file"):
        credentials.client_config_for(empty, "plant", "tcp/127.0.0.1:7447")
    bad.write_text(json.dumps({"user": "sensor", "password": "a:b"}))
    with pytest.raises(CredentialsError, match="'password'"):
        credentials.client_config_for(empty, "plant", "tcp/127.0.0.1:7447")
    bad.chmod(0o644)
    with pytest.raises(CredentialsError, match="readable by others"):
        credentials.client_config_for(empty, "plant", "tcp/127.0.0.1:7447")
    with pytest.raises(CredentialsError, match="no identity for 'gremlin'"):
        credentials.client_config_for(creds, "gremlin", "tcp/127.0.0.1:7447")


def test_init_makes_private_fresh_sets(tmp_path: Path) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    made = credentials.init(first)
    credentials.init(second)
    assert first.stat().st_mode & 0o777 == 0o700
    assert all(p.stat().st_mode & 0o777 == 0o600 for p in made)
    assert {p.name for p in made} == {*(f"{i}.json" for i in credentials.IDENTITIES),
                                      credentials.USERS_FILE}
    one, other = (credentials.load_identity(d, "allocator") for d in (first, second))
    assert one.user == "allocator" and one.password != other.password
    users = (first / credentials.USERS_FILE).read_text().splitlines()
    assert f"allocator:{one.password}" in users and len(users) == len(credentials.IDENTITIES)
    with pytest.raises(CredentialsError, match="already there"):
        credentials.init(first)


def test_a_run_set_replaces_only_a_run_set(tmp_path: Path) -> None:
    run = tmp_path / "run"
    credentials.init_for_run(run)
    first = credentials.load_identity(run, "allocator").password
    credentials.init_for_run(run)  # the next run: a fresh set
    assert credentials.load_identity(run, "allocator").password != first
    deployed = tmp_path / "deployed"
    credentials.init(deployed)
    kept = (deployed / "allocator.json").read_text()
    with pytest.raises(CredentialsError, match="did not make"):
        credentials.init_for_run(deployed)
    assert (deployed / "allocator.json").read_text() == kept


def meshguard(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "meshguard.services.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_cli_says_which_file_it_wanted(tmp_path: Path) -> None:
    result = meshguard("router", "--credentials", str(tmp_path), "--listen",
                       f"tcp/127.0.0.1:{free_port()}")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"meshguard router: error: no credentials: {tmp_path / 'router-users.txt'} is missing "
        f"(make a set with `meshguard credentials init DIR`)"]
    for bad in (["--listen", "garbage"], ["--connect", "tcp/127.0.0.1:7448"]):
        result = meshguard("router", "--credentials", str(tmp_path), *bad)
        assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1


def test_cli_router_enforces_the_policy(spawn: Spawn, tmp_path: Path) -> None:
    """``meshguard credentials init`` then ``meshguard router --credentials``, as processes."""
    creds = tmp_path / "creds"
    made = meshguard("credentials", "init", str(creds))
    assert made.returncode == 0, made.stderr
    ep = f"tcp/127.0.0.1:{free_port()}"
    spawn("router", "--credentials", str(creds), "--listen", ep)
    with ExitStack() as stack:
        assert not forged_reaches(Bus(creds, stack), keys.topic(RIG, "actuator/drive"),
                                  forger="viewer", legit="allocator", receiver="sensor",
                                  forger_at=ep, receiver_at=ep)
