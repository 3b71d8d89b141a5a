"""``meshguard record``: every message of a rig into one MCAP run file (common/wire/run_file.py).

Read-only (a viewer bus, common/transport/viewer.py): it subscribes and publishes nothing.
The bus's callback only stamps the receive time and enqueues (bounded; an overflow is
counted and written down as a gap); a writer thread decodes the header for the gap check and
writes. When a sensor stream starts (a new epoch on ``sensor/accel``) the recorder asks
``sensor/info`` and records the answer on its key, so a replay knows what each row is.
SIGINT/SIGTERM stop it cleanly: the queue is drained, the counters go into the metadata and
MCAP's summary is written.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from collections import Counter
from pathlib import Path
from typing import IO

from meshguard.common.transport.bus import HealthSource, Inbox, Received
from meshguard.common.transport.viewer import ViewerBus, ZenohViewerBus
from meshguard.common.wire import keys
from meshguard.common.wire.messages import MessageError, SampleBlock, decode_any
from meshguard.common.wire.run_file import (
    GAPS_CHANNEL,
    MESSAGE_ENCODING,
    SUMMARY_METADATA,
    Gap,
    GapTracker,
)
from meshguard.services.options import (
    absolute,
    add_deployment_options,
    credentials_dir,
    load_config,
)

log = logging.getLogger("meshguard.record")
QUEUE_MESSAGES = 65536
POLL_S = 0.1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record", help="record every message of a rig into one MCAP file",
        description="Subscribe to meshguard/<rig>/** (or --topics) and write every message "
                    "into an MCAP file: one channel per zenoh key, the exact payload bytes "
                    "(encoding msgpack), log time = receive time. Gaps in seq or in the "
                    "sample index are written to the channel 'meshguard/gaps'. Stop with "
                    "Ctrl-C or SIGTERM: the file is then complete (MCAP summary written).",
        epilog="example: meshguard record --rig rig1 --out run.mcap --topics sensor/accel,"
               "control/state")
    add_deployment_options(p)
    p.add_argument("--out", required=True, metavar="RUN.mcap", help="file to write")
    p.add_argument("--topics", metavar="T1,T2",
                   help="topics under meshguard/<rig>/ to record (default: all, '**')")
    p.set_defaults(handler=run)


class _Stamped(Inbox):
    """The subscriber's queue: (receive time ns, key, payload); callbacks do nothing else."""

    def __init__(self) -> None:
        super().__init__("record", maxsize=1)
        self.items: queue.Queue[tuple[int, str, bytes]] = queue.Queue(maxsize=QUEUE_MESSAGES)

    def push(self, item: Received) -> None:
        try:
            self.items.put_nowait((time.time_ns(), item.key, item.payload))
        except queue.Full:
            self.overflow += 1


class RunWriter:
    """An MCAP writer with a channel per key and the gap bookkeeping."""

    def __init__(self, stream: IO[bytes]) -> None:
        from mcap.writer import Writer

        self._writer = Writer(stream)
        self._writer.start(profile="meshguard", library="meshguard record")
        self._channels: dict[str, int] = {}
        self.gaps = GapTracker()
        self.counts: Counter[str] = Counter()
        self._gap_seq = 0
        self._streams: set[int] = set()
        self.new_streams: queue.Queue[int] = queue.Queue()  # sensor epochs to ask about

    def _channel(self, key: str, encoding: str) -> int:
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                topic=key, message_encoding=encoding, schema_id=0)
        return self._channels[key]

    def write(self, log_time_ns: int, key: str, payload: bytes) -> None:
        publish, seq = log_time_ns, 0
        try:
            msg = decode_any(payload)
        except MessageError as exc:
            self.counts[f"undecodable:{exc.reason}"] += 1
        else:
            publish, seq = msg.t_ns if msg.t_ns > 0 else log_time_ns, msg.seq
            for gap in self.gaps.observe(key, msg):
                self.gap(log_time_ns, gap)
            if isinstance(msg, SampleBlock) and msg.epoch not in self._streams:
                self._streams.add(msg.epoch)
                self.new_streams.put(msg.epoch)
        self._writer.add_message(self._channel(key, MESSAGE_ENCODING), log_time=log_time_ns,
                                 data=payload, publish_time=publish, sequence=seq % 2**32)
        self.counts["messages"] += 1

    def gap(self, log_time_ns: int, gap: Gap) -> None:
        log.warning("gap: %s %s %s: expected %d, got %d (%d missing)", gap.key, gap.type,
                    gap.kind, gap.expected, gap.got, gap.missing)
        body = json.dumps(vars(gap)).encode()
        self._writer.add_message(self._channel(GAPS_CHANNEL, "json"), log_time=log_time_ns,
                                 data=body, publish_time=log_time_ns, sequence=self._gap_seq)
        self._gap_seq += 1
        self.counts[f"gaps:{gap.kind}"] += 1

    def finish(self, extra: dict[str, int]) -> None:
        meta = {k: str(v) for k, v in {**self.counts, **extra,
                                       "repeats": self.gaps.repeats}.items()}
        self._writer.add_metadata(SUMMARY_METADATA, meta)
        self._writer.finish()


def _drain(inbox: _Stamped, writer: RunWriter, stop: threading.Event) -> None:
    """The writer thread: write items until ``stop``, then what is queued at that moment."""
    reported = 0
    while not stop.is_set():
        if inbox.overflow > reported:
            missing, reported = inbox.overflow - reported, inbox.overflow
            writer.gap(time.time_ns(), Gap("*", "*", "queue_overflow", 0, 0, missing))
        try:
            writer.write(*inbox.items.get(timeout=POLL_S))
        except queue.Empty:
            continue
    for _ in range(inbox.items.qsize()):
        writer.write(*inbox.items.get_nowait())
    if inbox.overflow > reported:
        writer.gap(time.time_ns(), Gap("*", "*", "queue_overflow", 0, 0,
                                       inbox.overflow - reported))


def _describe_streams(bus: ViewerBus, rig: str, writer: RunWriter, inbox: _Stamped) -> None:
    """For each sensor stream that started, record the sensor node's ``sensor/info``."""
    while not writer.new_streams.empty():
        epoch = writer.new_streams.get_nowait()
        replies = [r for r in bus.get(keys.topic(rig, keys.SENSOR_INFO), timeout=2.0) if r.ok]
        if not replies:
            log.warning("sensor stream %x: no sensor/info answer; a replay will not know "
                        "what its rows are", epoch)
        for reply in replies:
            inbox.items.put((time.time_ns(), reply.key, reply.payload))


def record(endpoint: str, rig: str, out: Path, topics: list[str], stop: threading.Event,
           credentials: Path) -> int:
    """Record until ``stop``; returns the exit code."""
    try:
        stream = out.open("wb")
    except OSError as exc:
        log.error("cannot write %s: %s", out, exc.strerror)
        return 1
    with stream, ZenohViewerBus(endpoint, "record", credentials, stop=stop) as bus:
        writer = RunWriter(stream)
        inbox = _Stamped()
        done = threading.Event()
        thread = threading.Thread(target=_drain, args=(inbox, writer, done), name="writer")
        thread.start()
        for topic in topics:
            bus.subscribe(keys.topic(rig, topic), inbox)
        bus.declare_alive(HealthSource(rig, "record", inboxes=[inbox]))
        log.info("recording %s of rig %s into %s", ",".join(topics), rig, out)
        while not stop.wait(POLL_S):
            _describe_streams(bus, rig, writer, inbox)
        done.set()
        thread.join()
        writer.finish({"queue_overflow": inbox.overflow})
    log.info("recorded %d messages into %s (%s)", writer.counts["messages"], out,
             ", ".join(f"{k} {v}" for k, v in sorted(writer.counts.items())
                       if k != "messages") or "no gaps")
    return 0


def run(args: argparse.Namespace) -> int:
    from meshguard.common.config import ConfigError
    from meshguard.services.runtime import graceful_stop, setup_logging

    cfg = load_config(args)
    topics = ["**"] if not args.topics else [t.strip() for t in args.topics.split(",")]
    for topic in topics:
        if not topic or topic.startswith("/") or topic.endswith("/"):
            raise ConfigError(f"--topics: {topic!r} is not a topic like sensor/accel")
    setup_logging("record")
    with graceful_stop() as stop:
        return record(cfg.bus.router_endpoint, cfg.rig, absolute(args.out), topics, stop,
                      credentials_dir(args))
