"""Whose alert history a query got: replies grouped by rig and answerer, merged from one only.

A history query (``meshguard/<rig>/monitor/alerts/history/**``) reaches every queryable that
matches it, and the router admits any session with the monitor's credentials: a second
monitor, or a forger holding them, answers too. (Measured: an extra queryable's 200 forged
alerts came out of ``meshguard alerts --history`` mixed with the real monitor's 5.) Every reply
names the session that sent it (zenoh's replier id, asked with no consolidation so that no
answerer's reply hides another's on the same key); :func:`judge` keeps a rig's replies only
when one answerer sent them all, and names the conflict otherwise: neither side's replies are
shown as the rig's history, since the reader cannot tell which one is the monitor.

Each query is judged on its own: a restarted monitor is a new session, and its replies to a
later query are its own.

>>> from typing import NamedTuple
>>> class R(NamedTuple):
...     key: str
...     replier: str
>>> h = "meshguard/{}/monitor/alerts/history/{}"
>>> judged = judge([R(h.format("rig1", 0), "aa"), R(h.format("rig2", 0), "cc"),
...                 R(h.format("rig1", 1), "bb"), R(h.format("rig1", 0), "aa")])
>>> sorted(judged.replies), [r.replier for r in judged.kept()]
(['rig2'], ['cc'])
>>> print(judged.conflicts[0].describe({"aa": "monitor pid 7"}))
rig rig1: the alert history came from 2 answerers, not merged: aa (monitor pid 7, 2 replies), \
bb (1 reply); only one monitor may answer (a second monitor, or a session with the monitor's \
credentials?)
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from meshguard.common.wire import keys


class Answer(Protocol):
    """What :func:`judge` reads of a reply: the key it came on and who sent it."""

    @property
    def key(self) -> str: ...
    @property
    def replier(self) -> str: ...


A = TypeVar("A", bound=Answer)


@dataclass(frozen=True)
class Conflict:
    """A rig's history answered by more than one session: ``answerers`` are (replier id,
    number of replies), most replies first."""

    rig: str
    answerers: tuple[tuple[str, int], ...]

    def describe(self, names: Mapping[str, str] | None = None) -> str:
        """One line naming every answerer (``names``: what is known of a replier id, e.g.
        ``"monitor pid 4242"``)."""
        names = names or {}
        parts = []
        for replier, count in self.answerers:
            said = [names[replier]] if replier in names else []
            said.append(f"{count} repl{'y' if count == 1 else 'ies'}")
            parts.append(f"{replier or 'an unnamed session'} ({', '.join(said)})")
        return (f"rig {self.rig}: the alert history came from {len(self.answerers)} answerers, "
                f"not merged: {', '.join(parts)}; only one monitor may answer (a second "
                f"monitor, or a session with the monitor's credentials?)")


@dataclass(frozen=True)
class Judged(Generic[A]):
    """The replies of each rig one answerer sent (in their order), and the conflicts."""

    replies: dict[str, list[A]]
    conflicts: tuple[Conflict, ...]

    def kept(self) -> list[A]:
        """Every reply kept, rig by rig."""
        return [reply for replies in self.replies.values() for reply in replies]


def judge(replies: Iterable[A]) -> Judged[A]:
    """Group ``replies`` (the successful ones of one query) by the rig of their key and by
    replier: a rig with one replier keeps its replies, a rig with several is a
    :class:`Conflict` and keeps none."""
    by_rig: dict[str, dict[str, list[A]]] = {}
    for reply in replies:
        by_rig.setdefault(_rig(reply.key), {}).setdefault(reply.replier, []).append(reply)
    kept: dict[str, list[A]] = {}
    conflicts = []
    for rig, by_replier in by_rig.items():
        if len(by_replier) == 1:
            (kept[rig],) = by_replier.values()
        else:
            counts = sorted(((r, len(v)) for r, v in by_replier.items()),
                            key=lambda rc: (-rc[1], rc[0]))
            conflicts.append(Conflict(rig, tuple(counts)))
    return Judged(kept, tuple(sorted(conflicts, key=lambda c: c.rig)))


def _rig(key: str) -> str:
    """The rig of a reply's key ("" for a key that is not MeshGuard's: its message's own
    check rejects it)."""
    try:
        return keys.parse(key)[0]
    except ValueError:
        return ""
