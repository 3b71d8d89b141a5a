"""The judgement of a failing alert store (common/monitoring/store_guard.py), without any
store: ``store_failed`` raised once and cleared by the first write that succeeds, the retry
schedule, the queue's bound, a corrupt store moved aside once per failure; and the alert's
words (common/monitoring/alert_wording.py)."""

from __future__ import annotations

import math

import pytest

from meshguard.common.monitoring import alert_wording as wording
from meshguard.common.monitoring.store_guard import StoreGuard, StoreReport, StoreState

GUARD = StoreGuard(queue_bound=5, retry_first_s=0.5, retry_max_s=4.0)


def test_the_first_failure_raises_later_ones_wait_and_a_write_clears() -> None:
    state = GUARD.enqueue(GUARD.initial_state(), "a1", "a2")
    assert GUARD.due(state, 0.0)
    state, raised = GUARD.failed(state, "full", "database or disk is full", now_s=10.0)
    assert raised == StoreReport("raise", "full", "database or disk is full", 2, 0)
    assert not GUARD.due(state, 10.4) and GUARD.due(state, 10.5)
    state, again = GUARD.failed(state, "full", "still", now_s=10.5)
    assert again is None and not GUARD.due(state, 11.4) and GUARD.due(state, 11.5)
    state = GUARD.enqueue(state, "a3")
    state, cleared = GUARD.written(state, 3)
    assert cleared == StoreReport("clear", "full", "still", 0, 0)
    assert state.pending == () and not state.failing and GUARD.due(GUARD.enqueue(state, "x"),
                                                                   -1e9)
    state, quiet = GUARD.written(GUARD.enqueue(state, "a4"), 1)
    assert quiet is None and state.written == 4


def test_nothing_is_due_without_pending_records() -> None:
    assert not GUARD.due(GUARD.initial_state(), math.inf)


def test_the_back_off_doubles_up_to_its_maximum() -> None:
    assert [GUARD.backoff_s(n) for n in range(1, 7)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert GUARD.backoff_s(10_000) == 4.0  # no overflow


def test_the_queue_keeps_the_newest_within_its_bound_and_counts_the_rest() -> None:
    state = GUARD.initial_state(range(3))
    state = GUARD.enqueue(state, *range(3, 8))
    assert state.pending == (3, 4, 5, 6, 7) and state.dropped == 3
    state, raised = GUARD.failed(state, "locked", "database is locked", now_s=0.0)
    assert raised is not None and (raised.pending, raised.dropped) == (5, 3)
    assert "3 record(s) were dropped" in wording.store_failed(raised, 12).message


def test_a_corrupt_store_is_moved_aside_once_and_tried_again_at_once() -> None:
    state = GUARD.initial_state(["a"])
    assert GUARD.recovers(state, "corrupt") and not GUARD.recovers(state, "full")
    state, raised = GUARD.failed(state, "corrupt", "file is not a database", now_s=3.0,
                                 moved_to="alerts.sqlite.corrupt-x")
    assert raised is not None and raised.moved_to == "alerts.sqlite.corrupt-x"
    assert GUARD.due(state, 3.0) and state.recovered == 1
    assert not GUARD.recovers(state, "corrupt")  # the new one too: retried, not moved again
    state, _ = GUARD.failed(state, "corrupt", "again", now_s=3.0)
    assert not GUARD.due(state, 3.4) and not GUARD.recovers(state, "corrupt")
    state, _ = GUARD.written(state, 1)
    assert GUARD.recovers(state, "corrupt")  # a later corruption is a new one


def test_a_failed_move_is_tried_again_with_the_next_attempt() -> None:
    state, _ = GUARD.failed(GUARD.initial_state(["a"]), "corrupt", "x", now_s=0.0)
    assert GUARD.recovers(state, "corrupt") and not GUARD.due(state, 0.0)


def test_an_earlier_runs_store_failed_clears_on_the_first_write() -> None:
    state = GUARD.left_raised(GUARD.initial_state(["start"]))
    state, report = GUARD.written(state, 1)
    assert report is not None and report.change == "clear"


def test_counters_say_the_state() -> None:
    state, _ = GUARD.failed(GUARD.initial_state(range(7)), "io", "disk I/O error", now_s=0)
    assert GUARD.counters(state) == {
        "store_failed": 1, "store_pending": 5, "store_failures": 1, "store_dropped": 2,
        "store_recovered": 0, "store_written": 0}
    assert GUARD.counters(StoreState())["store_failed"] == 0


def test_store_failed_is_a_warning_that_names_the_fault_and_the_move() -> None:
    raised = wording.store_failed(StoreReport("raise", "corrupt", "file is not a database", 3,
                                              0, "/s/alerts.sqlite.corrupt-1"), 40)
    assert (raised.kind, raised.severity, raised.rev, raised.cleared) == ("store_failed",
                                                                         "warning", 40, False)
    assert raised.message == (
        "The alert store failed (corrupt: file is not a database). The corrupt file was moved "
        "aside to /s/alerts.sqlite.corrupt-1; a new store was started. Alerts are still "
        "published live, and kept until the store works again (3 record(s) waiting).")
    assert raised.evidence == {"pending": 3.0, "dropped": 0.0}
    cleared = wording.store_failed(StoreReport("clear", "full", "x", 0, 0), 41)
    assert cleared.severity == "info" and cleared.cleared
    assert cleared.message == "The alert store works again: every waiting record is stored."


@pytest.mark.parametrize("changes", [{"queue_bound": 0}, {"retry_first_s": 0.0},
                                     {"retry_first_s": 5.0, "retry_max_s": 1.0},
                                     {"retry_max_s": math.inf}])
def test_parameters_are_checked(changes: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="Parameter"):
        StoreGuard(**changes)  # type: ignore[arg-type]
