"""MeshGuard run files (``meshguard record``): MCAP with one channel per zenoh key.

Layout. Every message the recorder received is one MCAP message on the channel named by its
zenoh key (``meshguard/<rig>/sensor/accel``, ...), message encoding ``msgpack``, its data the
exact payload bytes, ``log_time`` the receive time (ns since the epoch, wall clock),
``publish_time`` the message's own ``t_ns`` when it decodes, ``sequence`` its ``seq``. What
the recorder could not record is written down, never hidden: each gap is a JSON message on
the channel :data:`GAPS_CHANNEL` (``{"key", "type", "kind", "expected", "got", "missing"}``,
``kind`` one of :data:`GAP_KINDS`), and the run's counters go into the MCAP metadata record
:data:`SUMMARY_METADATA` when the recorder stops.

:class:`GapTracker` is the pure bookkeeping (state in the object, no I/O);
:func:`read_run` reads a run file back, raising :class:`RunFileError` with one line for an
empty, truncated or foreign file. The recorder also asks the sensor node's ``sensor/info``
when a sensor stream starts and records the answer on ``meshguard/<rig>/sensor/info``, so a
replay knows what each row is (:func:`recorded_info`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from meshguard.common.errors import MeshGuardError
from meshguard.common.wire.messages import Message, MessageError, SampleBlock, SensorInfo, decode

__all__ = [
    "GAPS_CHANNEL",
    "GAP_KINDS",
    "MESSAGE_ENCODING",
    "SUMMARY_METADATA",
    "Gap",
    "GapTracker",
    "RunFileError",
    "RunMessage",
    "read_run",
    "recorded_info",
    "sample_stream",
]

MESSAGE_ENCODING = "msgpack"
GAPS_CHANNEL = "meshguard/gaps"
SUMMARY_METADATA = "meshguard.record"
GapKind = Literal["seq", "sample_index", "queue_overflow"]
GAP_KINDS: tuple[GapKind, ...] = ("seq", "sample_index", "queue_overflow")


class RunFileError(MeshGuardError, ValueError):
    """A run file that cannot be read: missing, empty, truncated, or not MCAP."""


@dataclass(frozen=True)
class Gap:
    """Something missing from a stream (``key`` + message ``type``).

    ``expected``/``got``: the ``seq`` (kind ``seq``) or the sample index (kind
    ``sample_index``) the next message should have had and the one it had; ``missing`` how
    many messages (``seq``, ``queue_overflow``) or samples (``sample_index``) are absent.
    ``queue_overflow``: messages the recorder's own queue dropped (``key`` is ``"*"``).
    """

    key: str
    type: str
    kind: GapKind
    expected: int
    got: int
    missing: int


@dataclass
class GapTracker:
    """Per-stream continuity of ``seq`` and, for sample blocks, of the sample index.

    A ``seq`` of 0 after a higher one is a publisher restart (no gap, the index check starts
    over); a ``seq`` not above the last is a repeat (counted, not a gap).
    """

    last_seq: dict[str, int] = field(default_factory=dict)
    next_index: dict[str, int] = field(default_factory=dict)
    repeats: int = 0

    def observe(self, key: str, msg: Message) -> list[Gap]:
        """The gaps ``msg`` (received on ``key``) reveals; updates the state."""
        stream = f"{key}#{msg.TYPE}"
        gaps: list[Gap] = []
        last = self.last_seq.get(stream)
        if last is not None and msg.seq == 0 < last:
            self.next_index.pop(stream, None)
        elif last is not None and msg.seq <= last:
            self.repeats += 1
            return gaps
        elif last is not None and msg.seq > last + 1:
            gaps.append(Gap(key, msg.TYPE, "seq", last + 1, msg.seq, msg.seq - last - 1))
        self.last_seq[stream] = msg.seq
        if isinstance(msg, SampleBlock):
            expected = self.next_index.get(stream)
            if expected is not None and msg.first_index != expected:
                gaps.append(Gap(key, msg.TYPE, "sample_index", expected, msg.first_index,
                                msg.first_index - expected))
            self.next_index[stream] = msg.first_index + msg.n
        return gaps


@dataclass(frozen=True)
class RunMessage:
    """One recorded message: channel (zenoh key), receive time (ns) and the payload bytes."""

    key: str
    log_time_ns: int
    data: bytes


def read_run(path: str | Path) -> Iterator[RunMessage]:
    """Every message of a run file in log-time order (gaps channel included).

    Raises :class:`RunFileError` (one line) if the file is missing, empty, truncated or not
    MCAP -- possibly after some messages, for a file cut in the middle.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    try:
        stream = path.open("rb")
    except OSError as exc:
        raise RunFileError(f"{path}: cannot open ({exc.strerror})") from None
    with stream:
        if path.stat().st_size == 0:
            raise RunFileError(f"{path}: empty file, not an MCAP run file")
        try:
            reader = make_reader(stream)
            for _, channel, message in reader.iter_messages(log_time_order=True):
                yield RunMessage(channel.topic, message.log_time, message.data)
        except (McapError, EOFError, ValueError, KeyError, OSError) as exc:
            raise RunFileError(f"{path}: not a complete MCAP file ({type(exc).__name__}: "
                               f"{exc}); was the recorder killed before it stopped?") from None


def sample_stream(path: str | Path, *, topic: str = "sensor/accel"
                  ) -> tuple[NDArray[np.float64], float]:
    """The recorded sample blocks of ``meshguard/<rig>/<topic>`` concatenated, (C, N), and
    their ``fs_hz``, from the first whole revolution (so sample 0 is at shaft angle 0 mod
    2π). :class:`RunFileError` on a gap in the sample index, more than one rig, or
    blocks that disagree in rows or rate -- never a silent shift."""
    blocks: list[SampleBlock] = []
    keys: set[str] = set()
    for m in read_run(path):
        if m.key.count("/") < 2 or m.key.split("/", 2)[2] != topic:
            continue
        try:
            block = decode(m.data, SampleBlock)
        except MessageError:
            continue  # recorded as received; not part of the stream
        if blocks and block.first_index != blocks[-1].first_index + blocks[-1].n:
            raise RunFileError(f"{path}: {m.key} jumps from sample "
                               f"{blocks[-1].first_index + blocks[-1].n} to "
                               f"{block.first_index} (a recorded gap): cut the replay there")
        keys.add(m.key)
        blocks.append(block)
    if len(keys) > 1:
        raise RunFileError(f"{path}: {topic} of several rigs ({', '.join(sorted(keys))})")
    if not blocks:
        return np.zeros((0, 0)), 1.0
    if len({(b.samples.shape[0], b.fs_hz, b.samples_per_rev) for b in blocks}) > 1:
        raise RunFileError(f"{path}: the blocks disagree in rows, fs_hz or samples_per_rev")
    skip = -blocks[0].first_index % blocks[0].samples_per_rev  # start at a revolution
    return np.concatenate([b.samples for b in blocks], axis=1)[:, skip:], blocks[0].fs_hz


def recorded_info(path: str | Path, *, topic: str = "sensor/info") -> SensorInfo | None:
    """The last ``sensor_info`` recorded in the run (what each row of the sensor stream
    is: names, mountings, angles), or None when the run holds none (an older recording, or
    no sensor node answered)."""
    info = None
    for m in read_run(path):
        if m.key.count("/") >= 2 and m.key.split("/", 2)[2] == topic:
            try:
                info = decode(m.data, SensorInfo)
            except MessageError:
                continue
    return info
