"""Identities bound to their rig (``meshguard credentials init DIR --rigs rig1,rig2``): with
real routers and real sessions, each service identity of rig2 tried against rig1's keys.

Every denial is asserted on the receiver's side after a positive control (rig1's own identity
is heard on the same key), as in tests/test_access_control.py; and the planted bug (rig2's
rules widened to every rig) lets the same forgery through, so the denials are not vacuous.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from meshguard.common.transport import credentials, rig_policy
from meshguard.common.wire import keys
from tests.conftest import free_port
from tests.test_access_control import (
    POLICY,
    TIMEOUT_S,
    Bus,
    Heard,
    control_publisher,
    forged_reaches,
)

RIGS = ("rig1", "rig2")


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("rigs") / "creds"
    credentials.init(directory, rigs=RIGS)
    return directory


class RigBus(Bus):
    """Sessions of ``role@rig`` (or ``viewer``) identities on routers of one set."""

    def open(self, who: str, endpoint: str) -> zenoh.Session:
        role, _, rig = who.partition("@")
        conf = credentials.client_config_for(self.creds, role, endpoint, rig=rig or None,
                                             connect_timeout_ms=int(TIMEOUT_S * 1000))
        return self.stack.enter_context(zenoh.open(conf))

    def router(self, *, widen: str | None = None) -> str:  # type: ignore[override]
        """A router on the set (its ACL bound to the set's rigs); ``widen=rig``: the planted
        bug, that rig's bound rules widened to every rig again."""
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        conf = credentials.router_config_for(self.creds, config_file=POLICY, listen=[endpoint])
        if widen is not None:
            acl = json.loads(conf.get_json("access_control"))
            for rule in acl["rules"]:
                rule["key_exprs"] = [e.replace(f"meshguard/{widen}/", "meshguard/*/")
                                     for e in rule["key_exprs"]]
            conf.insert_json5("access_control", json.dumps(acl))
        self.stack.enter_context(zenoh.open(conf))
        return endpoint


@pytest.fixture
def bus(creds: Path) -> Iterator[RigBus]:
    with ExitStack() as stack:
        yield RigBus(creds, stack)


def heard_from(bus: RigBus, endpoint: str, key: str, *, forger: str, legit: str,
               receiver: str) -> bool:
    """Whether ``forger``'s put on ``key`` reaches ``receiver`` while ``legit``'s does, all on
    one router (tests/test_access_control.py's check)."""
    return forged_reaches(bus, key, forger=forger, legit=legit, receiver=receiver,
                          forger_at=endpoint, receiver_at=endpoint)


# (topic, its owner's role, a receiver of rig1)
OWNED = [
    ("sensor/accel", "sensor", "controller@rig1"),
    ("actuator/drive", "allocator", "sensor@rig1"),
    ("control/command", "controller", "allocator@rig1"),
    ("control/state", "allocator", "monitor@rig1"),
    ("control/state", "controller", "monitor@rig1"),
    ("monitor/alerts", "monitor", "viewer"),
]


@pytest.mark.parametrize(("topic", "role", "receiver"), OWNED)
def test_a_rig_identity_cannot_put_on_a_foreign_rig(bus: RigBus, topic: str, role: str,
                                                    receiver: str) -> None:
    endpoint = bus.router()
    assert not heard_from(bus, endpoint, keys.topic("rig1", topic), forger=f"{role}@rig2",
                          legit=f"{role}@rig1", receiver=receiver)


def test_the_check_sees_the_forgery_when_rig2_is_widened(bus: RigBus) -> None:
    endpoint = bus.router(widen="rig2")
    assert heard_from(bus, endpoint, keys.topic("rig1", "actuator/drive"),
                      forger="allocator@rig2", legit="allocator@rig1", receiver="sensor@rig1")


@pytest.mark.parametrize("role", ["allocator", "controller", "monitor"])
def test_a_rig_identity_cannot_hear_a_foreign_rigs_stream(bus: RigBus, role: str) -> None:
    """rig2's consumers may not subscribe to rig1's sensor stream; rig1's own one hears it."""
    endpoint = bus.router()
    key = keys.topic("rig1", "sensor/accel")
    publisher = control_publisher(bus.open("sensor@rig1", endpoint), key)
    own, foreign = Heard(), Heard()
    bus.open(f"{role}@rig1", endpoint).declare_subscriber(key, own)
    bus.open(f"{role}@rig2", endpoint).declare_subscriber(key, foreign)
    n = 0
    while not own.wait(lambda got: len(got) >= 3, timeout=0.1) and n < TIMEOUT_S * 10:
        publisher.put(b"block-%d" % n)
        n += 1
    assert len(own.payloads) >= 3, "rig1's own consumer heard nothing (positive control)"
    assert not foreign.payloads


def test_a_rig_identity_cannot_answer_for_a_foreign_rig(bus: RigBus) -> None:
    """A queryable of rig2's monitor on rig1's history is never asked; rig1's is."""
    endpoint = bus.router()
    selector = f"{keys.topic('rig1', keys.MONITOR_ALERT_HISTORY)}/**"
    for who in ("monitor@rig1", "monitor@rig2"):
        session = bus.open(who, endpoint)

        def answer(query: zenoh.Query, who: str = who) -> None:
            query.reply(f"{keys.topic('rig1', keys.MONITOR_ALERT_HISTORY)}/0", who.encode())
        session.declare_queryable(selector, answer)
    viewer = bus.open("viewer", endpoint)
    got: set[bytes] = set()
    for _ in range(int(TIMEOUT_S * 10)):  # until the queryable's declaration has propagated
        got = {r.ok.payload.to_bytes() for r in viewer.get(selector, timeout=0.5) if r.ok}
        if got:
            break
    assert got == {b"monitor@rig1"}


def test_a_per_rig_set_has_no_fleet_wide_service_identity(creds: Path) -> None:
    for role in rig_policy.RIG_BOUND_ROLES:
        assert not (creds / f"{role}.json").exists()
        for rig in RIGS:
            ident = credentials.load_identity(creds, role, rig)
            assert ident.user == f"{role}@{rig}"
    assert credentials.load_identity(creds, "viewer", "rig1").user == "viewer"  # fleet-wide
    assert credentials.rigs_of(creds) == list(RIGS)
    with pytest.raises(credentials.CredentialsError, match=r"sensor\.json is missing"):
        credentials.load_identity(creds, "sensor", "rig3")


def test_every_bound_rule_names_its_rig() -> None:
    conf = zenoh.Config.from_file(str(POLICY))
    acl = json.loads(conf.get_json("access_control"))
    bound = rig_policy.bind_to_rigs(acl, ["rig7"])
    rules = {r["id"]: r for r in bound["rules"]}
    for policy in bound["policies"]:
        if not policy["id"].endswith("@rig7"):
            continue
        for name in policy["rules"]:
            for expr in rules[name]["key_exprs"]:
                assert expr.startswith("meshguard/rig7/") or expr == "meshguard/**", (name, expr)
                if expr == "meshguard/**":  # shared: being told or asked, never putting
                    assert set(rules[name]["messages"]) <= {
                        "declare_subscriber", "query", "liveliness_token",
                        "declare_liveliness_subscriber", "liveliness_query"}, name
                    assert rules[name]["flows"] == ["egress"] or set(
                        rules[name]["messages"]) <= {"declare_liveliness_subscriber",
                                                     "liveliness_query"}, name
