"""Tests of meshguard.common.wire.messages (round trips, the wire encoding, validation, fuzzed
decoding) and of the receive-side checks in meshguard.common.transport.bus (:class:`SeqTracker`,
:meth:`Inbox.decode`).

The decoder's contract (messages.py docstring, ARCHITECTURE.md): ``decode(data, cls)`` returns a
valid ``cls`` or raises a :class:`MessageError` — :class:`MalformedMessage` for bytes that are not
one msgpack map, :class:`SchemaMismatch` for a wrong ``type``/``v``, a missing or unknown field or
a field of the wrong msgpack type, :class:`InvalidValue` for non-finite numbers, wrong array
shape/dtype/length and out-of-range values — and never anything else, whatever the bytes.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import re
import struct
import subprocess
import sys
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from meshguard.common.transport.bus import Inbox, Received, SampleInbox, SeqTracker
from meshguard.common.wire import messages as m
from meshguard.common.wire.messages import (
    MESSAGE_TYPES,
    ActuatorDrive,
    Alert,
    AllocatorState,
    ControlCommand,
    ControllerState,
    Health,
    InvalidValue,
    MalformedMessage,
    Message,
    MessageError,
    Metrics,
    SampleBlock,
    SchemaMismatch,
    SensorInfo,
    TfdFrame,
    WrongRig,
)
from meshguard.common.wire.stream_clock import StreamClock

RIG = "rig-1"
T_NS = 1_700_000_000_000_000_000
EPOCH = 0x0123456789ABCDEF
STREAM = 0x7EDCBA9876543210  # the sensor stream a control message's revolutions count in
WIRE_FORMAT_DOC = Path(__file__).resolve().parents[1] / "docs" / "wire-format.md"
FAST = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
# the fuzz tests: the same examples every run and no example database, so that a red run is
# a bug in the decoder, reproducible by running the test again, never a random draw
FUZZ = settings(FAST, derandomize=True, database=None)
SNAN_F4 = b"\x01\x00\x80\x7f"  # a float32 signalling NaN: numpy warns when it casts it


# ---------------------------------------------------------------------------------------------
# One valid instance of every message type.


def _rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def _sample_block() -> SampleBlock:
    return SampleBlock(rig=RIG, seq=7, t_ns=T_NS, first_index=1024, fs_hz=5120.0,
                       samples_per_rev=512, angle_rad=4 * math.pi,
                       samples=_rng().normal(0.0, 3.0, (3, 64)))


def _sensor_info() -> SensorInfo:
    return SensorInfo(rig=RIG, seq=0, t_ns=T_NS, source="plant", fs_hz=5120.0,
                      samples_per_rev=512, block_samples=64, sensor_radius_m=0.1,
                      actuator_radius_m=0.1, pitch_radius_m=0.15, pressure_angle_deg=20.0,
                      gravity_m_per_s2=9.81, teeth=16, speed_rpm=600.0, next_index=4096,
                      channel_names=("gear0", "gear1", "gear2", "case-top"),
                      channel_mountings=("gear_tangential", "gear_tangential",
                                         "gear_tangential", "housing"),
                      channel_angles_deg=np.array([0.0, 240.0, 120.0, 90.0]),
                      channel_units=("m/s^2", "m/s^2", "m/s^2", "g"),
                      channel_sensitivities=np.array([0.0, 0.0, 0.0, 0.1]),
                      late_drives=2, rejected=1, lockstep_timeouts=3)


def _actuator_drive() -> ActuatorDrive:
    return ActuatorDrive(rig=RIG, seq=3, t_ns=T_NS, rev=9,
                         forces=_rng().uniform(-500.0, 500.0, (3, 512)), command_seq=41,
                         watchdog=True, clipped=True, stream_epoch=STREAM)


def _control_command() -> ControlCommand:
    return ControlCommand(rig=RIG, seq=41, t_ns=T_NS, apply_from_rev=9, orders=(16, 32),
                          w_n=np.array([12.5, -3.0]), v_n=np.array([0.25, 7.0]),
                          mode="adaptive", stream_epoch=STREAM)


def _controller_state() -> ControllerState:
    return ControllerState(rig=RIG, seq=8, t_ns=T_NS, rev=8, mode="adaptive", cost=0.75,
                           orders=(16, 32), error_amplitude=np.array([1.5, 0.25]),
                           command_w=np.array([12.5, 0.0]), command_v=np.array([0.25, 0.0]),
                           path_re=np.array([1e-3, 2e-3]), path_im=np.array([-2e-3, 0.0]),
                           late=1, rejected=0, gaps=2, clipped=False, watchdog=False,
                           diverged=False, sensor_conflict=True, stream_epoch=STREAM)


def _allocator_state() -> AllocatorState:
    return AllocatorState(rig=RIG, seq=9, t_ns=T_NS, rev=9, peak_force_n=120.0,
                          max_residual=1e-9, clipped=False, watchdog=True, rejected=0, stale=1,
                          sensor_conflict=True, stream_epoch=STREAM)


def _alert() -> Alert:
    return Alert(rig=RIG, seq=1, t_ns=T_NS, id="rig-1/tooth_fault/6", kind="tooth_fault",
                 severity="alarm", rev=100, message="tooth 6: energy burst at 135°",
                 evidence={"kurtosis": 7.5, "energy_db": -3.0}, angle_deg=135.0,
                 angle_span_deg=(120.0, 150.0), tooth=6, cleared=False)


def _metrics() -> Metrics:
    return Metrics(rig=RIG, seq=100, t_ns=T_NS, rev=100,
                   values={"rms_m_per_s2": 1.25, "kurtosis": 3.0, "crest_factor": 2.5})


def _tfd_frame() -> TfdFrame:
    image = -_rng().uniform(0.0, 60.0, (32, 128)).astype(np.float32)
    image[0, 0] = 0.0
    return TfdFrame(rig=RIG, seq=100, t_ns=T_NS, rev=100, kernel="pwvd", signal="torsional",
                    order_max=64.0, image=image)  # type: ignore[arg-type]  # f4 per docstring


def _health() -> Health:
    return Health(rig=RIG, seq=2, t_ns=T_NS, service="allocator", pid=4321, uptime_s=12.5,
                  counters={"published/actuator/drive": 120.0, "rejected/stale": 1.0,
                            "gaps": 0.0},
                  last_error="rejected (stale): seq 3", last_error_t_ns=T_NS - 10**9)


VALID: dict[type[Message], Callable[[], Message]] = {
    SampleBlock: _sample_block, SensorInfo: _sensor_info, ActuatorDrive: _actuator_drive,
    ControlCommand: _control_command, ControllerState: _controller_state,
    AllocatorState: _allocator_state, Alert: _alert, Metrics: _metrics, TfdFrame: _tfd_frame,
    Health: _health,
}


# ---------------------------------------------------------------------------------------------
# Helpers: the wire map of a message, field kinds, outcomes.


def _pack(obj: Any) -> bytes:
    packed: bytes = msgpack.packb(obj, use_bin_type=True)
    return packed


def _unpack(data: bytes) -> Any:
    """What the decoder sees (same options as messages.py); raises on non-msgpack."""
    return msgpack.unpackb(data, raw=False, strict_map_key=True)


def _wire_map(cls: type[Message]) -> dict[str, Any]:
    obj: dict[str, Any] = _unpack(VALID[cls]().encode())
    return obj


def _wire_array(a: np.ndarray, dtype: str = "<f8") -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=dtype)
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _array_of(obj: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(obj["data"], dtype=obj["dtype"]).reshape(obj["shape"])


@dataclasses.dataclass(frozen=True)
class FieldInfo:
    name: str
    kind: str  # array, int, float, str, bool, dict, tuple
    optional: bool  # `X | None`: nil allowed
    has_default: bool  # may be omitted


def _fields(cls: type[Message]) -> list[FieldInfo]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint, optional = hints[f.name], False
        if isinstance(hint, types.UnionType):
            hint, optional = next(a for a in typing.get_args(hint) if a is not type(None)), True
        origin = typing.get_origin(hint) or hint
        if origin is typing.Literal:
            origin = str
        kind = {np.ndarray: "array", int: "int", float: "float", str: "str", bool: "bool",
                dict: "dict", tuple: "tuple"}[origin]
        has_default = (f.default is not dataclasses.MISSING
                       or f.default_factory is not dataclasses.MISSING
                       ) and f.name not in ("t_ns", "epoch")
        out.append(FieldInfo(f.name, kind, optional, has_default))
    return out


def _outcome(data: bytes, cls: type[Message] | None) -> Message | MessageError:
    """Decode with ``decode(data, cls)`` (or ``decode_any`` for None); anything else escapes."""
    try:
        return m.decode(data, cls) if cls is not None else m.decode_any(data)
    except MessageError as exc:
        return exc


def _assert_contract(data: bytes, cls: type[Message] | None) -> Message | MessageError:
    """The decoder returned a valid message of the right type or raised the right category."""
    result = _outcome(data, cls)
    try:
        seen = _unpack(data)
    except Exception:
        seen = None
    if not isinstance(seen, dict):
        assert isinstance(result, MalformedMessage), (data, result)
    else:
        assert not isinstance(result, MalformedMessage), (seen, result)
        if isinstance(result, Message):
            assert type(result) is (cls or m.BY_TYPE[seen["type"]])
            result.check()
    return result


def _assert_equal_messages(a: Message, b: Message) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and y.dtype == np.float64
            np.testing.assert_array_equal(y, x, err_msg=f.name)
        else:
            assert y == x and type(y) is type(x), (f.name, x, y)


# ---------------------------------------------------------------------------------------------
# Round trips.


def test_every_message_type_has_a_valid_example() -> None:
    assert set(VALID) == set(MESSAGE_TYPES)
    assert {cls.TYPE for cls in MESSAGE_TYPES} == set(m.BY_TYPE)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_round_trip(cls: type[Message]) -> None:
    msg = VALID[cls]()
    data = msg.encode()
    _assert_equal_messages(msg, m.decode(data, cls))
    _assert_equal_messages(msg, m.decode_any(data))


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_the_wire_map_has_the_header_and_every_field(cls: type[Message]) -> None:
    obj = _unpack(VALID[cls]().encode())
    assert obj["type"] == cls.TYPE and obj["v"] == m.SCHEMA_VERSION == 2
    assert set(obj) == {"type", "v"} | {f.name for f in dataclasses.fields(cls)}
    assert list(obj)[:6] == ["type", "v", "rig", "epoch", "seq", "t_ns"]  # encoder's order


def test_optional_alert_fields_may_be_omitted_or_nil() -> None:
    full = _wire_map(Alert)
    omitted = {k: v for k, v in full.items()
               if k not in ("angle_deg", "angle_span_deg", "tooth", "cleared")}
    nil = {**full, "angle_deg": None, "angle_span_deg": None, "tooth": None}
    for obj in (omitted, nil):
        alert = m.decode(_pack(obj), Alert)
        assert alert.angle_deg is None and alert.angle_span_deg is None and alert.tooth is None
    assert m.decode(_pack(omitted), Alert).cleared is False
    with pytest.raises(SchemaMismatch):  # a field with a default is not nullable
        m.decode(_pack({**full, "cleared": None}), Alert)


def test_map_order_does_not_matter() -> None:
    for cls in (SampleBlock, Alert, TfdFrame):
        obj = _wire_map(cls)
        reordered = dict(reversed(list(obj.items())))
        _assert_equal_messages(m.decode(_pack(obj), cls), m.decode(_pack(reordered), cls))


def test_float32_arrays_are_accepted_and_widened() -> None:
    obj = _wire_map(SampleBlock)
    samples = _array_of(obj["samples"]).astype(np.float32)
    obj["samples"] = _wire_array(samples, "<f4")
    got = m.decode(_pack(obj), SampleBlock).samples
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, samples.astype(np.float64))


@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8", ">f8", "<i4"])
def test_tfd_image_travels_as_float32_and_arrives_as_float64(dtype: str) -> None:
    frame = _tfd_frame()
    given = dataclasses.replace(frame, image=np.round(frame.image).astype(dtype))
    obj = _unpack(given.encode())
    assert obj["image"]["dtype"] == "<f4" and obj["image"]["shape"] == [32, 128]
    assert len(obj["image"]["data"]) == 32 * 128 * 4
    got = m.decode(given.encode(), TfdFrame).image
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, np.round(frame.image))


def test_a_float64_tfd_image_is_rounded_to_float32() -> None:
    image = -_rng().uniform(0.0, 60.0, (4, 8))
    got = m.decode(dataclasses.replace(_tfd_frame(), image=image).encode(), TfdFrame).image
    np.testing.assert_array_equal(got, image.astype(np.float32).astype(np.float64))
    assert not np.array_equal(got, image)


def test_a_tfd_image_beyond_float32_is_refused_at_encode() -> None:
    image = np.zeros((4, 8))
    image[1, 2] = -1e39
    with pytest.raises(InvalidValue, match="float32"):
        dataclasses.replace(_tfd_frame(), image=image).encode()


def test_numpy_scalars_are_sent_as_python_numbers() -> None:
    block = dataclasses.replace(_sample_block(), seq=np.uint32(7), first_index=np.int64(3),
                                fs_hz=np.float32(5120.0), samples_per_rev=np.int16(512),
                                angle_rad=np.float64(0.5))
    got = m.decode(block.encode(), SampleBlock)
    assert (got.seq, got.first_index, got.fs_hz, got.samples_per_rev, got.angle_rad) == (
        7, 3, 5120.0, 512, 0.5)
    assert [type(x) for x in (got.seq, got.first_index, got.fs_hz, got.angle_rad)] == [
        int, int, float, float]
    command = dataclasses.replace(_control_command(), orders=tuple(np.array([16, 32])))
    assert m.decode(command.encode(), ControlCommand).orders == (16, 32)
    metrics = dataclasses.replace(_metrics(), values={"kurtosis": np.float32(3.0)})
    assert m.decode(metrics.encode(), Metrics).values == {"kurtosis": 3.0}
    alert = dataclasses.replace(_alert(), angle_deg=np.float32(135.0), tooth=np.int8(6),
                                cleared=np.bool_(True), angle_span_deg=tuple(np.array([1., 2.])))
    got_alert = m.decode(alert.encode(), Alert)
    assert (got_alert.angle_deg, got_alert.tooth, got_alert.cleared) == (135.0, 6, True)
    assert got_alert.angle_span_deg == (1.0, 2.0) and got_alert.cleared is True


def test_integer_arrays_are_sent_as_float64() -> None:
    samples = np.arange(-96, 96, dtype=np.int32).reshape(3, 64)
    block = dataclasses.replace(_sample_block(), samples=samples)
    wire = _unpack(block.encode())["samples"]
    assert wire["dtype"] == "<f8"
    np.testing.assert_array_equal(m.decode(block.encode(), SampleBlock).samples, samples)
    drive = dataclasses.replace(_actuator_drive(), forces=np.ones((3, 16), dtype=np.uint8))
    assert _unpack(drive.encode())["forces"]["dtype"] == "<f8"


@pytest.mark.parametrize("dtype", [np.bool_, np.complex128, np.float16, np.longdouble, object,
                                   "U3", "datetime64[s]"],
                         ids=["bool", "complex", "f2", "longdouble", "object", "str",
                              "datetime"])
def test_arrays_of_a_dtype_the_decoder_refuses_are_refused_at_encode(dtype: Any) -> None:
    if np.dtype(dtype) == np.float64:  # longdouble is float64 on some platforms
        pytest.skip("longdouble is float64 here")
    samples = np.zeros((3, 4)).astype(dtype)
    with pytest.raises(TypeError, match=r"samples: cannot send an array of dtype"):
        dataclasses.replace(_sample_block(), samples=samples).encode()


@pytest.mark.parametrize("name", ["type", "v"])
def test_a_field_named_like_a_header_key_is_refused_at_class_definition(name: str) -> None:
    with pytest.raises(TypeError, match="header"):
        type("Bad", (Message,), {"__annotations__": {name: "int"}, "TYPE": "bad"})


def test_the_header_key_check_survives_python_dash_o() -> None:
    code = ("from meshguard.common.wire.messages import Message\n"
            "try:\n"
            "    type('Bad', (Message,), {'__annotations__': {'v': 'int'}})\n"
            "except TypeError:\n"
            "    raise SystemExit(0)\n"
            "raise SystemExit(1)\n")
    done = subprocess.run([sys.executable, "-O", "-c", code], cwd=Path(__file__).parents[1],
                          capture_output=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr.decode()


def test_ints_are_accepted_for_float_fields_but_not_floats_for_int_fields() -> None:
    obj = _wire_map(SampleBlock)
    block = m.decode(_pack({**obj, "fs_hz": 5120}), SampleBlock)
    assert block.fs_hz == 5120.0 and type(block.fs_hz) is float
    with pytest.raises(SchemaMismatch):
        m.decode(_pack({**obj, "first_index": 1024.0}), SampleBlock)


finite = st.floats(-1e7, 1e7, allow_nan=False)


@FAST
@given(samples=st.integers(1, 300).flatmap(
           lambda b: arrays(np.float64, (3, b), elements=finite)),
       first_index=st.integers(0, 2**48 - 300), seq=st.integers(0, 2**63 - 1),
       t_ns=st.integers(0, 2**63 - 1), fs_hz=st.floats(1.0, 1e7),
       samples_per_rev=st.integers(16, 65536), angle_rad=st.floats(-1e12, 1e12))
def test_any_valid_sample_block_round_trips_exactly(
        samples: np.ndarray, first_index: int, seq: int, t_ns: int, fs_hz: float,
        samples_per_rev: int, angle_rad: float) -> None:
    msg = SampleBlock(rig=RIG, seq=seq, t_ns=t_ns, first_index=first_index, fs_hz=fs_hz,
                      samples_per_rev=samples_per_rev, angle_rad=angle_rad, samples=samples)
    _assert_equal_messages(msg, m.decode(msg.encode(), SampleBlock))


# ---------------------------------------------------------------------------------------------
# The encoding itself.


def test_sample_block_samples_travel_as_raw_bytes() -> None:
    samples = _rng().normal(0.0, 1.0, (3, 64))
    msg = dataclasses.replace(_sample_block(), samples=samples)
    data = msg.encode()
    wire = _unpack(data)["samples"]
    assert set(wire) == {"dtype", "shape", "data"}
    assert wire["dtype"] == "<f8" and wire["shape"] == [3, 64]
    assert isinstance(wire["data"], bytes)
    assert wire["data"] == samples.astype("<f8").tobytes(order="C")
    # msgpack bin 16 (0xc5, big-endian length 1536) followed by the raw little-endian doubles.
    assert b"\xa4data\xc5\x06\x00" + struct.pack("<192d", *samples.ravel()) in data
    as_list = _pack({**_unpack(data), "samples": samples.tolist()})
    assert 1536 < len(data) < len(as_list) - 150  # a list of floats: 9 bytes per value


def test_rows_are_sensors_and_columns_are_samples() -> None:
    samples = np.array([[0.0, 1.0], [10.0, 11.0], [20.0, 21.0]])  # [sensor, sample]
    msg = dataclasses.replace(_sample_block(), samples=samples)
    raw = _unpack(msg.encode())["samples"]["data"]
    assert struct.unpack("<6d", raw) == (0.0, 1.0, 10.0, 11.0, 20.0, 21.0)  # C order


def test_non_native_arrays_are_encoded_little_endian_c_order() -> None:
    samples = _rng().normal(0.0, 1.0, (3, 8))
    expected = _unpack(dataclasses.replace(_sample_block(), samples=samples).encode())["samples"]
    for variant in (np.asfortranarray(samples), samples.astype(">f8"), samples[:, ::-1][:, ::-1]):
        wire = _unpack(dataclasses.replace(_sample_block(), samples=variant).encode())["samples"]
        assert wire == expected


def _hand_packed_sample_block(samples: np.ndarray, seq: int) -> bytes:
    """Pack a SampleBlock the way a C writer might: other field order, widest int forms,
    float32 for fs_hz, str8/map16/array16/bin32 headers (msgpack spec, big-endian lengths)."""
    def s(text: str) -> bytes:
        raw = text.encode()
        return b"\xd9" + bytes([len(raw)]) + raw  # str 8

    def u64(n: int) -> bytes:
        return b"\xcf" + struct.pack(">Q", n)

    def f32(x: float) -> bytes:
        return b"\xca" + struct.pack(">f", x)

    def f64(x: float) -> bytes:
        return b"\xcb" + struct.pack(">d", x)

    def array(*items: bytes) -> bytes:
        return b"\xdc" + struct.pack(">H", len(items)) + b"".join(items)

    def mapping(*pairs: tuple[str, bytes]) -> bytes:
        return b"\xde" + struct.pack(">H", len(pairs)) + b"".join(s(k) + v for k, v in pairs)

    raw = samples.astype("<f8").tobytes()
    return mapping(
        ("samples", mapping(("data", b"\xc6" + struct.pack(">I", len(raw)) + raw),
                            ("shape", array(u64(3), u64(samples.shape[1]))),
                            ("dtype", s("<f8")))),
        ("angle_rad", f64(math.pi)), ("samples_per_rev", u64(512)), ("fs_hz", f32(5120.0)),
        ("first_index", u64(256)), ("t_ns", u64(T_NS)), ("seq", u64(seq)),
        ("epoch", u64(EPOCH)), ("rig", s(RIG)),
        ("v", u64(m.SCHEMA_VERSION)), ("type", s("sample_block")))


def test_a_sample_block_packed_like_a_c_writer_decodes() -> None:
    samples = np.array([[0.5, -0.25], [1.0, 2.0], [-1.5, 0.125]])
    block = m.decode(_hand_packed_sample_block(samples, seq=5), SampleBlock)
    assert (block.rig, block.epoch, block.seq, block.t_ns, block.first_index) == (
        RIG, EPOCH, 5, T_NS, 256)
    assert (block.fs_hz, block.samples_per_rev, block.angle_rad) == (5120.0, 512, math.pi)
    np.testing.assert_array_equal(block.samples, samples)


def _doc_hex_dump(name: str) -> bytes:
    text = WIRE_FORMAT_DOC.read_text(encoding="utf-8")
    found = re.search(rf"<!-- hexdump:{name} -->\s*```text\n(.*?)```", text, re.S)
    assert found, f"no hex dump {name!r} in {WIRE_FORMAT_DOC}"
    out = bytearray()
    for line in found.group(1).splitlines():
        offset, _, rest = line.partition("  ")
        assert int(offset, 16) == len(out), line
        out += bytes.fromhex(rest.split("|")[0])
    return bytes(out)


def test_the_worked_example_in_the_wire_format_doc_is_what_we_encode() -> None:
    msg = SampleBlock(rig="rig1", epoch=EPOCH, seq=3, t_ns=T_NS, first_index=512, fs_hz=5120.0,
                      samples_per_rev=512, angle_rad=2 * math.pi,
                      samples=np.array([[0.5, -0.25], [1.0, 2.0], [-1.5, 0.125]]))
    doc = _doc_hex_dump("sample_block_b2")
    assert doc == msg.encode()
    _assert_equal_messages(msg, m.decode(doc, SampleBlock))


# ---------------------------------------------------------------------------------------------
# Mutated messages: every case names the exception the decoder must raise (None: must decode).

Mutation = Callable[[dict[str, Any]], None]


def _set(name: str, value: Any) -> Mutation:
    def mutate(obj: dict[str, Any]) -> None:
        obj[name] = copy.deepcopy(value)
    return mutate


def _drop(name: str) -> Mutation:
    def mutate(obj: dict[str, Any]) -> None:
        del obj[name]
    return mutate


def _edit_array(name: str, edit: Callable[[dict[str, Any]], Any]) -> Mutation:
    def mutate(obj: dict[str, Any]) -> None:
        obj[name] = edit(dict(obj[name]))
    return mutate


def _with(**parts: Any) -> Callable[[dict[str, Any]], Any]:
    return lambda arr: {**arr, **parts}


def _element(value: float) -> Callable[[dict[str, Any]], Any]:
    def edit(arr: dict[str, Any]) -> Any:
        a = _array_of(arr).copy()
        a.flat[a.size // 2] = value
        return _wire_array(a, arr["dtype"])
    return edit


def _f4_signalling_nan(arr: dict[str, Any]) -> Any:
    f4 = _wire_array(_array_of(arr), "<f4")
    return {**f4, "data": SNAN_F4 + f4["data"][4:]}


def _reshape(shape: Callable[[tuple[int, ...]], tuple[int, ...]]) -> Callable[[dict], Any]:
    return lambda arr: _wire_array(_array_of(arr).reshape(shape(_array_of(arr).shape)),
                                   arr["dtype"])


def _resize(shape: Callable[[tuple[int, ...]], tuple[int, ...]]) -> Callable[[dict], Any]:
    return lambda arr: _wire_array(np.zeros(shape(_array_of(arr).shape)), arr["dtype"])


def _wrong_types(info: FieldInfo) -> list[Any]:
    """msgpack values of the wrong type for a field (→ SchemaMismatch)."""
    wrong = {
        "int": ["1", 1.5, True, b"\x01", [1], {"a": 1}],
        "float": ["1.0", True, b"\x00", [1.0], {"a": 1.0}],
        "str": [1, b"plant", ["a"], True, {"a": "b"}],  # b"...": bin where str belongs
        "bool": [0, 1, "true", 1.0, b"\x01", [True]],
        "dict": [[1.0], "x", 1, {"a": "x"}, {"a": True}, {"a": None}, {"a": [1.0]},
                 {b"a": 1.0}],
        "tuple": ["ab", 1, {"a": 1}, b"ab", True],
        "array": [[1.0, 2.0], b"\x00" * 8, "x", 1, ["<f8", [1], b"\x00" * 8],
                  {"dtype": "<f8", "shape": [1]}, {"shape": [1], "data": b"\x00" * 8},
                  {"dtype": "<f8", "shape": [1], "data": b"\x00" * 8, "order": "C"}],
    }[info.kind]
    return wrong if info.optional else [*wrong, None]


def _non_finite(info: FieldInfo, value: float, current: Any) -> Mutation | None:
    if info.kind == "float":
        return _set(info.name, value)
    if info.kind == "dict":
        return _set(info.name, {**current, "16": value})
    if info.kind == "array":
        return _edit_array(info.name, _element(value))
    if info.kind == "tuple" and current and isinstance(current[0], float):
        return _set(info.name, [value, *current[1:]])
    return None


def _array_cases(cls: type[Message], name: str) -> list[Any]:
    bad_dtypes: list[Any] = ["<f2", ">f8", "<i8", "float64", "", 8]
    cases: list[Any] = [(f"{name}.dtype={d!r}", _edit_array(name, _with(dtype=d)), InvalidValue)
                        for d in bad_dtypes]
    cases += [
        (f"{name}.dtype=list", _edit_array(name, _with(dtype=["<f8"])), InvalidValue),
        (f"{name}.dtype=map", _edit_array(name, _with(dtype={"<f8": 1})), InvalidValue),
        (f"{name}.data-1", _edit_array(name, lambda a: {**a, "data": a["data"][:-1]}),
         InvalidValue),
        (f"{name}.data+8", _edit_array(name, lambda a: {**a, "data": a["data"] + bytes(8)}),
         InvalidValue),
        (f"{name}.data=str", _edit_array(name, lambda a: {**a, "data": "x" * len(a["data"])}),
         SchemaMismatch),
        (f"{name}.data=floats",
         _edit_array(name, lambda a: {**a, "data": _array_of(a).ravel().tolist()}),
         SchemaMismatch),
        (f"{name}.shape=[]", _edit_array(name, _with(shape=[])), InvalidValue),
        (f"{name}.shape=5d", _edit_array(name, _with(shape=[1, 1, 1, 1, 1])), InvalidValue),
        (f"{name}.shape=negative", _edit_array(name, lambda a: {**a, "shape": [-1, *a["shape"]]}),
         InvalidValue),
        (f"{name}.shape=str", _edit_array(name, _with(shape="3")), InvalidValue),
        (f"{name}.shape=float", _edit_array(name, lambda a: {**a, "shape": [float(s) for s in
                                                                           a["shape"]]}),
         InvalidValue),
        (f"{name}.shape=bool", _edit_array(name, _with(shape=[True])), InvalidValue),
        (f"{name}.shape=huge-empty", _edit_array(name, _with(shape=[0, 2**63], data=b"")),
         InvalidValue),
        (f"{name}.shape=huge-empty-3d",
         _edit_array(name, _with(shape=[0, 2**40, 2**40], data=b"")), InvalidValue),
        (f"{name}.shape=huge-empty-product",
         _edit_array(name, _with(shape=[2**31, 0, 2**31], data=b"")), InvalidValue),
        (f"{name}.shape=huge", _edit_array(name, _with(shape=[2**31 + 1], data=b"")),
         InvalidValue),
        (f"{name}.f4", _edit_array(name, lambda a: _wire_array(_array_of(a), "<f4")), None),
        (f"{name}.f4-snan", _edit_array(name, _f4_signalling_nan), InvalidValue),
    ]
    if _array_of(_wire_map(cls)[name]).ndim > 1:
        cases.append((f"{name}.flattened", _edit_array(name, _reshape(lambda s: (math.prod(s),))),
                      InvalidValue))
    cases += [
        (f"{name}.extra-dim", _edit_array(name, _reshape(lambda s: (*s, 1))), InvalidValue),
        (f"{name}.empty", _edit_array(name, _resize(lambda s: (*s[:-1], 0))), InvalidValue),
    ]
    return cases


def _range_cases(cls: type[Message]) -> list[Any]:
    """Out-of-range values that check() enforces (→ InvalidValue)."""
    table: dict[type[Message], list[tuple[str, Any]]] = {
        SampleBlock: [("first_index", -1), ("first_index", 2**62), ("first_index", 2**48 - 63),
                      ("fs_hz", 0.5),
                      ("fs_hz", 1.1e7), ("samples_per_rev", 15), ("samples_per_rev", 65537),
                      ("angle_rad", 2e12), ("angle_rad", -2e12)],
        SensorInfo: [("fs_hz", 0.0), ("samples_per_rev", 8), ("block_samples", 0),
                     ("block_samples", 65537), ("sensor_radius_m", 0.0),
                     ("sensor_radius_m", -0.1), ("actuator_radius_m", 1e-4),
                     ("pitch_radius_m", 11.0), ("pressure_angle_deg", -1.0),
                     ("pressure_angle_deg", 46.0), ("gravity_m_per_s2", -9.81),
                     ("gravity_m_per_s2", 101.0), ("speed_rpm", -1.0),
                     ("speed_rpm", 60001.0), ("teeth", 0), ("teeth", 10001),
                     ("next_index", -1), ("next_index", 2**48 + 1), ("late_drives", -1),
                     ("rejected", 2**63), ("lockstep_timeouts", -1), ("source", "sim"),
                     ("channel_names", []), ("channel_names", ["a", "b", "c"]),
                     ("channel_names", ["a", "a", "b", "c"]),
                     ("channel_names", ["a", "", "b", "c"]),
                     ("channel_names", [f"c{i}" for i in range(17)]),
                     ("channel_names", ["a", "b", "c", 1]),
                     ("channel_mountings", ["gear_tangential"] * 3 + ["shaft"]),
                     ("channel_mountings", ["gear_tangential"] * 3),
                     ("channel_units", ["g"] * 5), ("channel_units", ["g", "g", "g", "x" * 33])],
        ActuatorDrive: [("rev", -1), ("rev", 2**45 + 1), ("command_seq", -2),
                        ("command_seq", 2**63), ("stream_epoch", -1),
                        ("stream_epoch", 2**63)],
        ControlCommand: [("apply_from_rev", -1), ("apply_from_rev", 2**45 + 1), ("orders", []),
                         ("orders", [0, 32]), ("orders", [16, 32769]), ("orders", [16, "a"]),
                         ("orders", [16, True]), ("orders", [16]), ("orders", [16, 16]),
                         ("mode", "turbo"), ("mode", "Adaptive"), ("stream_epoch", -1),
                         ("stream_epoch", 2**63)],
        ControllerState: [("cost", -1.0), ("rev", -1), ("rev", 2**45 + 1), ("late", -1),
                          ("rejected", 2**63), ("gaps", -1), ("mode", "turbo"),
                          ("orders", [16]), ("orders", [16, 32, 48]), ("orders", [16, 16]),
                          ("stream_epoch", -1), ("stream_epoch", 2**63)],
        AllocatorState: [("peak_force_n", -1.0), ("peak_force_n", 1.1e7),
                         ("max_residual", -1e-9), ("rev", -1), ("rev", 2**45 + 1),
                         ("rejected", -1), ("stale", 2**63), ("stream_epoch", -1),
                         ("stream_epoch", 2**63)],
        Alert: [("severity", "panic"), ("kind", "nonsense"), ("rev", -1), ("rev", 2**45 + 1),
                ("tooth", -1), ("tooth", 10000), ("id", ""), ("id", "x" * 257),
                ("angle_span_deg", [1.0]),
                ("angle_span_deg", [1.0, 2.0, 3.0]), ("angle_span_deg", ["a", "b"]),
                ("angle_span_deg", [True, 150.0]), ("angle_span_deg", [120.0, False]),
                ("angle_deg", -0.5), ("angle_deg", 360.5)],
        Metrics: [("rev", -1), ("rev", 2**45 + 1)],
        TfdFrame: [("order_max", 0.0), ("order_max", -64.0), ("order_max", 2e6),
                   ("kernel", "fft"), ("signal", "raw"), ("rev", 2**45 + 1)],
    }
    out: list[Any] = [(f"{name}={value!r}", _set(name, value), InvalidValue)
                      for name, value in table.get(cls, [])]
    arrays_too_big = {SampleBlock: ("samples", 2e7), ActuatorDrive: ("forces", -2e7),
                      ControlCommand: ("w_n", 2e7), ControllerState: ("command_v", -2e7)}
    if cls in arrays_too_big:
        name, value = arrays_too_big[cls]
        out.append((f"{name}-too-big", _edit_array(name, _element(value)), InvalidValue))
    if cls is SampleBlock:
        out += [(f"samples=({c},B)-ok", _edit_array("samples", _resize(lambda s, c=c: (c, s[1]))),
                 None) for c in (1, 2, 16)]
        out += [("samples=(17,B)", _edit_array("samples", _resize(lambda s: (17, s[1]))),
                 InvalidValue),
                ("samples=(3,65537)", _edit_array("samples", _resize(lambda s: (3, 65537))),
                 InvalidValue)]
    if cls is SensorInfo:
        out += [("channel_angles_deg=360", _edit_array("channel_angles_deg", _element(360.0)),
                 InvalidValue),
                ("channel_angles_deg=-1", _edit_array("channel_angles_deg", _element(-1.0)),
                 InvalidValue),
                ("channel_sensitivities=-1",
                 _edit_array("channel_sensitivities", _element(-1.0)), InvalidValue),
                ("channel_angles_deg=(3,)",
                 _edit_array("channel_angles_deg", _resize(lambda s: (3,))), InvalidValue)]
    if cls is ActuatorDrive:
        out.append(("forces=(3,15)", _edit_array("forces", _resize(lambda s: (3, 15))),
                    InvalidValue))
    per_order = {ControlCommand: ("w_n", "v_n"),
                 ControllerState: ("error_amplitude", "command_w", "command_v", "path_re",
                                   "path_im")}
    out += [(f"{name}-shape!=orders", _edit_array(name, _resize(lambda s: (3,))), InvalidValue)
            for name in per_order.get(cls, ())]
    if cls is TfdFrame:
        out += [(f"image={shape}", _edit_array("image", _resize(lambda s, shape=shape: shape)),
                 InvalidValue) for shape in ((4097, 1), (1, 4097), (0, 8), (8, 0))]
        out += [(f"image={shape}-ok", _edit_array("image", _resize(lambda s, shape=shape: shape)),
                 None) for shape in ((1, 1), (4096, 2), (2, 4096))]
    return out


def _cases(cls: type[Message]) -> list[Any]:
    base = _wire_map(cls)
    other_type = next(c.TYPE for c in MESSAGE_TYPES if c is not cls)
    cases: list[Any] = [("valid", lambda obj: None, None)]
    # Header.
    cases += [(f"v={v!r}", _set("v", v), SchemaMismatch)
              for v in (0, 1, 3, -1, 2**64 - 1, "2", None, [2], b"\x02", True, 2.0, {"v": 2})]
    bad_types: tuple[Any, ...] = (other_type, "", cls.TYPE.upper(), cls.TYPE.encode(), 1, None,
                                  [])
    cases += [(f"type={t!r}", _set("type", t), SchemaMismatch) for t in bad_types]
    cases += [("no-type", _drop("type"), SchemaMismatch), ("no-v", _drop("v"), SchemaMismatch)]
    cases += [("extra", _set("extra", 1), SchemaMismatch),
              ("extra-nil", _set("extra", None), SchemaMismatch),
              ("extra-bin-key", _set(b"rig", RIG), SchemaMismatch),  # type: ignore[arg-type]
              ("extra-V", _set("V", 1), SchemaMismatch)]
    cases += [(f"seq={s}", _set("seq", s), InvalidValue) for s in (-1, -(2**63), 2**63)]
    cases += [(f"t_ns={t}", _set("t_ns", t), InvalidValue) for t in (-1, 2**63, 2**64 - 1)]
    cases += [(f"seq={s}-ok", _set("seq", s), None) for s in (0, 2**63 - 1)]
    cases += [(f"epoch={e}", _set("epoch", e), InvalidValue) for e in (0, -1, 2**63)]
    cases += [(f"epoch={e}-ok", _set("epoch", e), None) for e in (1, 2**63 - 1)]
    cases += [(f"rig={r!r}", _set("rig", r), InvalidValue)
              for r in ("", "x" * 33, "Rig-1", "rig_1", "rig 1", "*", "rig-1\n", "rïg", "rig/1")]
    cases += [(f"rig={r!r}", _set("rig", r), None) for r in ("x" * 32, "0", "-", "a-b-9")]
    # Every field.
    for info in _fields(cls):
        name, current = info.name, base[info.name]
        if info.has_default:
            cases.append((f"no-{name}", _drop(name), None))
        else:
            cases.append((f"no-{name}", _drop(name), SchemaMismatch))
        if info.optional:
            cases.append((f"{name}=nil", _set(name, None), None))
        cases += [(f"{name}={w!r}"[:60], _set(name, w), SchemaMismatch)
                  for w in _wrong_types(info)]
        for value in (math.nan, math.inf, -math.inf):
            mutation = _non_finite(info, value, current)
            if mutation is not None:
                cases.append((f"{name}={value}", mutation, InvalidValue))
        if info.kind == "array":
            cases += _array_cases(cls, name)
    cases += _range_cases(cls)
    return cases


def _mutation_params() -> list[Any]:
    return [pytest.param(cls, mutate, expected, id=f"{cls.__name__}-{label}")
            for cls in MESSAGE_TYPES for label, mutate, expected in _cases(cls)]


@pytest.mark.parametrize(("cls", "mutate", "expected"), _mutation_params())
def test_mutated_message(cls: type[Message], mutate: Mutation,
                         expected: type[MessageError] | None) -> None:
    obj = _wire_map(cls)
    mutate(obj)
    data = _pack(obj)
    decoders: list[type[Message] | None] = [cls]
    if isinstance(obj.get("type"), str) and obj["type"] == cls.TYPE:
        decoders.append(None)  # decode_any dispatches to cls
    for decoder in decoders:
        if expected is None:
            msg = m.decode(data, cls) if decoder else m.decode_any(data)
            assert isinstance(msg, cls)
        else:
            with pytest.raises(expected):
                m.decode(data, cls) if decoder else m.decode_any(data)


def test_missing_fields_with_defaults_take_the_default() -> None:
    obj = _wire_map(ActuatorDrive)
    del obj["watchdog"], obj["clipped"]
    drive = m.decode(_pack(obj), ActuatorDrive)
    assert drive.watchdog is False and drive.clipped is False


@pytest.mark.parametrize("cls", [ActuatorDrive, ControlCommand, ControllerState, AllocatorState],
                         ids=lambda c: c.__name__)
def test_a_control_message_from_before_stream_epochs_still_decodes(cls: type[Message]) -> None:
    """Without ``stream_epoch`` (and ``sensor_conflict``) a message means what it meant
    before they were added: no stream named (0), no conflict."""
    obj = {k: v for k, v in _wire_map(cls).items() if k not in ("stream_epoch",
                                                                 "sensor_conflict")}
    msg = m.decode(_pack(obj), cls)
    assert msg.stream_epoch == 0  # type: ignore[attr-defined]
    assert getattr(msg, "sensor_conflict", False) is False


@pytest.mark.parametrize("name", ["t_ns", "epoch"])
def test_t_ns_and_epoch_are_required_on_the_wire(name: str) -> None:
    obj = _wire_map(SampleBlock)
    del obj[name]
    with pytest.raises(SchemaMismatch, match=name):
        m.decode(_pack(obj), SampleBlock)


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\xff\xff", b"\x93\x01\x02\x03", b"\x01",
                                     b"\xa3abc", b"\xc4\x01x", b"\x81\x01\x02",
                                     b"\x81\xa1a\xa2\xff\xfe", b"\x81\xa1a\x92\x01"],
                         ids=["empty", "reserved", "negfix", "array", "int", "str", "bin",
                              "int-key", "bad-utf8", "truncated"])
def test_not_one_msgpack_map_is_malformed(payload: bytes) -> None:
    for cls in MESSAGE_TYPES:
        with pytest.raises(MalformedMessage):
            m.decode(payload, cls)
    with pytest.raises(MalformedMessage):
        m.decode_any(payload)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_truncated_or_extended_messages_are_malformed(cls: type[Message]) -> None:
    data = _pack(_wire_map(cls))
    for end in range(len(data)):
        with pytest.raises(MalformedMessage):
            m.decode(data[:end], cls)
    for tail in (b"\x00", b"\xc0", data):
        with pytest.raises(MalformedMessage):
            m.decode(data + tail, cls)


def test_decode_any_rejects_unknown_types() -> None:
    for t in ("no_such_type", "", 1, None):
        with pytest.raises(SchemaMismatch):
            m.decode_any(_pack({**_wire_map(Metrics), "type": t}))
    with pytest.raises(SchemaMismatch):
        m.decode_any(_pack({}))


@pytest.mark.parametrize("t", [[], {}, ["metrics"], {"metrics": 1}, b"metrics"],
                         ids=["list", "map", "list-of-name", "map-of-name", "bin-name"])
def test_decode_any_rejects_an_unhashable_type(t: Any) -> None:
    with pytest.raises(SchemaMismatch):
        m.decode_any(_pack({**_wire_map(Metrics), "type": t}))


# ---------------------------------------------------------------------------------------------
# Fuzzing: whatever the bytes, only MessageError (of the right kind where it is determinate).

MSGPACK_INT = st.integers(-(2**63), 2**64 - 1)
LEAVES = (st.none() | st.booleans() | MSGPACK_INT | st.integers(-5, 70000)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=16)
          | st.binary(max_size=48) | st.sampled_from(["<f8", "<f4", *m.BY_TYPE]))
KEYS = st.text(max_size=10) | st.binary(max_size=6) | st.integers(-3, 3) | st.sampled_from(
    ["type", "v", "rig", "seq", "t_ns", "dtype", "shape", "data"])
OBJECTS = st.recursive(
    LEAVES, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(KEYS, kids, max_size=5),
    max_leaves=24)
CLASSES = st.sampled_from(MESSAGE_TYPES)
DECODERS = st.sampled_from([*MESSAGE_TYPES, None])


def _check_all_decoders(data: bytes) -> None:
    for cls in (*MESSAGE_TYPES, None):
        _assert_contract(data, cls)


@settings(FUZZ, max_examples=400)
@given(data=st.binary(max_size=400))
def test_fuzz_random_bytes(data: bytes) -> None:
    _check_all_decoders(data)


@settings(FUZZ, max_examples=300)
@given(obj=OBJECTS | st.dictionaries(KEYS, OBJECTS, max_size=8))
def test_fuzz_random_msgpack_objects(obj: Any) -> None:
    _check_all_decoders(_pack(obj))


@settings(FUZZ, max_examples=150)
@given(data=st.data(), cls=CLASSES)
def test_fuzz_header_with_random_fields(data: st.DataObject, cls: type[Message]) -> None:
    names = [f.name for f in dataclasses.fields(cls)]
    obj = data.draw(st.fixed_dictionaries(
        {"type": st.just(cls.TYPE), "v": st.just(m.SCHEMA_VERSION)},
        optional=dict.fromkeys([n for n in names if n not in ("type", "v")], OBJECTS)))
    _check_all_decoders(_pack(obj))


@settings(FUZZ, max_examples=400)
@given(data=st.data(), cls=CLASSES, value=OBJECTS)
def test_fuzz_one_field_replaced(data: st.DataObject, cls: type[Message], value: Any) -> None:
    obj = _wire_map(cls)
    name = data.draw(st.sampled_from(sorted(obj)))
    obj[name] = value
    packed = _pack(obj)
    _check_all_decoders(packed)
    if name in ("type", "v") and value != obj[name]:
        assert isinstance(_outcome(packed, cls), MessageError)


@settings(FUZZ, max_examples=300)
@given(data=st.data(), value=OBJECTS)
def test_fuzz_one_array_part_replaced(data: st.DataObject, value: Any) -> None:
    cls = data.draw(st.sampled_from([SampleBlock, SensorInfo, ActuatorDrive, ControlCommand,
                                     ControllerState, TfdFrame]))
    obj = _wire_map(cls)
    name = data.draw(st.sampled_from([f.name for f in _fields(cls) if f.kind == "array"]))
    part = data.draw(st.sampled_from(["dtype", "shape", "data", "extra"]))
    obj[name] = {**obj[name], part: value}
    _check_all_decoders(_pack(obj))


ByteEdit = tuple[int, Literal["flip", "set"], int]
# (position, modulo the message's length; flip bit ``value % 8`` or set the byte to ``value``)
BYTE_EDITS = st.lists(st.tuples(st.integers(0, 2**16), st.sampled_from(["flip", "set"]),
                                st.integers(0, 255)), min_size=1, max_size=3)


def _edited(raw: bytes, edits: list[ByteEdit]) -> bytes:
    out = bytearray(raw)
    for pos, how, value in edits:
        i = pos % len(out)
        out[i] = out[i] ^ (1 << value % 8) if how == "flip" else value
    return bytes(out)


def _overwrite_array_start(cls: type[Message], name: str, data: bytes) -> list[ByteEdit]:
    """The edits that overwrite the first bytes of array ``name`` in ``cls``'s wire bytes."""
    start = _pack(_wire_map(cls)).index(_wire_map(cls)[name]["data"])
    return [(start + k, "set", b) for k, b in enumerate(data)]


@settings(FUZZ, max_examples=400)
@given(cls=CLASSES, edits=BYTE_EDITS)
@example(cls=TfdFrame, edits=_overwrite_array_start(TfdFrame, "image", SNAN_F4))  # seen once
def test_fuzz_bit_flips_and_byte_edits(cls: type[Message], edits: list[ByteEdit]) -> None:
    _check_all_decoders(_edited(_pack(_wire_map(cls)), edits))


# ---------------------------------------------------------------------------------------------
# meshguard.common.transport.bus: SeqTracker and Inbox.decode (no zenoh session involved).


A, B = 0xA, 0xB  # two epochs of one publisher (or two publishers)


def test_seq_tracker_counts_gaps_and_rejects_stale() -> None:
    t = SeqTracker()
    assert [t.accept("k", A, s) for s in (0, 1, 2)] == [True, True, True] and t.gaps == 0
    assert t.accept("k", A, 5) and t.gaps == 2  # 3 and 4 lost
    assert not t.accept("k", A, 5)  # repeat
    assert not t.accept("k", A, 4)  # regression
    assert t.last("k", A) == 5 and t.gaps == 2
    assert t.accept("k", A, 6) and t.gaps == 2


def test_seq_tracker_takes_a_new_epoch_as_a_restart() -> None:
    t = SeqTracker()
    for s in range(10):
        assert t.accept("k", A, s)
    assert not t.accept("k", A, 0)  # seq 0 of the same epoch is no restart: stale
    assert t.accept("k", B, 0) and t.gaps == 0 and t.new_epochs == 1
    assert t.accept("k", B, 1) and t.accept("k", B, 2) and t.gaps == 0
    assert not t.accept("k", B, 2)


def test_seq_tracker_joins_mid_stream_and_tracks_keys_apart() -> None:
    t = SeqTracker()
    assert t.accept("a", A, 1000) and t.gaps == 0  # first message seen: no gap claimed
    assert t.accept("b", A, 0) and t.accept("b", A, 1)
    assert t.accept("a", A, 1001) and not t.accept("b", A, 1)
    assert (t.last("a", A), t.last("b", A), t.gaps, t.new_epochs) == (1001, 1, 0, 0)


def test_a_forged_huge_seq_does_not_lock_the_real_publisher_out() -> None:
    t = SeqTracker()
    assert t.accept("k", A, 0) and t.accept("k", A, 1)
    assert t.accept("k", B, 2**62)  # a forger's epoch: a stream of its own
    assert t.accept("k", A, 2) and t.accept("k", A, 3) and t.gaps == 0
    assert not t.accept("k", B, 5)  # the forger is stale in its own epoch


def test_a_replayed_seq_0_of_another_epoch_is_stale() -> None:
    t = SeqTracker()
    for s in range(5):
        assert t.accept("k", A, s)  # the publisher's first run …
    for s in range(3):
        assert t.accept("k", B, s)  # … and, restarted, its second
    assert not t.accept("k", A, 0)  # replay of the first run's seq 0
    assert not t.accept("k", B, 0)
    assert t.accept("k", B, 3)


def test_seq_tracker_remembers_a_bounded_number_of_epochs() -> None:
    t = SeqTracker()
    for epoch in range(1, 2 + SeqTracker.EPOCHS_KEPT):
        assert t.accept("k", epoch, 7)
    assert len(t.streams["k"]) == SeqTracker.EPOCHS_KEPT
    assert t.last("k", 1) is None and t.accept("k", 1, 7)  # evicted: new again


@FAST
@given(first=st.integers(0, 2**40), steps=st.lists(st.integers(1, 50), max_size=30),
       forged=st.lists(st.tuples(st.integers(1, 2**63 - 1), st.integers(0, 2**63 - 1)),
                       max_size=3, unique_by=lambda m: m[0]))
def test_seq_tracker_gaps_are_the_missing_numbers_whatever_others_send(
        first: int, steps: list[int], forged: list[tuple[int, int]]) -> None:
    t = SeqTracker()
    seqs = [first]
    for step in steps:
        seqs.append(seqs[-1] + step)
    for i, s in enumerate(seqs):
        if i < len(forged) and forged[i][0] != A:
            # interleaved messages of other epochs, one each: a stream of one has no gaps
            # (two of one epoch could: those are that stream's gaps, counted too)
            t.accept("k", *forged[i])
        assert t.accept("k", A, s)
    assert t.gaps == seqs[-1] - first - (len(seqs) - 1)


def _received(msg: Message | bytes, key: str = "meshguard/rig-1/sensor/accel") -> Received:
    return Received(key, msg if isinstance(msg, bytes) else msg.encode())


def _block(seq: int) -> SampleBlock:
    return dataclasses.replace(_sample_block(), seq=seq)


def test_inbox_decode_passes_valid_messages() -> None:
    inbox = Inbox("test")
    for seq in range(3):
        msg = inbox.decode(_received(_block(seq)), SampleBlock)
        assert isinstance(msg, SampleBlock) and msg.seq == seq
    assert inbox.rejects.total == 0 and inbox.seq.gaps == 0


def test_inbox_decode_counts_rejects_by_reason() -> None:
    inbox = Inbox("test")
    wrong_v = _pack({**_wire_map(SampleBlock), "v": 1})
    nan = _pack({**_wire_map(SampleBlock), "fs_hz": math.nan})
    for payload in (b"\xc1", b"", wrong_v, wrong_v, nan):
        assert inbox.decode(_received(payload), SampleBlock) is None
    assert inbox.decode(_received(_sensor_info()), SampleBlock) is None  # wrong type: schema
    assert inbox.decode(_received(_block(7)), SampleBlock) is not None
    assert inbox.decode(_received(_block(7)), SampleBlock) is None  # repeat: stale
    assert dict(inbox.rejects.counts) == {"malformed": 2, "schema": 3, "value": 1, "stale": 1}
    assert inbox.rejects.total == 7


def test_inbox_decode_rejects_do_not_advance_the_sequence() -> None:
    inbox = Inbox("test")
    assert inbox.decode(_received(_block(0)), SampleBlock) is not None
    bad = _pack({**_wire_map(SampleBlock), "seq": 50, "angle_rad": math.inf})
    assert inbox.decode(_received(bad), SampleBlock) is None
    assert inbox.decode(_received(_block(1)), SampleBlock) is not None
    assert inbox.seq.gaps == 0 and dict(inbox.rejects.counts) == {"value": 1}


def test_inbox_decode_counts_gaps_and_keys_are_separate() -> None:
    inbox = Inbox("test")
    other = "meshguard/rig-2/sensor/accel"
    for seq in (0, 1, 4):
        assert inbox.decode(_received(_block(seq)), SampleBlock) is not None
    rig2 = dataclasses.replace(_block(0), rig="rig-2")
    assert inbox.decode(_received(rig2, other), SampleBlock) is not None
    assert inbox.seq.gaps == 2 and inbox.rejects.total == 0


def test_the_body_rig_must_be_the_key_rig() -> None:
    block = _block(0)  # rig-1
    for key in ("meshguard/evil/sensor/accel", "meshguard/rig-10/sensor/accel",
                "elsewhere/rig-1/sensor/accel", "meshguard"):
        with pytest.raises(WrongRig):
            m.decode(block.encode(), SampleBlock, key=key)
        with pytest.raises(WrongRig):
            m.decode_any(block.encode(), key=key)
    assert m.decode(block.encode(), SampleBlock, key="meshguard/rig-1/sensor/accel")
    inbox = Inbox("test")
    assert inbox.decode(_received(block, "meshguard/evil/sensor/accel"), SampleBlock) is None
    assert inbox.decode_one_of(_received(_allocator_state(), "meshguard/evil/control/state"),
                               (AllocatorState,)) is None
    assert dict(inbox.rejects.counts) == {"rig": 2}
    assert inbox.seq.streams == {}  # a rejected message leaves no trace in the tracking


def test_a_first_index_that_would_overflow_revolutions_is_rejected() -> None:
    inbox = SampleInbox("test", samples_per_rev=512)
    huge = _pack({**_wire_map(SampleBlock), "first_index": 2**62})
    assert inbox.revolutions_of(_received(huge)) == []
    assert dict(inbox.rejects.counts) == {"value": 1}
    last = dataclasses.replace(_block(0), first_index=m.MAX_SAMPLE_INDEX - 64)
    assert m.decode(last.encode(), SampleBlock).rev < 2**44 <= m.MAX_REV // 2


def _revolution_blocks(epoch: int, revs: range, spr: int = 512, b: int = 128
                       ) -> list[Received]:
    out = []
    for first in range(revs.start * spr, revs.stop * spr, b):
        block = SampleBlock(rig=RIG, epoch=epoch, seq=first // b, t_ns=T_NS, first_index=first,
                            fs_hz=5120.0, samples_per_rev=spr, angle_rad=0.0,
                            samples=np.full((3, b), float(epoch)))
        out.append(_received(block))
    return out


def test_a_sensor_restart_restarts_the_revolution_assembly() -> None:
    inbox = SampleInbox("test", samples_per_rev=512)
    done = [r for item in _revolution_blocks(A, range(0, 6)) for r in
            inbox.revolutions_of(item)]
    assert [r.rev for r in done] == [0, 1, 2, 3, 4, 5]
    partial = _revolution_blocks(A, range(6, 7))[:2]  # half of rev 6, then the node restarts
    assert [r for item in partial for r in inbox.revolutions_of(item)] == []
    again = [r for item in _revolution_blocks(B, range(0, 2)) for r in
             inbox.revolutions_of(item)]
    assert [(r.rev, r.samples[0, 0]) for r in again] == [(0, float(B)), (1, float(B))]
    assert inbox.restarts == 1 and inbox.assembler.dropped == 1  # the half revolution
    assert inbox.rejects.total == 0
    replayed = _revolution_blocks(A, range(0, 1))[0]  # an old block of the first run
    assert inbox.revolutions_of(replayed) == [] and inbox.rejects.counts["stale"] == 1
    assert inbox.restarts == 1


def test_with_a_clock_per_stream_a_restart_loses_no_revolution_and_a_jump_none() -> None:
    """The controller's inbox: the new stream becomes the clock after a revolution of it,
    and that revolution is assembled from the blocks held meanwhile; a block jumped inside
    its stream is rejected as clock_jump and assembles nothing."""
    inbox = SampleInbox("test", samples_per_rev=512, clock=StreamClock(512))
    done = [r.rev for item in _revolution_blocks(A, range(0, 3)) for r in
            inbox.revolutions_of(item)]
    jumped = SampleBlock(rig=RIG, epoch=A, seq=100, t_ns=T_NS, first_index=3 * 512 + 10**7,
                         fs_hz=5120.0, samples_per_rev=512, angle_rad=0.0,
                         samples=np.zeros((3, 512)))  # a whole revolution, far ahead
    assert inbox.revolutions_of(_received(jumped)) == []
    assert dict(inbox.rejects.counts) == {"clock_jump": 1}
    done += [r.rev for item in _revolution_blocks(A, range(3, 4))[1:] for r in
             inbox.revolutions_of(item)]  # (its seq 24 was taken by the forged one: stale)
    new = [(r.rev, r.samples[0, 0]) for item in _revolution_blocks(B, range(0, 3)) for r in
           inbox.revolutions_of(item)]
    assert done == [0, 1, 2] and new == [(0, float(B)), (1, float(B)), (2, float(B))]
    assert inbox.restarts == 1 and inbox.epoch == B






def test_inbox_decode_without_seq_check_accepts_repeats() -> None:
    inbox = Inbox("test")
    for _ in range(2):
        assert inbox.decode(_received(_block(5)), SampleBlock, check_seq=False) is not None
    assert inbox.rejects.total == 0


def test_inbox_rejects_are_logged_once_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    inbox = Inbox("test")
    with caplog.at_level(logging.WARNING, logger="meshguard.bus"):
        for _ in range(5):
            inbox.decode(_received(b"\xc1"), SampleBlock)
        inbox.decode(_received(_pack({**_wire_map(SampleBlock), "v": 9})), SampleBlock)
    assert inbox.rejects.counts["malformed"] == 5
    assert [r.getMessage().split("(")[1].split(",")[0] for r in caplog.records] == [
        "malformed", "schema"]


def test_inbox_tracks_seq_per_key_and_message_type() -> None:
    inbox = Inbox("test")
    key = "meshguard/rig-1/control/state"  # the controller and the allocator both publish here
    both = (ControllerState, AllocatorState)
    ctrl = [dataclasses.replace(_controller_state(), seq=s) for s in (0, 1, 2)]
    alloc = [dataclasses.replace(_allocator_state(), seq=s) for s in (0, 1)]
    for msg in (ctrl[0], alloc[0], ctrl[1], alloc[1], ctrl[2]):
        got = inbox.decode_one_of(_received(msg, key), both)
        assert got is not None
        _assert_equal_messages(msg, got)
    assert inbox.rejects.total == 0 and inbox.seq.gaps == 0
    assert inbox.decode_one_of(_received(_metrics(), key), both) is None  # not one of both
    assert inbox.decode_one_of(_received(alloc[1], key), both) is None  # repeat
    assert dict(inbox.rejects.counts) == {"schema": 1, "stale": 1}


def test_tangential_channels_describe_the_reports_three_sensors() -> None:
    info = dataclasses.replace(_sensor_info(), **m.tangential_channels())
    got = m.decode(info.encode(), SensorInfo)
    assert got.tangential_rows == (0, 1, 2) and got.channel_units == ("m/s^2",) * 3
    np.testing.assert_array_equal(got.channel_angles_deg, [0.0, 240.0, 120.0])
    assert _sensor_info().tangential_rows == (0, 1, 2)  # the housing row is not one


def test_a_block_without_three_rows_is_counted_not_assembled() -> None:
    inbox = SampleInbox("test", samples_per_rev=512)
    for rows in (1, 4, 16):
        block = dataclasses.replace(_block(rows), samples=np.zeros((rows, 64)))
        assert inbox.revolutions_of(_received(block)) == []
    assert dict(inbox.rejects.counts) == {"channels": 3}
    one_row = SampleInbox("test", samples_per_rev=512, channels=1)
    block = dataclasses.replace(_block(0), first_index=0, samples=np.ones((1, 512)))
    [rev] = one_row.revolutions_of(_received(block))
    assert rev.samples.shape == (1, 512) and one_row.rejects.total == 0


def test_an_inbox_of_any_rows_takes_each_streams_rows_from_its_first_block() -> None:
    inbox = SampleInbox("test", samples_per_rev=512, channels=None)
    four = dataclasses.replace(_block(0), first_index=0, samples=np.ones((4, 512)))
    [rev] = inbox.revolutions_of(_received(four))
    assert rev.samples.shape == (4, 512) and inbox.stream_channels == 4
    two = dataclasses.replace(four, seq=1, first_index=512, samples=np.ones((2, 512)))
    assert inbox.revolutions_of(_received(two)) == []  # same stream, other rows
    assert dict(inbox.rejects.counts) == {"channels": 1}
    restarted = dataclasses.replace(two, epoch=four.epoch + 1, seq=0, first_index=0)
    [rev] = inbox.revolutions_of(_received(restarted))  # a new stream may have other rows
    assert rev.samples.shape == (2, 512) and inbox.restarts == 1
