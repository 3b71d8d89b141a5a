"""The machine's own stalls: how late ``time.sleep(1 ms)`` wakes up, measured beside a bench.

A thread of the bench process (:class:`ThreadStallProbe`) while the bench only waits, or a
separate process (:class:`ProcessStallProbe`) while the bench computes, where a thread would
compete with the timed loop for the GIL.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from latency import summarize


def sleep_overshoot_loop(keep_going: Callable[[], bool], out: array) -> None:
    """Append the overshoot (s) of successive ``time.sleep(0.001)`` calls to ``out``."""
    clock = time.perf_counter
    while keep_going():
        t0 = clock()
        time.sleep(0.001)
        out.append(clock() - t0 - 0.001)


@dataclass
class StallStats:
    ms: tuple[float, float, float]  # median, p99, max overshoot
    count: int
    over_5ms: int

    def text(self) -> str:
        return (f"sleep(1 ms) overshoot median {self.ms[0]:.2f} / p99 {self.ms[1]:.2f} / max "
                f"{self.ms[2]:.1f} ms ({self.count} sleeps, {self.over_5ms} over 5 ms)")


def stall_stats(overshoot_s: array) -> StallStats:
    ms = np.frombuffer(overshoot_s, dtype=np.float64) * 1e3 if len(overshoot_s) else np.zeros(0)
    return StallStats(summarize(ms), int(ms.size), int(np.sum(ms > 5.0)))


class ThreadStallProbe:
    """The sleep-overshoot loop in a background thread of this process."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._out = array("d")
        self._thread = threading.Thread(
            target=sleep_overshoot_loop, args=(lambda: not self._stop.is_set(), self._out),
            name="stall-probe", daemon=True)

    def start(self) -> ThreadStallProbe:
        self._thread.start()
        return self

    def finish(self) -> StallStats:
        self._stop.set()
        self._thread.join()
        return stall_stats(self._out)


def _probe_process(stop: Any, conn: Any) -> None:
    out = array("d")
    conn.send("ready")
    sleep_overshoot_loop(lambda: not stop.is_set(), out)
    conn.send(out.tobytes())


class ProcessStallProbe:
    """The sleep-overshoot loop in a separate (spawned) process: no GIL shared with us."""

    def __init__(self) -> None:
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_probe_process, args=(self._stop, child), daemon=True)

    def start(self) -> ProcessStallProbe:
        self._proc.start()
        if not self._conn.poll(30.0):
            raise RuntimeError("stall probe process did not start")
        self._conn.recv()
        return self

    def finish(self) -> StallStats:
        self._stop.set()
        data = self._conn.recv() if self._conn.poll(10.0) else b""
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        out = array("d")
        out.frombytes(data)
        return stall_stats(out)
