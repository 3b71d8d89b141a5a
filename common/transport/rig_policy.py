"""Identities bound to rigs: the router's access-control policy rewritten so that a rig's own
service identity may touch only that rig's keys.

``deploy/router.json5`` writes every rule for any rig (``meshguard/*/sensor/**``) and grants it
to a role's one username (``sensor``). A credential set made for named rigs
(``meshguard credentials init DIR --rigs rig1,rig2``) has instead one username per role and
rig, ``<role>@<rig>`` (``sensor@rig1``). :func:`bind_to_rigs` gives each of them a copy of its
role's policy whose rules name its rig in place of the ``*``: ``sensor@rig1`` may put
``meshguard/rig1/sensor/**`` and nothing of rig2. Rules that name no rig (``meshguard/**``:
being told of subscribers and queryables, being asked, seeing who is up) stay shared: they
let a client be told of others, never put, answer or subscribe to another rig's data.

Pure: JSON-like dictionaries in, a new one out (zenoh's ``access_control`` section).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

RIG_BOUND_ROLES = ("sensor", "allocator", "controller", "monitor")
"""The roles whose identities a per-rig credential set binds to one rig."""
ANY_RIG = "meshguard/*/"


def username(role: str, rig: str) -> str:
    """The zenoh username of ``role``'s identity for ``rig``: ``sensor@rig1``."""
    return f"{role}@{rig}"


def bind_to_rigs(acl: dict[str, Any], rigs: Sequence[str],
                 roles: Sequence[str] = RIG_BOUND_ROLES) -> dict[str, Any]:
    """``acl`` (zenoh's ``access_control`` section) with, for every rig and role, a subject
    ``<role>@<rig>`` and a copy of the role's policies whose any-rig rules name the rig.

    >>> acl = {"rules": [{"id": "put", "key_exprs": ["meshguard/*/sensor/**"]},
    ...                  {"id": "told", "key_exprs": ["meshguard/**"]}],
    ...        "subjects": [{"id": "sensor", "usernames": ["sensor"]}],
    ...        "policies": [{"id": "node", "subjects": ["sensor"], "rules": ["put", "told"]}]}
    >>> bound = bind_to_rigs(acl, ["rig1"], roles=["sensor"])
    >>> [r["key_exprs"] for r in bound["rules"]]
    [['meshguard/*/sensor/**'], ['meshguard/**'], ['meshguard/rig1/sensor/**']]
    >>> bound["policies"][-1]
    {'id': 'node@rig1', 'subjects': ['sensor@rig1'], 'rules': ['put@rig1', 'told']}
    """
    out = copy.deepcopy(acl)
    rules = {rule["id"]: rule for rule in acl.get("rules", [])}
    for rig in rigs:
        for role in roles:
            subject = username(role, rig)
            out.setdefault("subjects", []).append({"id": subject, "usernames": [subject]})
            for policy in acl.get("policies", []):
                if role not in policy.get("subjects", []):
                    continue
                names = []
                for name in policy.get("rules", []):
                    rule = rules[name]
                    exprs = rule.get("key_exprs", [])
                    if any(e.startswith(ANY_RIG) for e in exprs):
                        bound_name = f"{name}@{rig}"
                        if all(r["id"] != bound_name for r in out["rules"]):
                            out["rules"].append({**rule, "id": bound_name, "key_exprs": [
                                e.replace(ANY_RIG, f"meshguard/{rig}/", 1) for e in exprs]})
                        names.append(bound_name)
                    else:
                        names.append(name)
                out["policies"].append({"id": f"{policy['id']}@{rig}", "subjects": [subject],
                                        "rules": names})
    return out
