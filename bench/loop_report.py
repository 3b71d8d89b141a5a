"""What the closed-loop bench found at each speed (:class:`BusResult`), printed as one table
with the goals, or saved per revolution."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from latency import Series, summarize
from loop_observer import Observer
from report import fmt_stats, table
from stall_probe import StallStats

P99_GOAL_MS = 5.0
LATE_GOAL_FRACTION = 1e-3  # above 600 RPM
GOAL_REVS = 10_000
NAN = float("nan")


@dataclass
class BusResult:
    rpm: float
    blas_threads: str
    fs_hz: float
    blocks_per_s: float
    budget_ms: float
    warmup: int
    revs: int
    series: Series  # the latency series of the window
    plant_late_window: int | None
    plant_late_total: int | None
    plant_rejected: int | None
    plant_revs_run: int | None
    ctl_late_window: int | None
    ctl_late_total: int | None
    ctl_gaps_window: int | None
    ctl_gaps_total: int | None
    ctl_mode: str
    ctl_diverged: bool
    cost_first_last: tuple[float, float]
    obs_gaps_window: int
    watchdog_window: int
    observer: Observer
    stalls: StallStats
    cpu_percent: dict[str, float]
    load_avg: tuple[float, float]  # 1-min load average at the start and the end
    drive_rev_offset: int
    pacing: tuple[int, int, float]  # revs published < ½ period after the last, > 2 periods, max ms
    shutdown: list[tuple[str, int | None, bool]]
    warnings: list[str]
    wall_s: float

    @property
    def drive_offset(self) -> int:
        """Drive revolution minus the revolution its command was computed from."""
        return self.drive_rev_offset

    @property
    def label(self) -> str:
        blas = "" if self.blas_threads == "default" else f", BLAS {self.blas_threads} thr"
        return f"{self.rpm:g} RPM{blas}"

    @property
    def latency(self) -> np.ndarray:
        return self.series.block_to_drive

    @property
    def ms(self) -> dict[str, np.ndarray]:
        return self.series.ms

    @property
    def missing(self) -> int:
        return self.series.missing

    @property
    def seq_mismatch(self) -> int:
        return self.series.seq_mismatch

    @property
    def late_total_window(self) -> int:
        """Late (plant's count) plus drives that never came, in the window."""
        return (self.plant_late_window or 0) + self.missing


def dump(r: BusResult, directory: Path) -> Path:
    """Per-revolution arrays of one run (ns, wall clock; −1 where nothing arrived)."""
    o = r.observer
    revs = np.arange(r.warmup, r.warmup + r.revs)
    target = revs + (r.drive_offset)
    path = directory / f"control_loop_{r.rpm:g}_{r.blas_threads}.npz"
    directory.mkdir(parents=True, exist_ok=True)
    np.savez(path, rev=revs, drive_rev=target,
             last_block_t_ns=np.array([o.last_block.get(i, (-1, -1))[0] for i in revs]),
             last_block_recv_ns=np.array([o.last_block.get(i, (-1, -1))[1] for i in revs]),
             command_t_ns=np.array([o.commands.get(t, (-1, -1))[0] for t in target]),
             alloc_t_ns=np.array([o.alloc_done.get(t, -1) for t in target]),
             drive_recv_ns=np.array([o.drives.get(t, (-1, -1))[0] for t in target]),
             first_block_t_ns=np.array([o.first_block.get(t, -1) for t in target]),
             watchdog_revs=np.array(o.watchdog_revs), gap_revs=np.array(o.gap_revs),
             controller_late=np.array([o.states[i].late if i in o.states else -1
                                       for i in revs]))
    return path


def late_goal(r: BusResult) -> tuple[str, str]:
    """(rule, verdict) for the late-command goal at this speed."""
    late = r.late_total_window
    if r.plant_late_window is None:
        return "late commands", "NOT met (no sensor/info reply from the plant)"
    if r.rpm <= 600:
        rule = f"zero late in {GOAL_REVS} revolutions"
        if late:
            return rule, f"NOT met ({late} late or missing in {r.revs} revs)"
        if r.revs < GOAL_REVS:
            return rule, (f"0 late in {r.revs} revs — fewer than {GOAL_REVS}, so consistent "
                          f"with the goal but NOT demonstrated")
        return rule, f"met (0 late in {r.revs} revs)"
    rule = f"late ≤ {LATE_GOAL_FRACTION:.1%} of revolutions"
    frac = late / max(r.revs, 1)
    verdict = "met" if frac <= LATE_GOAL_FRACTION else "NOT met"
    note = "" if r.revs >= GOAL_REVS else f"; only {r.revs} < {GOAL_REVS} revs"
    return rule, f"{verdict} ({late} late or missing in {r.revs} revs = {frac:.3%}{note})"


def bus_section(results: Sequence[BusResult]) -> str:
    def opt(v: int | None) -> str:
        return "?" if v is None else str(v)

    cols = [r.label for r in results]
    rows: list[list[str]] = []

    def add(label: str, fn: Callable[[BusResult], str]) -> None:
        rows.append([label, *(fn(r) for r in results)])

    def ms(name: str) -> Callable[[BusResult], str]:
        return lambda r: fmt_stats(summarize(r.ms[name]))

    def shutdown(r: BusResult) -> str:
        bad = [f"{n}={c}{' killed' if k else ''}" for n, c, k in r.shutdown if c or k]
        return "all exited 0" if not bad else ", ".join(bad)

    add("sample rate, sensor blocks/s", lambda r: f"{r.fs_hz:g} Hz, {r.blocks_per_s:g}/s")
    add("revolutions measured (after warm-up)", lambda r: f"{r.revs} (+{r.warmup})"
        + ("" if r.revs >= GOAL_REVS else f" < {GOAL_REVS}!"))
    add("plant revolutions run in all", lambda r: opt(r.plant_revs_run))
    add("budget: last block of i → start of i+2", lambda r: f"{r.budget_ms:.2f} ms")
    add("BLOCK → DRIVE RECEIVED ms (med/p99/max)", ms("block→drive"))
    add("  block t_ns → command t_ns (controller)", ms("block→command"))
    add("  command t_ns → allocator state t_ns", ms("command→alloc"))
    add("  allocator state t_ns → drive received", ms("alloc→observer"))
    add("  sensor block plant → observer", ms("block transit"))
    add("plant pacing: catch-up revs / stalled revs / max",
        lambda r: f"{r.pacing[0]} / {r.pacing[1]} / {r.pacing[2]:.0f} ms")
    add("drive after plant began its rev: count, min slack",
        lambda r: f"{r.series.late}, {np.min(r.ms['slack']):.2f} ms"
        if r.ms["slack"].size else "–")
    add("drives matched / missing / seq mismatch",
        lambda r: f"{r.latency.size} / {r.missing} / {r.seq_mismatch}")
    add("LATE DRIVES AT PLANT: window / total", lambda r: f"{opt(r.plant_late_window)} / "
        f"{opt(r.plant_late_total)}")
    add("controller late: window / total", lambda r: f"{opt(r.ctl_late_window)} / "
        f"{opt(r.ctl_late_total)}")
    add("lost sensor blocks: observer (window/all)",
        lambda r: f"{r.obs_gaps_window} / {r.observer.accel_gaps}")
    add("  ControllerState.gaps (window/all)",
        lambda r: f"{opt(r.ctl_gaps_window)} / {opt(r.ctl_gaps_total)}")
    add("watchdog drives (window/all); clipped", lambda r: f"{r.watchdog_window} / "
        f"{r.observer.watchdog_drives}; {r.observer.clipped_drives}")
    add("plant rejects; observer rejects", lambda r: f"{opt(r.plant_rejected)}; "
        f"{r.observer.rejected}")
    add("controller mode at end; cost start → end",
        lambda r: f"{r.ctl_mode}{' DIVERGED' if r.ctl_diverged else ''}; "
        f"{r.cost_first_last[0]:.2g} → {r.cost_first_last[1]:.2g}")
    add("MACHINE: sleep(1 ms) overshoot ms", lambda r: fmt_stats(r.stalls.ms))
    add("  sleeps over 5 ms / all sleeps", lambda r: f"{r.stalls.over_5ms} / {r.stalls.count}")
    for name in ("router", "plant", "allocator", "controller", "bench"):
        add(f"  CPU % of a core, {name}" + (" (observer)" if name == "bench" else ""),
            lambda r, name=name: f"{r.cpu_percent[name]:.0f}" if name in r.cpu_percent
            else "?")
    add("  1-min load average, start → end",
        lambda r: f"{r.load_avg[0]:.2f} → {r.load_avg[1]:.2f}")
    add("shutdown (SIGTERM, wait 10 s, kill)", shutdown)
    add("wall time", lambda r: f"{r.wall_s:.0f} s")
    lines = ["2–4. Closed loop on loopback: meshguard router + run plant --speed 1 + allocator "
             "+ controller --mode adaptive,",
             "     each its own process, one --config TOML; this process observes. "
             "Wall clock, ms: median / p99 / max.",
             table(rows, ("", *cols))]
    lines.append("  Goals")
    for r in results:
        p99 = summarize(r.latency)[1]
        ok = not math.isnan(p99) and p99 <= P99_GOAL_MS
        lines.append(f"    {r.label}: p99 block→drive ≤ {P99_GOAL_MS:g} ms: "
                     f"{'met' if ok else 'NOT met'} ({p99:.2f} ms over {r.latency.size} "
                     f"revs)")
        rule, verdict = late_goal(r)
        lines.append(f"    {r.label}: {rule}: {verdict}")
    notes = [f"    {r.label}, {w}" for r in results for w in r.warnings]
    if notes:
        lines.append("  Service logs")
        lines.extend(notes)
    return "\n".join(lines)
