"""Every message that crosses a process boundary, with its fields, units and validation.

A message is a msgpack map. Every map carries the header ``type`` (str), ``v`` (schema
version, int), ``rig`` (str, equal to the key's rig), ``epoch`` (the publisher's session: a
random id drawn when it starts, so a restart is a new epoch), ``seq`` (per-publisher counter
from 0 within its epoch) and ``t_ns`` (publisher's wall clock, ns since the Unix epoch).
Sample arrays travel as a map
``{"dtype": "<f8", "shape": [...], "data": <raw little-endian bytes, C order>}``, never as lists
of floats. ``docs/wire-format.md`` describes the same bytes for writers in other languages.

:meth:`Message.encode` sends numpy scalars as plain ints and floats, float64 and float32 arrays
as they are and integer arrays as float64 (exact up to 2⁵³); an array of any other dtype (bool,
complex, float16, object, …) is refused with :class:`TypeError`. A field can name its wire dtype
in its metadata (``field(metadata={"wire_dtype": "<f4"})``, as ``TfdFrame.image`` does); the
receiver always gets float64.

A message that names a revolution of the sensor node's clock (``rev``, ``apply_from_rev``) of
the control path also names the stream it counts in: ``stream_epoch``, the ``epoch`` of the
sensor stream (the ``sample_block`` headers) whose revolutions they are, 0 for none (the
start-up handshake before any block, or a sender older than the field), because a restarted
sensor node counts its revolutions from 0 again (ARCHITECTURE.md, Timing model).

Every number is range-checked so that nothing that passes the decoder can overflow a consumer:
integers fit int64 (SQLite), sample indices stay below ``MAX_SAMPLE_INDEX`` = 2⁴⁸ so a block's
revolution is below 2⁴⁴, and every ``rev`` field is at most ``MAX_REV`` = 2⁴⁵ (room for a
consumer's look-ahead; exact in float64); forces are at most ``MAX_FORCE_N``.

Exceptions (all subclasses of :class:`MessageError`, which carries a short ``reason`` used as a
counter key)::

    MessageError
    ├── MalformedMessage   not msgpack, not a map, or trailing bytes
    ├── SchemaMismatch     wrong ``type`` or ``v``, missing or unknown field, wrong field type
    └── InvalidValue       non-finite number, wrong array shape or dtype, value out of range
        └── WrongRig       the body's ``rig`` is not the rig of the key it came on

``decode(data, cls, key=...)`` never raises anything else, whatever the bytes.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import re
import secrets
import time
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, TypeVar, get_type_hints

import msgpack
import numpy as np
from numpy.typing import NDArray

from meshguard.common.arrays import FloatArray
from meshguard.common.errors import MeshGuardError
from meshguard.common.wire import keys

SCHEMA_VERSION = 2
SEVERITY_RANK = {"info": 0, "warning": 1, "alarm": 2}  # Alert.severity, least to most
MAX_INT64 = 2**63 - 1  # every counter, seq, epoch and t_ns: fits int64 (SQLite, numpy)
MAX_SAMPLE_INDEX = 2**48  # sample indices (a block's revolution < 2**44)
MAX_REV = 2**45  # every revolution field
MAX_CHANNELS = 16  # rows of a sample block
MAX_FORCE_N = 1e7  # any force or force amplitude on the wire (config.allocator.max_force_n ≤ this)
Mode = Literal["off", "fixed", "adaptive", "identify", "safe"]
Severity = Literal["info", "warning", "alarm"]
AlertKind = Literal["tooth_fault", "control_diverged", "sensor_gap", "actuator_saturation",
                    "watchdog", "indicator_excursion", "store_failed", "sensor_conflict"]
Kernel = Literal["wvd", "pwvd", "spwvd", "choi_williams", "swt"]
Signal = Literal["torsional", "residual"]
Source = Literal["plant", "daq"]
Mounting = Literal["gear_tangential", "housing"]
MAX_ARRAY_BYTES = 64 * 1024 * 1024
MAX_ARRAY_DIM = 2**31  # bound on the product of an array's non-zero dimensions
HEADER_KEYS = ("type", "v")  # written by encode(); no message field may be named so
_RIG = re.compile(r"[a-z0-9-]{1,32}")  # keys.check_rig without the '*' wildcard
M = TypeVar("M", bound="Message")


class MessageError(MeshGuardError, ValueError):
    """A message that cannot be accepted; ``reason`` names the kind for counting."""

    reason = "invalid"


class MalformedMessage(MessageError):
    reason = "malformed"


class SchemaMismatch(MessageError):
    reason = "schema"


class InvalidValue(MessageError):
    reason = "value"


class WrongRig(InvalidValue):
    reason = "rig"


def now_ns() -> int:
    return time.time_ns()


def new_epoch() -> int:
    """A fresh publisher epoch: a random id in [1, 2⁶³ − 1]."""
    return 1 + secrets.randbelow(MAX_INT64)


@functools.cache
def process_epoch() -> int:
    """This process's epoch, drawn on first use: the default ``epoch`` of a message."""
    return new_epoch()


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise InvalidValue(f"{name} = {value!r} is not finite")


def _range(name: str, value: float, lo: float, hi: float) -> None:
    _finite(name, value)
    if not lo <= value <= hi:
        raise InvalidValue(f"{name} = {value!r} outside [{lo}, {hi}]")


def _int_range(name: str, value: int, lo: int, hi: int) -> None:
    if not lo <= value <= hi:
        raise InvalidValue(f"{name} = {value!r} outside [{lo}, {hi}]")


def _counters(msg: object, *names: str) -> None:
    for name in names:
        _int_range(name, getattr(msg, name), 0, MAX_INT64)


def _rev(name: str, value: int) -> None:
    _int_range(name, value, 0, MAX_REV)


def _finite_values(name: str, values: dict[str, float]) -> None:
    for key, value in values.items():
        _finite(f"{name}[{key}]", value)


def _bounded_array(name: str, arr: FloatArray, limit: float) -> None:
    if np.max(np.abs(arr), initial=0.0) > limit:
        raise InvalidValue(f"{name} exceeds {limit:g}")


def _orders(orders: tuple[int, ...]) -> None:
    if not 1 <= len(orders) <= 64 or not all(
            isinstance(o, int) and not isinstance(o, bool) and 1 <= o <= 32768 for o in orders):
        raise InvalidValue(f"orders = {orders!r}: 1–64 integers in [1, 32768]")
    if len(set(orders)) != len(orders):
        raise InvalidValue(f"orders = {orders!r} repeat an order")


def _per_order(msg: object, names: tuple[str, ...], limit: float) -> None:
    """Every array in ``names`` is 1-D, finite, one value per ``msg.orders``, |·| ≤ limit."""
    n = len(msg.orders)  # type: ignore[attr-defined]
    for name in names:
        arr = getattr(msg, name)
        _array_shape(name, arr, 1)
        if arr.shape != (n,):
            raise InvalidValue(f"{name} shape {arr.shape} does not match orders")
        _bounded_array(name, arr, limit)


def bounded_force(force: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """``force`` (complex amplitudes, N) with real and imaginary parts clipped to
    ±``MAX_FORCE_N``, so a command computed from any accepted input can be sent."""
    return (np.clip(force.real, -MAX_FORCE_N, MAX_FORCE_N)
            + 1j * np.clip(force.imag, -MAX_FORCE_N, MAX_FORCE_N))


def _array_shape(name: str, arr: FloatArray, ndim: int) -> None:
    if arr.ndim != ndim:
        raise InvalidValue(f"{name} has {arr.ndim} dimensions, expected {ndim}")
    if not np.all(np.isfinite(arr)):
        raise InvalidValue(f"{name} contains non-finite values")


_ARRAY_DTYPES = {"<f8": np.float64, "<f4": np.float32}


def _sendable_array(name: str, arr: NDArray[Any]) -> NDArray[Any]:
    """``arr`` if its dtype can be sent (float64, float32), integers as float64, else TypeError."""
    kind, size = arr.dtype.kind, arr.dtype.itemsize
    if kind == "f" and size in (4, 8):
        return arr
    if kind in "iu":
        return arr.astype(np.float64)
    raise TypeError(f"{name}: cannot send an array of dtype {arr.dtype}; only float64 and "
                    f"float32 travel (integer arrays are sent as float64)")


def encode_array(arr: NDArray[Any], dtype: str | None = None) -> dict[str, Any]:
    """The wire map of ``arr``: little-endian, C order, as ``dtype`` (``"<f8"``/``"<f4"``)
    or, by default, as its own float width. TypeError for a dtype that cannot be sent."""
    a = _sendable_array("array", arr)
    wire = np.dtype(dtype) if dtype is not None else a.dtype.newbyteorder("<")
    if wire.str not in _ARRAY_DTYPES:
        raise TypeError(f"wire dtype {wire.str!r} not one of {sorted(_ARRAY_DTYPES)}")
    a = np.ascontiguousarray(a, dtype=wire)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(name: str, obj: Any) -> FloatArray:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise SchemaMismatch(f"{name}: expected an array map with dtype, shape, data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in _ARRAY_DTYPES:
        raise InvalidValue(f"{name}: dtype {dtype!r} not one of {sorted(_ARRAY_DTYPES)}")
    if (not isinstance(shape, list) or not 1 <= len(shape) <= 4
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                       for s in shape)
            or math.prod(s for s in shape if s) > MAX_ARRAY_DIM):
        raise InvalidValue(f"{name}: bad shape {shape!r} (1–4 ints ≥ 0, the product of the "
                           f"non-zero ones ≤ 2**31)")
    if not isinstance(data, bytes):
        raise SchemaMismatch(f"{name}: data must be bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if expected != len(data) or expected > MAX_ARRAY_BYTES:
        raise InvalidValue(f"{name}: {len(data)} bytes do not match shape {shape} of {dtype}")
    wire = np.frombuffer(data, dtype=dtype).reshape(shape)
    if not np.all(np.isfinite(wire)):  # in the wire dtype: a cast of a signalling NaN warns
        raise InvalidValue(f"{name} contains non-finite values")
    return wire.astype(np.float64)


@dataclass(frozen=True, kw_only=True)
class Message:
    """Header common to every message. Subclasses set ``TYPE`` and validate in ``check``."""

    TYPE: ClassVar[str] = ""
    rig: str
    epoch: int = field(default_factory=process_epoch)
    seq: int
    t_ns: int = field(default_factory=now_ns)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        clash = set(inspect.get_annotations(cls)) & set(HEADER_KEYS)
        if clash:
            raise TypeError(f"{cls.__name__}: field(s) {sorted(clash)} would overwrite the "
                            f"header keys {HEADER_KEYS}; choose another name")

    def check(self) -> None:
        """Raise :class:`InvalidValue` if a field is out of range (subclasses extend)."""
        if not isinstance(self.rig, str) or not _RIG.fullmatch(self.rig):
            raise InvalidValue(f"rig = {self.rig!r} must match [a-z0-9-]{{1,32}}")
        _int_range("epoch", self.epoch, 1, MAX_INT64)
        _counters(self, "seq", "t_ns")

    def encode(self) -> bytes:
        """msgpack bytes of this message, after :meth:`check` (InvalidValue) on the values as
        they will be sent; TypeError for an array whose dtype cannot be sent."""
        fields = _schema(type(self)).fields
        values = {f.name: _plain(f.name, getattr(self, f.name)) for f in fields}
        changed = {name: value for name, value in values.items()
                   if value is not getattr(self, name)}
        (dataclasses.replace(self, **changed) if changed else self).check()
        body: dict[str, Any] = {"type": self.TYPE, "v": SCHEMA_VERSION}
        for f in fields:
            value = values[f.name]
            body[f.name] = (encode_array(value, f.metadata.get("wire_dtype"))
                            if isinstance(value, np.ndarray) else value)
        packed: bytes = msgpack.packb(body, use_bin_type=True)
        return packed


def _plain(name: str, value: Any) -> Any:
    """``value`` with numpy scalars made Python scalars (also inside dicts, tuples and lists)
    and arrays checked for a sendable dtype (integer arrays become float64)."""
    if isinstance(value, np.ndarray):
        return _sendable_array(name, value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        items = {k: _plain(name, v) for k, v in value.items()}
        return value if all(items[k] is v for k, v in value.items()) else items
    if isinstance(value, (tuple, list)):
        seq = [_plain(name, v) for v in value]
        return value if all(a is b for a, b in zip(seq, value, strict=True)) else type(value)(seq)
    return value


def _check_field(cls_name: str, name: str, value: Any, hint: Any) -> Any:
    """Type-check one decoded field against its annotation; return the Python value."""
    origin = getattr(hint, "__origin__", None)
    text = str(hint)
    if hint is np.ndarray or "ndarray" in text:
        return decode_array(name, value)
    if origin is Literal:
        if not isinstance(value, str):
            raise SchemaMismatch(f"{cls_name}.{name}: {type(value).__name__} is not str")
        if value not in typing.get_args(hint):
            raise InvalidValue(f"{name} = {value!r}: one of {list(typing.get_args(hint))}")
        return value
    if hint is bool:
        ok = isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif hint is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif hint is str:
        ok = isinstance(value, str)
    elif origin is dict:
        ok = isinstance(value, dict) and all(
            isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
            for k, v in value.items())
        value = {k: float(v) for k, v in value.items()} if ok else value
    elif origin is tuple or origin is list:
        ok = isinstance(value, (list, tuple))
        value = tuple(value) if ok else value
    elif "None" in text:  # Optional scalars: float | None, int | None, ...
        inner = [a for a in hint.__args__ if a is not type(None)]
        return None if value is None else _check_field(cls_name, name, value, inner[0])
    else:  # pragma: no cover - a new annotation without a checker
        raise TypeError(f"{cls_name}.{name}: no decoder for {hint}")
    if not ok:
        raise SchemaMismatch(f"{cls_name}.{name}: {type(value).__name__} is not {text}")
    return value


def _unpack(data: bytes) -> dict[str, Any]:
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise MalformedMessage(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(obj, dict):
        raise MalformedMessage(f"top level is {type(obj).__name__}, expected a map")
    return obj


def decode(data: bytes, cls: type[M], *, key: str | None = None) -> M:
    """Decode and validate bytes as a ``cls`` message, raising only :class:`MessageError`.
    With ``key`` (the zenoh key it came on) the body's ``rig`` must be the key's rig
    (:class:`WrongRig`)."""
    return from_map(_unpack(data), cls, key=key)


def check_rig(msg: Message, key: str) -> None:
    """:class:`WrongRig` unless ``key`` is ``meshguard/<msg.rig>/...``."""
    try:
        rig, _ = keys.parse(key)
    except ValueError as exc:
        raise WrongRig(str(exc)) from None
    if rig != msg.rig:
        raise WrongRig(f"rig = {msg.rig!r} in a message on {key!r} (rig {rig!r})")


@dataclass(frozen=True)
class _Schema:
    fields: tuple[dataclasses.Field[Any], ...]
    hints: dict[str, Any]
    names: frozenset[str]
    required: frozenset[str]  # fields without a default, and the header's epoch and t_ns


_SCHEMAS: dict[type, _Schema] = {}


def _schema(cls: type[Message]) -> _Schema:
    """A message class's fields and type hints, computed once (they cost more than a decode)."""
    if cls not in _SCHEMAS:
        fields = dataclasses.fields(cls)
        required = {f.name for f in fields if f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING}
        _SCHEMAS[cls] = _Schema(fields, get_type_hints(cls), frozenset(f.name for f in fields),
                                frozenset(required | {"t_ns", "epoch"}))
    return _SCHEMAS[cls]


def from_map(obj: dict[str, Any], cls: type[M], *, key: str | None = None) -> M:
    """Validate a decoded map as a ``cls`` message (from ``key``, if given: see decode)."""
    if not isinstance(obj.get("type"), str) or obj["type"] != cls.TYPE:
        raise SchemaMismatch(f"type = {obj.get('type')!r}, expected {cls.TYPE!r}")
    v = obj.get("v")
    if not isinstance(v, int) or isinstance(v, bool) or v != SCHEMA_VERSION:
        raise SchemaMismatch(f"schema version v = {v!r}, expected the int {SCHEMA_VERSION}")
    schema = _schema(cls)
    hints, names = schema.hints, schema.names
    unknown = set(obj) - names - set(HEADER_KEYS)
    if unknown:
        raise SchemaMismatch(f"{cls.TYPE}: unknown field(s) {sorted(map(str, unknown))}")
    missing = schema.required - set(obj)
    if missing:
        raise SchemaMismatch(f"{cls.TYPE}: missing field(s) {sorted(missing)}")
    kwargs = {name: _check_field(cls.TYPE, name, obj[name], hints[name])
              for name in names if name in obj}
    try:
        msg = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise SchemaMismatch(f"{cls.TYPE}: {exc}") from None
    msg.check()
    if key is not None:
        check_rig(msg, key)
    return msg


# ---------------------------------------------------------------------------------------------
# Message types, one per topic (ARCHITECTURE.md); keys in common/wire/keys.py.


@dataclass(frozen=True, kw_only=True)
class SampleBlock(Message):
    """``sensor/accel``: B consecutive samples of C channels (1 ≤ C ≤ 16), in the units and
    mountings that the sensor node's :class:`SensorInfo` gives for each row.

    ``samples`` has shape (C, B). For the plant (and the report) the rows are the three
    tangential accelerometers on the gear (m/s²), row i at angle θ − 2πi/3. Sample j of the
    block has global index ``first_index + j`` and shaft angle
    ``angle_rad + 2π j / samples_per_rev``.
    """

    TYPE: ClassVar[str] = "sample_block"
    first_index: int
    fs_hz: float
    samples_per_rev: int
    angle_rad: float
    samples: FloatArray

    def check(self) -> None:
        super().check()
        _range("fs_hz", self.fs_hz, 1.0, 1e7)
        _range("samples_per_rev", self.samples_per_rev, 16, 65536)
        _range("angle_rad", self.angle_rad, -1e12, 1e12)
        _array_shape("samples", self.samples, 2)
        channels, n = self.samples.shape
        if not 1 <= channels <= MAX_CHANNELS or not 1 <= n <= 65536:
            raise InvalidValue(f"samples shape {self.samples.shape}, expected "
                               f"(1…{MAX_CHANNELS}, 1…65536)")
        _int_range("first_index", self.first_index, 0, MAX_SAMPLE_INDEX - n)
        _bounded_array("samples", self.samples, 1e7)

    @property
    def n(self) -> int:
        return int(self.samples.shape[1])

    @property
    def channels(self) -> int:
        return int(self.samples.shape[0])

    @property
    def rev(self) -> int:
        return self.first_index // self.samples_per_rev


@dataclass(frozen=True, kw_only=True)
class SensorInfo(Message):
    """Reply to a ``sensor/info`` query: what the sensor node is, how it samples, and what
    each row of its sample blocks is.

    Per channel (row) c, in the parallel fields ``channel_*``: its name, its mounting
    (``gear_tangential``: tangential on the gear at ``channel_angle_deg`` of shaft angle from
    sensor 0, as the report's three; ``housing``: on the gearbox housing, the angle then its
    position around the shaft), the unit of its samples and its sensitivity (V per unit;
    informational, the samples are already in the unit; 0 for a simulated sensor).
    """

    TYPE: ClassVar[str] = "sensor_info"
    source: Source
    fs_hz: float
    samples_per_rev: int
    block_samples: int
    sensor_radius_m: float
    actuator_radius_m: float
    pitch_radius_m: float
    pressure_angle_deg: float
    gravity_m_per_s2: float
    teeth: int
    speed_rpm: float
    next_index: int  # index of the next sample to be published
    channel_names: tuple[str, ...]
    channel_mountings: tuple[Mounting, ...]
    channel_angles_deg: FloatArray
    channel_units: tuple[str, ...]
    channel_sensitivities: FloatArray
    late_drives: int = 0  # drives that arrived after their revolution had started
    rejected: int = 0  # drives rejected by validation
    lockstep_timeouts: int = 0

    def check(self) -> None:
        super().check()
        _range("fs_hz", self.fs_hz, 1.0, 1e7)
        _range("samples_per_rev", self.samples_per_rev, 16, 65536)
        _range("block_samples", self.block_samples, 1, 65536)
        for name in ("sensor_radius_m", "actuator_radius_m", "pitch_radius_m"):
            _range(name, getattr(self, name), 1e-3, 10.0)
        _range("pressure_angle_deg", self.pressure_angle_deg, 0.0, 45.0)
        _range("gravity_m_per_s2", self.gravity_m_per_s2, 0.0, 100.0)
        _int_range("teeth", self.teeth, 1, 10000)
        _range("speed_rpm", self.speed_rpm, 0.0, 60000.0)
        _int_range("next_index", self.next_index, 0, MAX_SAMPLE_INDEX)
        _counters(self, "late_drives", "rejected", "lockstep_timeouts")
        self._check_channels()

    def _check_channels(self) -> None:
        c = len(self.channel_names)
        if not 1 <= c <= MAX_CHANNELS:
            raise InvalidValue(f"{c} channels, expected 1…{MAX_CHANNELS}")
        texts = {"channel_names": self.channel_names, "channel_units": self.channel_units}
        for name, values in texts.items():
            if not all(isinstance(v, str) and 1 <= len(v) <= 32 for v in values):
                raise InvalidValue(f"{name} = {values!r}: strings of 1–32 characters")
        if len(set(self.channel_names)) != c:
            raise InvalidValue(f"channel_names = {self.channel_names!r} repeat a name")
        mountings = typing.get_args(Mounting)
        if not all(isinstance(v, str) and v in mountings for v in self.channel_mountings):
            raise InvalidValue(f"channel_mountings = {self.channel_mountings!r}: each one of "
                               f"{list(mountings)}")
        for name in ("channel_angles_deg", "channel_sensitivities"):
            _array_shape(name, getattr(self, name), 1)
        if not (len(self.channel_mountings) == len(self.channel_units) == c
                == self.channel_angles_deg.shape[0] == self.channel_sensitivities.shape[0]):
            raise InvalidValue("the channel_* fields do not all have one entry per channel")
        if np.any(self.channel_angles_deg < 0) or np.any(self.channel_angles_deg >= 360):
            raise InvalidValue("channel_angles_deg outside [0, 360)")
        if np.any(self.channel_sensitivities < 0) or np.any(self.channel_sensitivities > 1e6):
            raise InvalidValue("channel_sensitivities outside [0, 1e6]")

    @property
    def tangential_rows(self) -> tuple[int, ...]:
        """Rows mounted ``gear_tangential``, in order."""
        return tuple(i for i, m in enumerate(self.channel_mountings) if m == "gear_tangential")


@dataclass(frozen=True, kw_only=True)
class ActuatorDrive(Message):
    """``actuator/drive``: the three actuator forces (N) for every sample of revolution ``rev``.

    ``forces`` has shape (3, samples_per_rev); the sensor node holds sample k for one sample
    period from the revolution's k-th sample. ``watchdog`` marks safe-state drives (ramp to
    zero, then zero); ``clipped`` marks drives limited by force or slew limits;
    ``stream_epoch`` is the sensor stream whose revolution ``rev`` is (0: none yet).
    """

    TYPE: ClassVar[str] = "actuator_drive"
    rev: int
    forces: FloatArray
    command_seq: int  # seq of the control command this drive realises, −1 for none
    watchdog: bool = False
    clipped: bool = False
    stream_epoch: int = 0

    def check(self) -> None:
        super().check()
        _rev("rev", self.rev)
        _int_range("command_seq", self.command_seq, -1, MAX_INT64)
        _counters(self, "stream_epoch")
        _array_shape("forces", self.forces, 2)
        if self.forces.shape[0] != 3 or not 16 <= self.forces.shape[1] <= 65536:
            raise InvalidValue(f"forces shape {self.forces.shape}, expected (3, spr)")
        _bounded_array("forces", self.forces, MAX_FORCE_N)


@dataclass(frozen=True, kw_only=True)
class ControlCommand(Message):
    """``control/command``: the secondary force ΔF(θ) = Σ w_n cos nθ + v_n sin nθ (N) to apply
    from revolution ``apply_from_rev`` on (eq. 4.4, one term per controlled order) of the
    sensor stream ``stream_epoch`` (0: the stream that is, or will be, running: the start-up
    handshake). The arrays are named ``w_n``/``v_n`` because ``v`` is the header's schema
    version."""

    TYPE: ClassVar[str] = "control_command"
    apply_from_rev: int
    orders: tuple[int, ...]
    w_n: FloatArray  # (n_orders,) in-phase amplitudes, N
    v_n: FloatArray  # (n_orders,) quadrature amplitudes, N
    mode: Mode
    stream_epoch: int = 0

    def check(self) -> None:
        super().check()
        _rev("apply_from_rev", self.apply_from_rev)
        _counters(self, "stream_epoch")
        _orders(self.orders)
        _per_order(self, ("w_n", "v_n"), MAX_FORCE_N)


@dataclass(frozen=True, kw_only=True)
class ControllerState(Message):
    """``control/state`` from the controller, once per revolution ``rev``.

    Per-order arrays as in :class:`ControlCommand`: entry i belongs to ``orders[i]``.
    ``cost`` is the mean-square torsional (mesh) acceleration error over the revolution,
    (m/s²)² (eq. 4.1); ``error_amplitude`` in m/s²; ``command_w``/``command_v`` in N;
    ``path_re``/``path_im`` the secondary-path estimate in (m/s²)/N. ``rev`` counts in the
    sensor stream ``stream_epoch``. ``sensor_conflict``: two sensor streams are live on the
    rig's ``sensor/accel`` at once (common/wire/stream_clock.py), so the command is zero
    (mode ``safe``) until one is left.
    """

    TYPE: ClassVar[str] = "controller_state"
    rev: int
    mode: Mode
    cost: float
    orders: tuple[int, ...]
    error_amplitude: FloatArray
    command_w: FloatArray
    command_v: FloatArray
    path_re: FloatArray
    path_im: FloatArray
    late: int
    rejected: int
    gaps: int
    clipped: bool
    watchdog: bool
    diverged: bool
    sensor_conflict: bool = False
    stream_epoch: int = 0

    def check(self) -> None:
        super().check()
        _rev("rev", self.rev)
        _range("cost", self.cost, 0.0, 1e300)
        _orders(self.orders)
        _per_order(self, ("command_w", "command_v"), MAX_FORCE_N)
        _per_order(self, ("error_amplitude", "path_re", "path_im"), 1e300)
        _counters(self, "late", "rejected", "gaps", "stream_epoch")


@dataclass(frozen=True, kw_only=True)
class AllocatorState(Message):
    """``control/state`` from the allocator, once per drive it publishes (for revolution
    ``rev`` of the sensor stream ``stream_epoch``). ``sensor_conflict``: two sensor streams
    are live at once, so the drive is zero until one is left."""

    TYPE: ClassVar[str] = "allocator_state"
    rev: int
    peak_force_n: float
    max_residual: float  # worst |A F + ΔF R| over the revolution (eqs 3.1–3.3), N and N·m
    clipped: bool
    watchdog: bool
    rejected: int
    stale: int
    sensor_conflict: bool = False
    stream_epoch: int = 0

    def check(self) -> None:
        super().check()
        _rev("rev", self.rev)
        _range("peak_force_n", self.peak_force_n, 0.0, MAX_FORCE_N)
        _range("max_residual", self.max_residual, 0.0, 1e300)
        _counters(self, "rejected", "stale", "stream_epoch")


@dataclass(frozen=True, kw_only=True)
class Alert(Message):
    """``monitor/alerts``: one alert. ``id`` is unique per rig, across restarts too (it
    carries the monitor's epoch)."""

    TYPE: ClassVar[str] = "alert"
    id: str
    kind: AlertKind
    severity: Severity
    rev: int
    message: str
    evidence: dict[str, float]
    angle_deg: float | None = None
    angle_span_deg: tuple[float, ...] | None = None
    tooth: int | None = None
    cleared: bool = False

    def check(self) -> None:
        super().check()
        if not 1 <= len(self.id) <= 256:
            raise InvalidValue(f"id of {len(self.id)} characters, expected 1–256")
        _rev("rev", self.rev)
        _finite_values("evidence", self.evidence)
        if self.angle_deg is not None:
            _range("angle_deg", self.angle_deg, 0.0, 360.0)
        if self.angle_span_deg is not None and (
                len(self.angle_span_deg) != 2
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                           and math.isfinite(a) for a in self.angle_span_deg)):
            raise InvalidValue(f"angle_span_deg = {self.angle_span_deg!r}: two finite numbers")
        if self.tooth is not None:
            _int_range("tooth", self.tooth, 0, 9999)


@dataclass(frozen=True, kw_only=True)
class Metrics(Message):
    """``monitor/metrics``: condition indicators of revolution ``rev`` (dimensionless unless the
    name carries a unit).

    Every value must be finite. An indicator that is undefined for this revolution (a ratio
    with a zero denominator, which :mod:`meshguard.common.dsp.gear_metrics` returns as NaN) is left
    out of ``values``, never sent as NaN.
    """

    TYPE: ClassVar[str] = "metrics"
    rev: int
    values: dict[str, float]

    def check(self) -> None:
        super().check()
        _rev("rev", self.rev)
        _finite_values("values", self.values)


MAX_HEALTH_COUNTERS = 128
_COUNTER_NAME = re.compile(r"[a-z0-9_./-]{1,64}")


@dataclass(frozen=True, kw_only=True)
class Health(Message):
    """The reply to a ``health/<service>`` query: how one service process is doing.

    ``counters`` maps a name (``[a-z0-9_./-]{1,64}``, at most 128 of them) to a count since
    the process started: a whole number in [0, 2⁶³ − 1], sent as a msgpack int and decoded as
    a float like every map value (common/wire/health.py names them). ``last_error`` is the text
    (≤ 512 characters) of the last warning or error the process logged or the last message
    it rejected, ``last_error_t_ns`` its wall-clock time (ns since the Unix epoch); nil when
    there was none.
    """

    TYPE: ClassVar[str] = "health"
    service: str
    pid: int
    uptime_s: float
    counters: dict[str, float]
    last_error: str | None = None
    last_error_t_ns: int | None = None

    def check(self) -> None:
        super().check()
        if not _RIG.fullmatch(self.service):
            raise InvalidValue(f"service = {self.service!r} must match [a-z0-9-]{{1,32}}")
        _int_range("pid", self.pid, 1, 2**31 - 1)
        _range("uptime_s", self.uptime_s, 0.0, 1e10)
        if len(self.counters) > MAX_HEALTH_COUNTERS:
            raise InvalidValue(f"{len(self.counters)} counters, at most {MAX_HEALTH_COUNTERS}")
        _finite_values("counters", self.counters)
        for name, value in self.counters.items():
            if not _COUNTER_NAME.fullmatch(name):
                raise InvalidValue(f"counter name {name!r} must match [a-z0-9_./-]{{1,64}}")
            if value != int(value) or not 0 <= value <= MAX_INT64:
                raise InvalidValue(f"counters[{name}] = {value!r}: a whole number in "
                                   f"[0, 2**63 - 1]")
        if self.last_error is not None and len(self.last_error) > 512:
            raise InvalidValue(f"last_error of {len(self.last_error)} characters, at most 512")
        if self.last_error_t_ns is not None:
            _int_range("last_error_t_ns", self.last_error_t_ns, 0, MAX_INT64)


@dataclass(frozen=True, kw_only=True)
class TfdFrame(Message):
    """``monitor/tfd``: a decimated time-frequency image of revolution ``rev``.

    ``image`` (n_orders, n_angles), 1 ≤ n_orders, n_angles ≤ 4096, dB re the frame's maximum
    (≤ 0), rows at shaft orders ``order_max·i/(n_orders)``, columns at shaft angles
    ``360·j/n_angles`` degrees from the revolution's start. It is sent as float32 whatever its
    dtype here (so its values must fit a float32) and decoded as float64.
    """

    TYPE: ClassVar[str] = "tfd_frame"
    rev: int
    kernel: Kernel
    signal: Signal
    order_max: float
    image: FloatArray = field(metadata={"wire_dtype": "<f4"})

    def check(self) -> None:
        super().check()
        _rev("rev", self.rev)
        _range("order_max", self.order_max, 1e-6, 1e6)
        _array_shape("image", self.image, 2)
        if not all(1 <= n <= 4096 for n in self.image.shape):
            raise InvalidValue(f"image shape {self.image.shape}, expected (1…4096, 1…4096)")
        if np.max(np.abs(self.image)) > np.finfo(np.float32).max:
            raise InvalidValue("image exceeds the float32 range it is sent in")


def tangential_channels(count: int = 3, rows: Sequence[int] | None = None) -> dict[str, Any]:
    """The ``channel_*`` fields of :class:`SensorInfo` for ``count`` tangential accelerometers
    on the gear, sensor i at θ − 2πi/count (the report's three: 0°, 240°, 120°), in m/s²;
    ``rows``: only those sensors, in that order (default: all)."""
    rows = list(range(count)) if rows is None else list(rows)
    angles = (-360.0 * np.arange(count) / count) % 360.0
    return {"channel_names": tuple(f"accel{i}" for i in rows),
            "channel_mountings": ("gear_tangential",) * len(rows),
            "channel_angles_deg": angles[rows],
            "channel_units": ("m/s^2",) * len(rows),
            "channel_sensitivities": np.zeros(len(rows))}


MESSAGE_TYPES: tuple[type[Message], ...] = (
    SampleBlock, SensorInfo, ActuatorDrive, ControlCommand, ControllerState, AllocatorState,
    Alert, Metrics, TfdFrame, Health,
)
BY_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}


def decode_any(data: bytes, *, key: str | None = None) -> Message:
    """Decode a message of any known type (dispatch on its ``type`` field)."""
    obj = _unpack(data)
    name = obj.get("type")
    cls = BY_TYPE.get(name) if isinstance(name, str) else None
    if cls is None:
        raise SchemaMismatch(f"unknown message type {obj.get('type')!r}")
    return from_map(obj, cls, key=key)
