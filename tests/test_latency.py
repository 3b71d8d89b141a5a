"""bench/latency.py: the closed loop's latency series from time stamps."""

from __future__ import annotations

import math

import numpy as np

from bench.latency import Stamps, latency_series, pacing, summarize

MS = 1_000_000  # ns


def loop_stamps() -> Stamps:
    """Revolutions 0–4 of a 10 ms period; the drive computed from i is for i + 2. Rev 2's
    drive never arrives, rev 1's comes just in time, rev 3's realises a different command,
    rev 4's arrives late."""
    first = {r: r * 10 * MS for r in range(8)}
    last = {r: (first[r] + 9 * MS, first[r] + 9 * MS + MS // 2) for r in range(8)}
    commands = {i + 2: (last[i][0] + 2 * MS, 100 + i) for i in range(5)}
    alloc = {i + 2: last[i][0] + 3 * MS for i in range(5)}
    drives = {i + 2: (last[i][0] + 4 * MS, 100 + i) for i in (0, 1, 3)}
    drives[3] = (first[3], 101)  # just in time: slack 0 is not late
    drives[5] = (drives[5][0], 999)
    drives[6] = (first[6] + 1 * MS, 104)  # after the plant began rev 6: late
    return Stamps(last_block=last, first_block=first, commands=commands, alloc_done=alloc,
                  drives=drives)


def test_latency_series_matches_each_drive_to_its_revolution() -> None:
    s = latency_series(loop_stamps(), range(5), drive_offset=2)
    assert s.missing == 1 and s.seq_mismatch == 1 and s.late == 1
    np.testing.assert_allclose(s.block_to_drive, [4, 11, 4, 12])
    np.testing.assert_allclose(s.ms["block→command"], [2, 2, 2, 2])
    np.testing.assert_allclose(s.ms["command→alloc"], [1, 1, 1, 1])
    np.testing.assert_allclose(s.ms["alloc→observer"], [1, 8, 1, 9])
    np.testing.assert_allclose(s.ms["command→drive"], [2, 9, 2, 10])
    np.testing.assert_allclose(s.ms["block transit"], [0.5] * 5)
    np.testing.assert_allclose(s.ms["slack"], [7, 0, 7, -1])


def test_latency_series_of_an_empty_window() -> None:
    s = latency_series(Stamps(), range(3), drive_offset=2)
    assert s.missing == 3 and s.late == 0 and s.block_to_drive.size == 0
    assert all(math.isnan(v) for v in summarize(s.block_to_drive))


def test_pacing_counts_stalls_and_catch_up() -> None:
    t = [0, 10, 20, 45, 48, 60]  # ms: a 25 ms stall, then a 3 ms catch-up
    last = {r: (ms * MS, ms * MS) for r, ms in enumerate(t)}
    assert pacing(last, range(1, 6), period_ms=10.0) == (1, 1, 25.0)


def test_summarize() -> None:
    values = np.arange(1, 101, dtype=float)
    med, p99, top = summarize(values)
    assert med == 50.5 and top == 100.0 and p99 == np.percentile(values, 99)
    assert summarize([3.0]) == (3.0, 3.0, 3.0)
