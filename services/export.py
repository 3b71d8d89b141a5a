"""``meshguard export RUN.mcap --out RUN.h5``: a run file as HDF5 datasets.

Layout (one group per recorded key, ``/<rig>/<topic>/<message type>``):

* sample blocks: ``samples`` (C, N) float64 -- the blocks' samples concatenated, bit for bit
  as recorded -- ``sample_index`` (N,) int64 the global index of each column (gaps show as
  jumps), and per block ``seq``, ``first_index``, ``angle_rad``, ``log_time_ns``;
* every other message type (controller and allocator state, metrics, alerts, drives, tfd,
  …): one dataset per field, one entry per message -- numbers as int64/float64, strings as
  UTF-8, a map of numbers as a subgroup with one dataset per key (NaN where a message lacks
  it), equal-shape arrays stacked, anything else as JSON text -- plus ``log_time_ns``;
* ``/gaps``: the recorder's gap records as JSON text; the recorder's counters as the root's
  attributes. Undecodable payloads are counted (attribute ``undecodable``), not exported.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from meshguard.common.wire.messages import Message, MessageError, SampleBlock, decode_any
from meshguard.common.wire.run_file import GAPS_CHANNEL, RunFileError, RunMessage, read_run


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="convert a run file (meshguard record) to HDF5",
        description="Write the sample stream (samples concatenated, each column's global "
                    "index, per-block seq/first_index/angle), controller state, metrics, "
                    "alerts and every other recorded message as HDF5 datasets, one group "
                    "per zenoh key and message type, for MATLAB or Python (h5py).",
        epilog="example: meshguard export run.mcap --out run.h5")
    p.add_argument("run", metavar="RUN.mcap", help="a file written by meshguard record")
    p.add_argument("--out", required=True, metavar="RUN.h5", help="HDF5 file to write")
    p.set_defaults(handler=run)


def _column(values: list[Any]) -> Any:
    """One field over all messages as something h5py stores."""
    if all(isinstance(v, bool) for v in values):
        return np.array(values, dtype=bool)
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return np.array(values, dtype=np.int64)
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return np.array(values, dtype=np.float64)
    if all(isinstance(v, str) for v in values):
        return np.array([v.encode() for v in values], dtype=object)
    if all(isinstance(v, np.ndarray) for v in values) and len({v.shape for v in values}) == 1:
        return np.stack(values)
    return np.array([json.dumps(v, default=_jsonable).encode() for v in values], dtype=object)


def _jsonable(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else str(value)


def _write_messages(group: Any, messages: list[tuple[int, Message]]) -> None:
    import h5py

    group["log_time_ns"] = np.array([t for t, _ in messages], dtype=np.int64)
    strings = h5py.string_dtype()
    for f in dataclasses.fields(messages[0][1]):
        values = [getattr(m, f.name) for _, m in messages]
        if all(isinstance(v, dict) and all(isinstance(x, int | float) for x in v.values())
               for v in values):
            sub = group.create_group(f.name)
            for name in sorted({k for v in values for k in v}):
                sub[name] = np.array([v.get(name, math.nan) for v in values], np.float64)
            continue
        if any(v is None for v in values):
            values = [json.dumps(v, default=_jsonable) for v in values]
        column = _column(values)
        group.create_dataset(f.name, data=column,
                             dtype=strings if column.dtype == object else None)


def _write_blocks(group: Any, blocks: list[tuple[int, SampleBlock]]) -> None:
    group["samples"] = np.concatenate([b.samples for _, b in blocks], axis=1)
    group["sample_index"] = np.concatenate(
        [np.arange(b.first_index, b.first_index + b.n, dtype=np.int64) for _, b in blocks])
    for name in ("seq", "first_index", "angle_rad", "fs_hz", "samples_per_rev"):
        group[name] = _column([getattr(b, name) for _, b in blocks])
    group["log_time_ns"] = np.array([t for t, _ in blocks], dtype=np.int64)


def export(messages: list[RunMessage], out: Path) -> dict[str, int]:
    """Write ``messages`` to ``out``; returns counts per group path."""
    import h5py

    streams: dict[str, list[tuple[int, Message]]] = defaultdict(list)
    gaps: list[bytes] = []
    undecodable = 0
    for m in messages:
        if m.key == GAPS_CHANNEL:
            gaps.append(m.data)
            continue
        try:
            msg = decode_any(m.data)
        except MessageError:
            undecodable += 1
            continue
        streams[f"{m.key.removeprefix('meshguard/')}/{msg.TYPE}"].append((m.log_time_ns, msg))
    with h5py.File(out, "w") as h5:
        h5.attrs["undecodable"] = undecodable
        h5.create_dataset("gaps", data=np.array(gaps, dtype=object),
                          dtype=h5py.string_dtype())
        for path, items in sorted(streams.items()):
            group = h5.create_group(path)
            if isinstance(items[0][1], SampleBlock):
                _write_blocks(group, items)  # type: ignore[arg-type]
            else:
                _write_messages(group, items)
    return {path: len(items) for path, items in streams.items()}


def run(args: argparse.Namespace) -> int:
    import sys

    try:
        messages = list(read_run(args.run))
    except RunFileError as exc:
        print(f"meshguard export: error: {exc}", file=sys.stderr)
        return 2
    try:
        counts = export(messages, Path(args.out))
    except OSError as exc:
        print(f"meshguard export: error: cannot write {args.out}: {exc}", file=sys.stderr)
        return 2
    for path, n in sorted(counts.items()):
        print(f"{path}: {n} messages")
    return 0
