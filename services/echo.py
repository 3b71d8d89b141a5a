"""``meshguard echo``: print every message on a MeshGuard key as one JSON line."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from meshguard.common.transport.bus import Inbox
from meshguard.common.transport.connect import WAIT_S
from meshguard.common.transport.credentials import open_session_as
from meshguard.common.wire import keys
from meshguard.common.wire.messages import Message, MessageError, decode_any

log = logging.getLogger("meshguard.echo")
SMALL_ARRAY = 64  # arrays up to this size (per-order data, say) are printed in full


def to_json(msg: Message, *, full: bool = False) -> dict[str, Any]:
    """A message as a JSON-able dict; arrays above ``SMALL_ARRAY`` values become a summary
    unless ``full``."""
    out: dict[str, Any] = {"type": msg.TYPE}
    for f in dataclasses.fields(msg):
        value = getattr(msg, f.name)
        if isinstance(value, np.ndarray):
            if full or value.size <= SMALL_ARRAY:
                value = value.tolist()
            else:
                value = {"shape": list(value.shape),
                         "min": float(value.min()) if value.size else None,
                         "max": float(value.max()) if value.size else None,
                         "rms": float(np.sqrt(np.mean(value**2))) if value.size else None}
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def key_for(key: str, rig: str) -> str:
    """``sensor/accel`` → ``meshguard/<rig>/sensor/accel``; full ``meshguard/...`` keys pass."""
    if key.startswith(keys.ROOT + "/"):
        return key
    return f"{keys.ROOT}/{keys.check_rig(rig)}/{key.strip('/')}"


def run(endpoint: str, key: str, rig: str, *, count: int | None, timeout: float | None,
        full: bool, stop: threading.Event, credentials: Path, out: TextIO = sys.stdout) -> int:
    """Print messages until ``count`` arrived, ``timeout`` s passed, or ``stop``, as the
    viewer identity of the credential directory ``credentials``.

    Exit code 0, or 1 when the timeout ends it before ``count`` messages. Waits for the router
    up to ``timeout`` s (else ``WAIT_S``):
    :class:`~meshguard.common.transport.connect.RouterUnavailable`.
    """
    selector = key_for(key, rig)
    inbox = Inbox("echo")
    printed = 0
    deadline = None if timeout is None else time.monotonic() + timeout
    with open_session_as("echo", endpoint, credentials, stop=stop, log=log,
                         timeout_s=WAIT_S if timeout is None else timeout) as session:
        sub = session.declare_subscriber(selector, inbox.callback)
        try:
            while not stop.is_set() and (count is None or printed < count):
                if deadline is not None and time.monotonic() >= deadline:
                    print(f"echo: timeout after {timeout:g} s with {printed} message(s) on "
                          f"{selector}", file=sys.stderr)
                    return 1
                item = inbox.get(timeout=0.05)
                if item is None:
                    continue
                line: dict[str, Any]
                if item.deleted:
                    line = {"key": item.key, "deleted": True}
                else:
                    try:
                        msg = decode_any(item.payload, key=item.key)
                        line = {"key": item.key, **to_json(msg, full=full)}
                    except MessageError as exc:
                        line = {"key": item.key, "error": exc.reason, "detail": str(exc)}
                out.write(json.dumps(line) + "\n")
                out.flush()
                printed += 1
        finally:
            sub.undeclare()
    return 0
