"""Readers for recorded vibration signals: CSV (optionally gzip), WAV and LabVIEW TDMS.

A source is a string ``SCHEME:PATH`` -- ``csv:run.csv.gz``, ``wav:run.wav``,
``tdms:run.tdms``, ``mcap:run.mcap`` (a ``meshguard record`` file's sensor stream) --
and :func:`read_recording` returns a :class:`Recording`: samples as a
``(C, N)`` float64 array (one row per channel), the sample rate in Hz, the channel names and
their units where the file states them. The options are those of ``meshguard run daq``:
``fs_hz`` (``--fs-hz``), ``channels`` (``--channels a1,a3``), ``scale`` (``--scale``),
``start_s``/``end_s`` (``--start-s``/``--end-s``).

Formats
-------
``csv``
    One column per channel, one row per sample. Gzip is recognised by its magic bytes
    (``1f 8b``), whatever the file is called. The delimiter (``,`` ``;`` tab or blanks) and
    whether the first line is a header are detected unless given. Columns are chosen by
    header name or by 0-based index. CSV holds no sample rate: ``fs_hz`` is required.
``wav``
    Multi-channel WAV/FLAC/... read with ``soundfile``; channels are called ``ch0``,
    ``ch1``, ... (or chosen by index); integer formats are scaled to [-1, 1). The sample rate
    is the header's; an ``fs_hz`` that disagrees with it is an error, not an override.
``tdms``
    LabVIEW TDMS read with ``nptdms``; channels are named ``group/channel`` (or the bare
    channel name when it is unique), in file order. The sample rate comes from the channels'
    ``wf_increment`` property (all chosen channels must agree) or from ``fs_hz``; units from
    ``unit_string``.

The whole file is read into memory (8 bytes per sample and channel: an hour of 4 channels
at 51.2 kHz is 5.9 GB -- cut long files with ``start_s``/``end_s``); chunked reading is
not implemented.

Exceptions
----------
Every error a user can meet is a :class:`RecordingError` whose message says what is wrong
and what to do; a command line prints it on one line (exit 2)::

    RecordingError                   (ValueError)
    ├── SourceError                  bad SCHEME:PATH, unknown scheme, missing/unreadable file
    ├── FormatError                  the file cannot be parsed (non-numeric cell, bad header)
    │   ├── EmptyRecordingError      no samples at all (or none left after start_s/end_s)
    │   └── TruncatedRecordingError  the file ends early (short last row, cut gzip or WAV)
    ├── ChannelError                 an unknown channel name or index, or none chosen
    ├── SampleRateError              no sample rate, or one that disagrees with the file's
    ├── NonFiniteSampleError         NaN or infinite samples
    └── OptionError                  a bad option value (scale, start_s/end_s, delimiter)
"""

from __future__ import annotations

import csv
import gzip
import io
import logging
import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from meshguard.common.arrays import FloatArray
from meshguard.common.errors import MeshGuardError

__all__ = [
    "ChannelError",
    "EmptyRecordingError",
    "FormatError",
    "NonFiniteSampleError",
    "OptionError",
    "Recording",
    "RecordingError",
    "SampleRateError",
    "SourceError",
    "TruncatedRecordingError",
    "parse_channels",
    "read_recording",
]

Scheme = Literal["csv", "wav", "tdms", "mcap"]
SCHEMES: tuple[Scheme, ...] = ("csv", "wav", "tdms", "mcap")
_GZIP_MAGIC = b"\x1f\x8b"
_DELIMITERS = ",;\t "


class RecordingError(MeshGuardError, ValueError):
    """Base class: a recording that cannot be read as asked."""


class SourceError(RecordingError):
    """The source string is malformed, the scheme unknown, or the file missing/unreadable."""


class FormatError(RecordingError):
    """The file's content cannot be parsed as its format."""


class EmptyRecordingError(FormatError):
    """The file (or the chosen time span) holds no samples."""


class TruncatedRecordingError(FormatError):
    """The file ends before its last record is complete."""


class ChannelError(RecordingError):
    """A requested channel does not exist, or the selection is empty."""


class SampleRateError(RecordingError):
    """No sample rate is known, or the one given disagrees with the file's."""


class NonFiniteSampleError(RecordingError):
    """The samples contain NaN or infinity."""


class OptionError(RecordingError):
    """An option has a bad value."""


@dataclass(frozen=True)
class Recording:
    """Samples of C channels at a constant sample rate.

    Attributes
    ----------
    samples : ndarray, shape (C, N), float64
        One row per channel, in ``units`` (after ``scale``).
    fs_hz : float
        Sample rate, Hz.
    channels : tuple of str
        Channel names, one per row.
    units : tuple of str
        Unit of each row as the file states it, ``""`` where unknown.
    source : str
        The ``SCHEME:PATH`` it was read from.
    start_s : float
        Time of the first sample relative to the start of the file, s.
    """

    samples: FloatArray
    fs_hz: float
    channels: tuple[str, ...]
    units: tuple[str, ...]
    source: str
    start_s: float = 0.0

    @property
    def duration_s(self) -> float:
        """Length of the recording, s."""
        return self.samples.shape[1] / self.fs_hz


def parse_channels(text: str | None) -> tuple[str, ...] | None:
    """``"a1,a3"`` → ``("a1", "a3")``; ``None`` or ``""`` → ``None`` (every channel)."""
    if not text:
        return None
    names = tuple(name.strip() for name in text.split(","))
    if any(not name for name in names):
        raise OptionError(f"channels {text!r} has an empty name: write them as a1,a3")
    return names


def _split_source(source: str) -> tuple[Scheme, Path]:
    scheme, sep, path = source.partition(":")
    if not sep or not path:
        raise SourceError(f"source {source!r} is not SCHEME:PATH (schemes: {', '.join(SCHEMES)})")
    if scheme not in SCHEMES:
        raise SourceError(f"source {source!r}: unknown scheme {scheme!r} "
                          f"(readable: {', '.join(SCHEMES)})")
    file = Path(path)
    if not file.is_file():
        raise SourceError(f"source {source!r}: no such file {str(file)!r}")
    return scheme, file


# --------------------------------------------------------------------------------------
# MCAP (a meshguard record run file)
# --------------------------------------------------------------------------------------
def _read_mcap(path: Path) -> tuple[FloatArray, tuple[str, ...], float]:
    """The sensor stream of a run file, its rows named as the recorded ``sensor/info``
    says (``s0``, ``s1``, ... when the run holds none); already in the angle domain (replay
    with ``--order-tracking none``). A gap is an error, not a shift."""
    from meshguard.common.wire.run_file import RunFileError, recorded_info, sample_stream

    try:
        data, fs_hz = sample_stream(path)
        info = recorded_info(path)
    except RunFileError as exc:
        raise FormatError(str(exc)) from None
    if data.shape[1] == 0:
        raise EmptyRecordingError(f"{path}: the run file holds no sensor/accel blocks")
    if info is not None and len(info.channel_names) == data.shape[0]:
        return data, tuple(info.channel_names), fs_hz
    return data, tuple(f"s{i}" for i in range(data.shape[0])), fs_hz


# --------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------
def _csv_text(path: Path) -> str:
    try:
        with path.open("rb") as fh:
            raw = fh.read()
        if raw[:2] == _GZIP_MAGIC:
            raw = gzip.decompress(raw)
        return raw.decode("utf-8-sig")
    except EOFError as exc:
        raise TruncatedRecordingError(f"{path}: the gzip stream is cut short ({exc})") from exc
    except (OSError, gzip.BadGzipFile) as exc:
        raise FormatError(f"{path}: cannot read it as (gzipped) text: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise FormatError(f"{path}: not UTF-8 text (byte {exc.start}); is it really CSV?") from exc


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _split_line(line: str, delimiter: str) -> list[str]:
    return line.split() if delimiter == " " else next(csv.reader([line], delimiter=delimiter))


def _sniff_delimiter(line: str) -> str:
    for delimiter in _DELIMITERS[:-1]:
        if delimiter in line:
            return delimiter
    return " "


def _loadtxt_message(message: str, offset: int) -> str:
    """numpy's loadtxt message with its row turned into the file's line number."""
    convert = re.match(r"could not convert string (.*) to float64 at row (\d+), column (\d+)",
                       message)
    if convert:
        cell, row, column = convert.groups()
        return f"cell {cell} at line {offset + int(row)}, column {column} is not a number"
    changed = re.match(r"the number of columns changed from (\d+) to (\d+) at row (\d+)",
                       message)
    if changed:
        before, after, row = changed.groups()
        return f"line {offset + int(row) - 1} has {after} cells where the others have {before}"
    return message


def _read_csv(path: Path, *, delimiter: str | None, header: bool | None
              ) -> tuple[FloatArray, tuple[str, ...]]:
    text = _csv_text(path)
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.strip()), None)
    if first is None:
        raise EmptyRecordingError(f"{path}: the file is empty")
    if delimiter is None:
        delimiter = _sniff_delimiter(lines[first])
    elif len(delimiter) != 1:
        raise OptionError(f"delimiter {delimiter!r} is not one character")
    cells = [cell.strip() for cell in _split_line(lines[first], delimiter)]
    if header is None:
        header = not all(_is_number(cell) for cell in cells)
    names = tuple(cells) if header else tuple(str(i) for i in range(len(cells)))
    if header and len(set(names)) != len(names):
        raise FormatError(f"{path}: the header repeats a column name: {lines[first]!r}")
    body = lines[first + 1 :] if header else lines[first:]
    while body and not body[-1].strip():
        body.pop()
    if not body:
        raise EmptyRecordingError(f"{path}: a header and no samples")
    offset = first + (2 if header else 1)  # file line (1-based) of body row 0
    if len(_split_line(body[-1], delimiter)) < len(names):
        raise TruncatedRecordingError(
            f"{path}: the last row (line {offset + len(body) - 1}) has fewer than "
            f"{len(names)} cells; the file was probably cut while being written")
    try:
        data = np.loadtxt(io.StringIO("\n".join(body)), delimiter=None if delimiter == " "
                          else delimiter, dtype=np.float64, ndmin=2, comments=None)
    except ValueError as exc:
        raise FormatError(f"{path}: {_loadtxt_message(str(exc), offset)}") from exc
    if data.shape[1] != len(names):
        raise FormatError(f"{path}: {len(names)} columns in the first line, {data.shape[1]} "
                          "in the data")
    return data.T.copy(), names


# --------------------------------------------------------------------------------------
# WAV and TDMS
# --------------------------------------------------------------------------------------
def _read_wav(path: Path) -> tuple[FloatArray, tuple[str, ...], float]:
    import soundfile

    try:
        info = soundfile.info(str(path))
        data, rate = soundfile.read(str(path), dtype="float64", always_2d=True)
    except (RuntimeError, soundfile.LibsndfileError) as exc:
        raise FormatError(f"{path}: not a readable sound file: {exc}") from exc
    if data.shape[0] == 0:
        raise EmptyRecordingError(f"{path}: the sound file holds no frames")
    if info.frames != data.shape[0] or _wav_data_bytes(path, info) is False:
        raise TruncatedRecordingError(
            f"{path}: the header announces more frames than the file holds; the file was "
            "probably cut while being written")
    names = tuple(f"ch{i}" for i in range(data.shape[1]))
    return data.T.copy(), names, float(rate)


def _wav_data_bytes(path: Path, info: object) -> bool | None:
    """For a RIFF WAV: False when its ``data`` chunk claims more bytes than the file has."""
    with path.open("rb") as fh:
        head = fh.read(12)
        if head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        size = path.stat().st_size
        offset = 12
        while offset + 8 <= size:
            fh.seek(offset)
            chunk = fh.read(8)
            length = int.from_bytes(chunk[4:], "little")
            if chunk[:4] == b"data":
                return offset + 8 + length <= size
            offset += 8 + length + (length & 1)
    return None


class _Collect(logging.Handler):
    """Keeps the warnings nptdms logs (it reads a cut file with a warning, not an error)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _read_tdms(path: Path) -> tuple[FloatArray, tuple[str, ...], tuple[str, ...], float | None]:
    from nptdms import TdmsFile

    logger = logging.getLogger("nptdms")
    complaints = _Collect()
    logger.addHandler(complaints)
    propagate, logger.propagate = logger.propagate, False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tdms = TdmsFile.read(str(path))
    except Exception as exc:  # nptdms raises ValueError, KeyError, struct.error, EOFError...
        raise FormatError(f"{path}: not a readable TDMS file: {type(exc).__name__}: {exc}"
                          ) from exc
    finally:
        logger.removeHandler(complaints)
        logger.propagate = propagate
    if complaints.messages:
        raise TruncatedRecordingError(f"{path}: {complaints.messages[0]}; the file was "
                                      "probably cut while being written")
    channels = [ch for group in tdms.groups() for ch in group.channels()]
    if not channels:
        raise EmptyRecordingError(f"{path}: the TDMS file has no channels")
    names = tuple(f"{ch.group_name}/{ch.name}" for ch in channels)
    lengths = {len(ch) for ch in channels}
    if lengths == {0}:
        raise EmptyRecordingError(f"{path}: the TDMS channels hold no samples")
    if len(lengths) != 1:
        raise TruncatedRecordingError(
            f"{path}: channels of different lengths {sorted(lengths)}; the file was cut or "
            "the channels were not acquired together")
    try:
        data = np.stack([np.asarray(ch[:], dtype=np.float64) for ch in channels])
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{path}: a channel is not numeric: {exc}") from exc
    units = tuple(str(ch.properties.get("unit_string", "")) for ch in channels)
    increments = {float(ch.properties["wf_increment"]) for ch in channels
                  if "wf_increment" in ch.properties}
    if len(increments) > 1:
        raise SampleRateError(f"{path}: channels disagree on wf_increment {sorted(increments)}")
    rate = 1.0 / increments.pop() if increments else None
    return data, names, units, rate


# --------------------------------------------------------------------------------------
# Selection and the public reader
# --------------------------------------------------------------------------------------
def _select(names: tuple[str, ...], wanted: Sequence[str] | None, path: Path) -> list[int]:
    if wanted is None:
        return list(range(len(names)))
    if len(wanted) == 0:
        raise ChannelError("no channel chosen: give at least one name or index")
    rows = []
    for name in wanted:
        bare = [i for i, full in enumerate(names) if full.rpartition("/")[2] == name]
        if name in names:
            rows.append(names.index(name))
        elif len(bare) == 1:
            rows.append(bare[0])
        elif name.isdigit() and int(name) < len(names):
            rows.append(int(name))
        else:
            why = "is ambiguous" if bare else "does not exist"
            raise ChannelError(f"{path}: channel {name!r} {why}; the file has "
                               f"{', '.join(names)} (or indices 0..{len(names) - 1})")
    if len(set(rows)) != len(rows):
        raise ChannelError(f"{path}: a channel is chosen twice in {', '.join(wanted)}")
    return rows


def _scale_vector(scale: float | Sequence[float] | None, n: int) -> FloatArray:
    if scale is None:
        return np.ones(n)
    values = np.atleast_1d(np.asarray(scale, dtype=np.float64))
    if values.ndim != 1 or values.size not in (1, n):
        raise OptionError(f"scale has {values.size} values for {n} channels: give one, or one "
                          "per channel")
    if not np.all(np.isfinite(values)) or np.any(values == 0):
        raise OptionError(f"scale {scale!r} must be finite and non-zero")
    return np.broadcast_to(values, (n,)).astype(np.float64)


def _span(n: int, fs_hz: float, start_s: float | None, end_s: float | None,
          path: Path) -> tuple[int, int]:
    for name, value in (("start_s", start_s), ("end_s", end_s)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise OptionError(f"{name}={value!r} is not a time >= 0 s")
    first = 0 if start_s is None else math.ceil(start_s * fs_hz - 1e-9)
    last = n if end_s is None else min(n, math.floor(end_s * fs_hz + 1e-9))
    if last <= first:
        raise EmptyRecordingError(
            f"{path}: no samples between start_s={start_s} and end_s={end_s}; the recording "
            f"lasts {n / fs_hz:.6g} s")
    return first, last


def _check_fs(fs_hz: float | None) -> None:
    if fs_hz is not None and not (math.isfinite(fs_hz) and fs_hz > 0):
        raise OptionError(f"fs_hz={fs_hz!r} is not a sample rate > 0 Hz")


def read_recording(
    source: str,
    *,
    fs_hz: float | None = None,
    channels: Sequence[str] | None = None,
    scale: float | Sequence[float] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    delimiter: str | None = None,
    header: bool | None = None,
    rate_tolerance: float = 1e-6,
) -> Recording:
    """Read a recording, choose channels, scale and cut it.

    Parameters
    ----------
    source : str
        ``csv:PATH``, ``wav:PATH`` or ``tdms:PATH``.
    fs_hz : float, optional
        Sample rate, Hz. Required for CSV; for WAV and TDMS it must agree with the file's
        (within ``rate_tolerance``, relative) -- a check, never an override.
    channels : sequence of str, optional
        Channels to keep, in this order: names (CSV header, ``ch0``.. for WAV,
        ``group/channel`` or a unique bare name for TDMS) or 0-based indices as strings.
        Default: every channel in file order.
    scale : float or sequence of float, optional
        Multiplier applied to every (or each chosen) channel: for a sensor of sensitivity
        ``S`` (V per m/s²) recorded in volts, ``scale = 1 / S`` gives m/s².
    start_s, end_s : float, optional
        Keep the samples with ``start_s <= t < end_s`` (t from the file's first sample), s.
    delimiter : str, optional
        CSV delimiter; default detected from the first line.
    header : bool, optional
        Whether the CSV's first line names the columns; default detected (a non-numeric cell).
    rate_tolerance : float
        Relative tolerance of the sample-rate check.

    Returns
    -------
    Recording

    Raises
    ------
    RecordingError
        Any of the classes in the module docstring.
    """
    _check_fs(fs_hz)
    scheme, path = _split_source(source)
    units: tuple[str, ...] | None = None
    file_rate: float | None = None
    if scheme == "csv":
        data, names = _read_csv(path, delimiter=delimiter, header=header)
    elif scheme == "wav":
        data, names, file_rate = _read_wav(path)
    elif scheme == "mcap":
        data, names, file_rate = _read_mcap(path)
    else:
        data, names, units, file_rate = _read_tdms(path)
    if file_rate is not None and fs_hz is not None and not math.isclose(
            file_rate, fs_hz, rel_tol=rate_tolerance):
        raise SampleRateError(f"{path}: fs_hz={fs_hz:g} disagrees with the file's sample rate "
                              f"{file_rate:g} Hz; leave --fs-hz out or fix it")
    rate = file_rate if file_rate is not None else fs_hz
    if rate is None:
        raise SampleRateError(f"{path}: the file does not say its sample rate: give --fs-hz")
    rows = _select(names, channels, path)
    first, last = _span(data.shape[1], rate, start_s, end_s, path)
    samples = data if rows == list(range(data.shape[0])) else data[rows]
    samples = samples[:, first:last]
    gains = _scale_vector(scale, len(rows))
    if np.any(gains != 1.0):
        samples = samples * gains[:, None]
    bad = ~np.isfinite(samples)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise NonFiniteSampleError(
            f"{path}: {int(bad.sum())} non-finite samples, the first in channel "
            f"{names[rows[row]]!r} at sample {first + col} (t = {(first + col) / rate:.6g} s)")
    unit_row = units if units is not None else ("",) * len(names)
    return Recording(samples=np.ascontiguousarray(samples), fs_hz=float(rate),
                     channels=tuple(names[r] for r in rows),
                     units=tuple(unit_row[r] for r in rows), source=source,
                     start_s=first / rate)
