"""Hostile payloads for the fuzz tests at the router boundary (tests/test_fuzz_boundary.py).

:func:`hostile` makes one payload for a topic that every consumer of that topic must reject in
its decoder (``messages.decode``: reasons ``malformed``, ``schema``, ``value``, ``rig``):
malformed or truncated bytes, a message of a type the topic does not carry, a wrong field type,
a missing or unknown field, an out-of-range or non-finite value, a huge ``seq``, a forged
``rig`` or ``epoch``, a broken array. Its choices come from a :class:`Chooser`, so the same
definitions serve two drivers: hypothesis (:func:`hostile_payloads`, for structure and
shrinking) and a seeded numpy generator (:class:`RngChooser`, for volume: 10⁵ payloads in about
a second).

Valid messages are never produced: on a key the fuzzing identity may publish, a valid message
is what the access control lets it send, and no check after the router could tell it from the
real publisher's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, TypeVar

import msgpack
import numpy as np
from hypothesis import strategies as st

from meshguard.common.wire import keys
from meshguard.common.wire.messages import (
    ActuatorDrive,
    AllocatorState,
    ControlCommand,
    ControllerState,
    Message,
    MessageError,
    Metrics,
    SampleBlock,
    decode_any,
)

T = TypeVar("T")
RIG = "rig1"

# what the consumers of each topic accept (the services' decode calls)
ACCEPTED: dict[str, tuple[type[Message], ...]] = {
    keys.SENSOR_ACCEL: (SampleBlock,),
    keys.CONTROL_COMMAND: (ControlCommand,),
    keys.CONTROL_STATE: (ControllerState, AllocatorState),
    keys.ACTUATOR_DRIVE: (ActuatorDrive,),
}


class Chooser(Protocol):
    """Where :func:`hostile` gets its choices from."""

    def choice(self, options: Sequence[T]) -> T: ...
    def integer(self, lo: int, hi: int) -> int: ...  # lo ≤ · ≤ hi
    def binary(self, max_size: int) -> bytes: ...


class RngChooser:
    """Choices from a seeded numpy generator."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def choice(self, options: Sequence[T]) -> T:
        return options[int(self.rng.integers(len(options)))]

    def integer(self, lo: int, hi: int) -> int:
        if hi - lo < 2**62:
            return lo + int(self.rng.integers(hi - lo + 1))
        return lo + int.from_bytes(self.rng.bytes(16)) % (hi - lo + 1)

    def binary(self, max_size: int) -> bytes:
        return self.rng.bytes(int(self.rng.integers(max_size + 1)))


class DrawChooser:
    """Choices drawn by hypothesis (inside ``@st.composite`` or from ``st.data()``)."""

    def __init__(self, draw: Callable[[st.SearchStrategy[Any]], Any]) -> None:
        self.draw = draw

    def choice(self, options: Sequence[T]) -> T:
        return self.draw(st.sampled_from(options))

    def integer(self, lo: int, hi: int) -> int:
        return self.draw(st.integers(lo, hi))

    def binary(self, max_size: int) -> bytes:
        return self.draw(st.binary(max_size=max_size))


# ---------------------------------------------------------------------------------------------
# Valid wire maps to start from.


_ENCODED: dict[tuple[type[Message], str], bytes] = {}


def _encoded(cls: type[Message], rig: str) -> bytes:
    """A valid ``cls`` message's bytes (made once)."""
    if (cls, rig) not in _ENCODED:
        _ENCODED[cls, rig] = _valid(cls, rig).encode()
    return _ENCODED[cls, rig]


def _valid(cls: type[Message], rig: str) -> Message:
    rng = np.random.default_rng(7)
    common: dict[str, Any] = {"rig": rig, "seq": 5}
    if cls is SampleBlock:
        return SampleBlock(**common, first_index=512, fs_hz=5120.0, samples_per_rev=512,
                           angle_rad=0.0, samples=rng.normal(0.0, 1.0, (3, 64)))
    if cls is ControlCommand:
        return ControlCommand(**common, apply_from_rev=3, orders=(16,), w_n=np.array([1.0]),
                              v_n=np.array([0.0]), mode="fixed")
    if cls is ControllerState:
        one = np.array([1.0])
        return ControllerState(**common, rev=3, mode="off", cost=0.5, orders=(16,),
                               error_amplitude=one, command_w=one, command_v=one,
                               path_re=one, path_im=one, late=0, rejected=0, gaps=0,
                               clipped=False, watchdog=False, diverged=False)
    if cls is AllocatorState:
        return AllocatorState(**common, rev=3, peak_force_n=1.0, max_residual=0.0,
                              clipped=False, watchdog=False, rejected=0, stale=0)
    if cls is ActuatorDrive:
        return ActuatorDrive(**common, rev=3, forces=np.zeros((3, 512)), command_seq=1)
    if cls is Metrics:
        return Metrics(**common, rev=3, values={"rms_m_per_s2": 1.0})
    raise TypeError(cls)


def _wire(cls: type[Message], rig: str) -> dict[str, Any]:
    obj: dict[str, Any] = msgpack.unpackb(_encoded(cls, rig))
    return obj


def _pack(obj: Any) -> bytes:
    packed: bytes = msgpack.packb(obj, use_bin_type=True)
    return packed


# per message type: scalar fields and values each out of range (→ value)
OUT_OF_RANGE: dict[type[Message], list[tuple[str, Any]]] = {
    SampleBlock: [("first_index", -1), ("first_index", 2**62), ("fs_hz", 0.0),
                  ("samples_per_rev", 8), ("angle_rad", 1e13)],
    ControlCommand: [("apply_from_rev", -1), ("apply_from_rev", 2**52), ("orders", [0]),
                     ("orders", [16, 16]), ("mode", "turbo")],
    ControllerState: [("rev", 2**62), ("cost", -1.0), ("late", -1), ("mode", "turbo")],
    AllocatorState: [("rev", -1), ("peak_force_n", 1e8), ("stale", -5)],
    ActuatorDrive: [("rev", 2**62), ("rev", -1), ("command_seq", -2)],
}
NON_FINITE_SCALARS: dict[type[Message], list[str]] = {
    SampleBlock: ["fs_hz", "angle_rad"], ControlCommand: [], ControllerState: ["cost"],
    AllocatorState: ["peak_force_n", "max_residual"], ActuatorDrive: [],
}
ARRAYS: dict[type[Message], list[str]] = {
    SampleBlock: ["samples"], ControlCommand: ["w_n", "v_n"],
    ControllerState: ["error_amplitude", "command_w"], AllocatorState: [],
    ActuatorDrive: ["forces"],
}
# arrays bounded at 10⁷ (samples, forces): 10⁸ in one element is out of range
HUGE_ARRAYS: dict[type[Message], list[str]] = {
    SampleBlock: ["samples"], ControlCommand: ["w_n", "v_n"],
    ControllerState: ["command_w", "command_v"], AllocatorState: [],
    ActuatorDrive: ["forces"],
}
BAD_EPOCHS: list[Any] = [0, -1, 2**63, 2**64 - 1, "e", 1.5, None, True]
HUGE_SEQS: list[Any] = [2**63, 2**64 - 1, -1, -(2**63)]
WRONG_TYPED: list[Any] = ["1", b"\x01", [[1]], {"a": 1}, None]  # none is any field's type
KINDS = ("malformed", "truncated", "trailing", "wrong_message", "renamed_type", "bad_version",
         "missing_field", "extra_field", "wrong_field_type", "out_of_range", "non_finite",
         "huge_array_value", "bad_array", "huge_seq", "forged_rig", "bad_rig", "forged_epoch")


def hostile(topic: str, pick: Chooser, rig: str = RIG) -> tuple[str, bytes]:
    """One payload for ``meshguard/<rig>/<topic>`` that every consumer of ``topic`` rejects
    in its decoder, and its kind (:data:`KINDS`)."""
    cls = pick.choice(ACCEPTED[topic])
    obj = _wire(cls, rig)
    kind = pick.choice(KINDS)
    if kind == "malformed":  # a top level that is not a map (fixint, array, str, reserved)
        return kind, bytes([pick.choice([0x00, 0x7F, 0x93, 0xA3, 0xC1, 0xFF])]) + pick.binary(64)
    if kind == "truncated":
        data = _pack(obj)
        return kind, data[:pick.integer(0, len(data) - 1)]
    if kind == "trailing":
        return kind, _pack(obj) + pick.choice([b"\x00", b"\xc0", b"\x81\xa1a\x01"])
    if kind == "wrong_message":
        other = [c for c in (SampleBlock, ControlCommand, ActuatorDrive, Metrics)
                 if c not in ACCEPTED[topic]]
        return kind, _encoded(pick.choice(other), rig)
    name, value = _mutation(kind, cls, obj, pick, rig)
    if value is _DROP:
        del obj[name]
    else:
        obj[name] = value
    return kind, _pack(obj)


_DROP = object()


def _mutation(kind: str, cls: type[Message], obj: dict[str, Any], pick: Chooser, rig: str
              ) -> tuple[str, Any]:
    """(field, new value or _DROP) for the field-level kinds."""
    fields = [k for k in obj if k not in ("type", "v")]
    if kind == "renamed_type":
        return "type", pick.choice(["", "sample_blocks", "alert", "health", "x" * 300])
    if kind == "bad_version":
        return "v", pick.choice([0, 1, 3, "2", 2.0, True, None])
    if kind == "missing_field":  # one the wire requires: no default (t_ns and epoch too)
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        return pick.choice(required), _DROP
    if kind == "extra_field":
        return pick.choice(["extra", "V", "samples2", "ack"]), pick.integer(-5, 5)
    if kind == "wrong_field_type":
        return pick.choice(fields), pick.choice(WRONG_TYPED)
    if kind == "out_of_range":
        return pick.choice(OUT_OF_RANGE[cls])
    if kind == "non_finite":
        value = pick.choice([math.nan, math.inf, -math.inf])
        scalars, arrays = NON_FINITE_SCALARS[cls], ARRAYS[cls]
        if scalars and (not arrays or pick.integer(0, 1)):
            return pick.choice(scalars), value
        return _array_element(obj, pick.choice(arrays), pick, value)
    if kind == "huge_array_value" and HUGE_ARRAYS[cls]:
        return _array_element(obj, pick.choice(HUGE_ARRAYS[cls]), pick,
                              pick.choice([1e8, -1e8, 1e300]))
    if kind in ("bad_array", "huge_array_value") and ARRAYS[cls]:
        name = pick.choice(ARRAYS[cls])
        arr = dict(obj[name])
        part = pick.choice(["dtype", "shape", "data"])
        arr[part] = {"dtype": pick.choice(["<f2", ">f8", "<i8", ""]),
                     "shape": pick.choice([[], [-1], [2**40, 2**40], [1, 1, 1, 1, 1]]),
                     "data": arr["data"][:pick.integer(0, len(arr["data"]) - 1)]}[part]
        return name, arr
    if kind == "huge_seq":
        return "seq", pick.choice(HUGE_SEQS)
    if kind == "forged_rig":  # a valid rig id, not the key's
        return "rig", pick.choice(["evil", "rig2", "rig10", rig + "x"])
    if kind == "bad_rig":
        return "rig", pick.choice(["", "*", "Rig1", "rig/1", "x" * 33])
    return "epoch", pick.choice(BAD_EPOCHS)  # forged_epoch (and kinds without arrays)


def _array_element(obj: dict[str, Any], name: str, pick: Chooser, value: float
                   ) -> tuple[str, Any]:
    arr = obj[name]
    a = np.frombuffer(arr["data"], dtype=arr["dtype"]).copy()
    a[pick.integer(0, a.size - 1)] = value
    return name, {**arr, "data": a.tobytes()}


def rejected_by_consumers(topic: str, payload: bytes, rig: str = RIG) -> bool:
    """Whether the decoder every consumer of ``topic`` runs rejects ``payload`` (as
    ``Inbox.decode``/``decode_one_of`` would: on the key, one of the accepted types)."""
    try:
        msg = decode_any(payload, key=keys.topic(rig, topic))
    except MessageError:
        return True
    return not isinstance(msg, ACCEPTED[topic])


@st.composite
def hostile_payloads(draw: Callable[[st.SearchStrategy[Any]], Any], topic: str
                     ) -> tuple[str, bytes]:
    """Hypothesis strategy: (kind, payload) of :func:`hostile` for ``topic``."""
    return hostile(topic, DrawChooser(draw))


def seeded(topic: str, n: int, seed: int) -> Iterator[bytes]:
    """``n`` payloads of :func:`hostile` for ``topic`` from a seeded generator, made as they
    are taken (10⁵ drives would be 1.2 GB at once)."""
    pick = RngChooser(seed)
    return (hostile(topic, pick)[1] for _ in range(n))
