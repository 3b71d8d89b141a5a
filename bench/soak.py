"""A soak with faults: ``meshguard up`` (one rig) for ``--duration-s`` with a fault every
``--fault-every-s``, and what each cost.

The run: ``meshguard up --speed 10``, adaptive control from ``--control-start-rev`` (10), 1 %
sensor noise (0.0694 m/s², as tests/test_closed_loop.py), no dashboard or exporter, a fresh
state directory, the monitor's store (``monitor.data_dir`` of a ``--config`` TOML) on a tmpfs
of its own when the bench runs as root. The bench listens as the run's ``viewer`` identity.

Timeline. Start-up (every service's token, the controller adaptive 50 revolutions past its
start, metrics flowing), then ``--reference-s`` of undisturbed running that fixes the
*converged error*: ``--error-factor`` × the median over those revolutions of the controller's
largest error amplitude at its orders. That is t = 0. Faults at t = 0, T, 2T, …
(T = ``--fault-every-s``), cycling through :data:`FAULTS`:

- ``kill -9`` of the plant, the allocator, the controller, the monitor, the router;
- the plant stopped for ``--stop-s`` (SIGSTOP, then SIGCONT);
- the store's disk full for ``--disk-full-s``: a file fills the tmpfs, and after a sixth of
  that time the controller is killed (``kill -9``) so that alerts (``watchdog`` raised and
  cleared) must be stored while the disk is full; then the file is deleted. Without root
  there is no tmpfs and the row says the fault was skipped;
- a forged stream from a stolen identity: with the rig's own sensor credentials
  (``<state>/credentials/rig1/sensor.json``), for ``--forge-s`` at the plant's block rate,
  valid blocks (the latest real samples, the right rate and angles) on
  ``meshguard/rig1/sensor/accel``: first a new epoch 1000 revolutions ahead of the real
  stream whose index jumps 3 revolutions every 8th block, then another new epoch whose every
  block is sent twice (duplicate indices).

The crack. The last ``--check-s`` have no injected fault: the bench rewrites the ``[plant]``
section of the TOML to the ``cracked`` scenario (10 % stiffness loss over 180°–200°: tooth
8) with ``fault_onset_rev`` = a third of the check phase in revolutions (2000 at 10×) and
kills the plant, which ``up`` restarts with it. Not one onset for the whole run because a
plant's revolution clock starts from 0 at every (re)start (a new stream epoch): with the plant
killed in every cycle, one onset would crack the gear afresh in every plant epoch that lasts
long enough. So the gear is healthy while faults are injected and cracks once, at a known
revolution of a known epoch. Exactly one true alarm is expected: the first ``tooth_fault``
alarm raised in the cracked plant's epoch at a revolution ≥ the onset (its tooth and angle are
shown beside the crack's). ``indicator_excursion`` alarms raised there from the onset on are
the crack's too and listed as such, and so is a forged stream's ``sensor_conflict`` alarm
raised in its window. Every other alarm-severity raise is a **false alarm** (a
second raise of the crack's ``tooth_fault`` included); warnings (``watchdog``,
``sensor_gap``, ``store_failed``, …) are listed by kind and the fault whose window they fell
in.

Recovery. Every ``--tick-s`` the loop is *normal* when, since the previous tick and now: the
controller's state came (the last within ``fresh`` = max(0.5 s, 5 revolutions)) and every
one was mode ``adaptive``, without ``watchdog`` or ``diverged``, its largest error amplitude
within the converged error; the allocator's state came within ``fresh``, without
``watchdog``; ``monitor/metrics`` came within ``fresh``, for a revolution at most
``--max-lag`` behind the plant's latest block. A fault's **recovery time** runs from its
start (the kill, the SIGSTOP, the filling, the first forged block) to the first tick from
which the loop stays normal for ``--hold-s`` without a break, inside the fault's window
(until the next fault; for the crack's plant restart, until the onset): 0 when it never
disturbed the loop, ``not recovered`` when no such stretch began in the window. ``back`` is
the killed service's new process on the bus (its token; the router: its port). ``upsets
later`` counts disturbances after the recovery inside the window.

Totals: alerts lost (every alert heard live on ``monitor/alerts`` must be in ``meshguard alerts
--history`` at the end, goal 0; those only in the history were published while the bench's
session was cut off), the true alarm and whether the history has it, false alarms (goal 0),
warnings, every child's resident memory (sampled every 5 s: per service across its
restarts first → last and the peak, MB, and its longest-lived process's own growth from 10 s
after its start), deaths ``up`` logged that the bench did not cause, errors in ``up``'s log
and the machine's stalls (``time.sleep(1 ms)`` overshoot in a thread here,
bench/stall_probe.py).

    .venv/bin/python bench/soak.py [--duration-s 3600] [--fault-every-s 180] [--speed 10]
        [--check-s 60] [--json FILE] [--keep DIR]

Every wait has a timeout and the run ends by itself. Ctrl-C (or SIGTERM) stops it cleanly:
the plant continued, the filler deleted, ``up`` and so every child stopped, the tmpfs
unmounted; a second Ctrl-C kills ``up`` at once (its children die with it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import header, table  # noqa: E402
from stall_probe import ThreadStallProbe  # noqa: E402

from meshguard.common import config as config_mod  # noqa: E402
from meshguard.common.monitoring.fault_detection import tooth_index  # noqa: E402
from meshguard.common.transport.connect import ConnectInterrupted  # noqa: E402
from meshguard.common.transport.credentials import (  # noqa: E402
    client_config_for,
    open_session_as,
)
from meshguard.common.wire import keys  # noqa: E402
from meshguard.common.wire.messages import (  # noqa: E402
    Alert,
    AllocatorState,
    ControllerState,
    MessageError,
    Metrics,
    SampleBlock,
    decode_any,
    new_epoch,
)
from meshguard.services import procs  # noqa: E402
from meshguard.services.echo import to_json  # noqa: E402
from meshguard.services.runtime import graceful_stop  # noqa: E402
from tests.small_fs import SmallFs  # noqa: E402

log = logging.getLogger("soak")
RIG = "rig1"
SERVICES = ("plant", "allocator", "controller", "monitor")
FAULTS = ("kill plant", "kill allocator", "kill controller", "kill monitor", "kill router",
          "stop plant", "disk full", "forged stream")
NOISE_M_PER_S2 = 0.0694  # 1 % of the uncontrolled sensor rms (tests/test_closed_loop.py)
START_TIMEOUT_S = 120.0
BACK_TIMEOUT_S = 60.0  # a killed service's new process on the bus
STORE_FS_BYTES = 8 * 1024 * 1024
RSS_EVERY_S = 5.0
PROCESS_START_S = 10.0  # a process's memory while it starts is not its growth
PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 1e6
CFG = config_mod.Config()
CRACK_SPAN_DEG = (CFG.stiffness.crack_start_deg, CFG.stiffness.crack_end_deg)
CRACK_TOOTH = tooth_index(sum(CRACK_SPAN_DEG) / 2, CFG.gear.teeth)

# what a tick found wrong: bits of the timeline
REASONS = ("mode", "watchdog", "diverged", "error", "no control/state", "no allocator state",
           "no metrics", "monitor lag")
MODE, WATCHDOG, DIVERGED, ERROR, NO_CONTROL, NO_ALLOCATOR, NO_METRICS, LAG = (
    1 << i for i in range(len(REASONS)))


class Stopped(Exception):
    """Ctrl-C (or SIGTERM) before the soak began."""


def reasons(mask: int) -> str:
    return ", ".join(text for i, text in enumerate(REASONS) if mask & (1 << i)) or "–"


# -- what the viewer hears ------------------------------------------------------------------


@dataclass
class Observer:
    """The latest of every stream and what was wrong since the last tick (zenoh callback
    threads write, the tick thread reads; one lock)."""

    fresh_s: float
    max_lag: int
    error_limit: float = math.inf
    reference: list[float] | None = None  # largest error amplitudes, while measuring
    forged: set[int] = field(default_factory=set)  # the bench's own forged epochs
    lock: threading.Lock = field(default_factory=threading.Lock)
    controller: ControllerState | None = None
    controller_t: float = -math.inf
    allocator_t: float = -math.inf
    metrics_t: float = -math.inf
    metrics_rev: int = -1
    block: SampleBlock | None = None  # the latest real one
    epochs: list[tuple[float, int]] = field(default_factory=list)  # (first heard, epoch)
    alerts: list[Alert] = field(default_factory=list)
    bad: int = 0  # bits since the last tick

    def judge(self, s: ControllerState) -> int:
        worst = float(np.max(s.error_amplitude)) if s.error_amplitude.size else 0.0
        return ((MODE if s.mode != "adaptive" else 0) | (WATCHDOG if s.watchdog else 0)
                | (DIVERGED if s.diverged else 0) | (ERROR if worst > self.error_limit else 0))

    def on_sample(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            msg = decode_any(sample.payload.to_bytes(), key=str(sample.key_expr))
        except MessageError:
            return
        with self.lock:
            if isinstance(msg, SampleBlock) and msg.epoch not in self.forged:
                if self.block is None or msg.epoch != self.block.epoch:
                    self.epochs.append((now, msg.epoch))
                self.block = msg
            elif isinstance(msg, ControllerState):
                self.controller, self.controller_t = msg, now
                self.bad |= self.judge(msg)
                if self.reference is not None and msg.error_amplitude.size:
                    self.reference.append(float(np.max(msg.error_amplitude)))
            elif isinstance(msg, AllocatorState):
                self.allocator_t = now
                self.bad |= WATCHDOG if msg.watchdog else 0
            elif isinstance(msg, Metrics):
                self.metrics_t, self.metrics_rev = now, msg.rev
            elif isinstance(msg, Alert):
                self.alerts.append(msg)

    def tick(self, now: float) -> int:
        """What is wrong now or was since the last tick (0: normal)."""
        with self.lock:
            bad, self.bad = self.bad, 0
            if self.controller is None or now - self.controller_t > self.fresh_s:
                bad |= NO_CONTROL
            else:
                bad |= self.judge(self.controller)
            bad |= NO_ALLOCATOR if now - self.allocator_t > self.fresh_s else 0
            bad |= NO_METRICS if now - self.metrics_t > self.fresh_s else 0
            if self.block is not None and self.block.rev - self.metrics_rev > self.max_lag:
                bad |= LAG
        return bad


class Timeline:
    """:meth:`Observer.tick` every ``tick_s`` (a thread), and the children's resident memory
    every ``RSS_EVERY_S``: ``rss[pid] = (service, [(t, MB), …])``."""

    def __init__(self, observer: Observer, children: Callable[[], dict[int, str]],
                 tick_s: float) -> None:
        self.observer, self.children, self.tick_s = observer, children, tick_s
        self.t = array("d")
        self.mask = array("B")
        self.rss: dict[int, tuple[str, list[tuple[float, float]]]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="timeline", daemon=True)
        self._thread.start()

    def finish(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        next_rss = 0.0
        while not self._stop.wait(self.tick_s):
            now = time.monotonic()
            self.t.append(now)
            self.mask.append(self.observer.tick(now))
            if now >= next_rss:
                next_rss = now + RSS_EVERY_S
                for pid, service in self.children().items():
                    if (mb := rss_mb(pid)) is not None:
                        self.rss.setdefault(pid, (service, []))[1].append((now, mb))

    def recovery(self, t_fault: float, t_end: float, hold_s: float
                 ) -> tuple[float | None, int, int]:
        """(recovery s or None, what was wrong before it, upsets after it) of a fault at
        ``t_fault`` whose window ends at ``t_end`` (module docstring)."""
        t = np.frombuffer(self.t, dtype=np.float64)
        mask = np.frombuffer(self.mask, dtype=np.uint8)
        sel = (t >= t_fault) & (t < t_end)
        t, mask = t[sel], mask[sel]
        bad = mask != 0
        # the time of the next bad tick at or after each tick (inf: none)
        next_bad = np.minimum.accumulate(np.where(bad, t, np.inf)[::-1])[::-1]
        ok = ~bad & (next_bad > t + hold_s) & (t + hold_s <= t_end)
        if not ok.any():
            return None, int(np.bitwise_or.reduce(mask)) if mask.size else 0, 0
        i = int(np.argmax(ok))
        upsets = int(np.sum(bad[i + 1:] & ~bad[i:-1]))
        return float(t[i] - t_fault), int(np.bitwise_or.reduce(mask[:i])) if i else 0, upsets


def rss_mb(pid: int) -> float | None:
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_MB
    except (OSError, IndexError, ValueError):
        return None


def children_of(parent: int) -> dict[int, str]:
    """pid → service (``router`` or one of :data:`SERVICES`) of ``parent``'s children, from
    /proc (their command line, or their process title ``meshguard plant rig1``)."""
    found = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text().rsplit(")", 1)[1].split()
            if int(stat[1]) != parent:
                continue
            words = Path(entry.path, "cmdline").read_bytes().replace(b"\0", b" ").split()
        except (OSError, IndexError, ValueError):
            continue
        for name in ("router", *SERVICES):
            if name.encode() in words:
                found[int(entry.name)] = name
                break
    return found


# -- the run --------------------------------------------------------------------------------


@dataclass
class Fault:
    """One injected fault and what it cost (module docstring)."""

    n: int  # 0: the crack's plant restart
    kind: str
    t_s: float  # since the soak's t = 0
    detail: str = ""
    skipped: str = ""
    back_s: float | None = None
    recovery_s: float | None = None
    before: str = ""  # what was wrong before the recovery
    upsets_later: int = 0
    alarms: int = 0  # alarm-severity alerts raised in its window
    warnings: int = 0  # warning-severity alerts raised in its window
    alerts: str = ""  # alerts raised (↑) and cleared (↓) in its window, by kind
    t_mono: float = 0.0
    t_wall: float = 0.0
    t_end: float = 0.0  # monotonic end of its window

    @property
    def label(self) -> str:
        return f"#{self.n}" if self.n else "crack"

    def mark(self) -> None:
        self.t_mono, self.t_wall = time.monotonic(), time.time()


class StoreDisk:
    """The monitor's store on a tmpfs of its own (root only), filled on demand
    (tests/small_fs.py)."""

    def __init__(self, root: Path) -> None:
        self.root, self.fs, self.mounted = root, SmallFs(root), False

    def mount(self) -> str:
        """'' once mounted, else why not (``root`` is then a plain directory)."""
        self.root.mkdir(parents=True, exist_ok=True)
        if os.geteuid() != 0:
            return "not root: no tmpfs of its own"
        try:
            subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={STORE_FS_BYTES}", "tmpfs",
                            str(self.root)], check=True, capture_output=True, text=True,
                           timeout=30)
        except (OSError, subprocess.SubprocessError) as exc:
            return f"cannot mount a tmpfs: {getattr(exc, 'stderr', None) or exc}"
        self.mounted = True
        return ""

    def unmount(self) -> None:
        self.fs.free()
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.root)], capture_output=True, timeout=30)
            self.mounted = False


def write_config(path: Path, data_dir: Path, scenario: str, onset_rev: int) -> None:
    """The run's TOML, written over ``path`` at once (a restarting child reads it whole)
    and checked first."""
    partial = path.with_suffix(".partial")
    partial.write_text(f'[monitor]\ndata_dir = "{data_dir}"\n\n[plant]\n'
                       f'scenario = "{scenario}"\nfault_onset_rev = {onset_rev}\n')
    config_mod.load(partial)
    os.replace(partial, path)


class Soak:
    """One ``meshguard up`` and the faults injected into it."""

    def __init__(self, args: argparse.Namespace, work: Path, stop: threading.Event) -> None:
        self.args, self.work, self.stop = args, work, stop
        self.endpoint = f"tcp/127.0.0.1:{procs.free_port()}"
        self.state = work / "state"
        self.creds = self.state / "credentials"
        self.config = work / "soak.toml"
        self.disk = StoreDisk(work / "store")
        self.no_disk = ""
        self.up_log = work / "up.log"
        self.up: subprocess.Popen[str] | None = None
        self.session: zenoh.Session | None = None
        revs_per_s = args.speed * CFG.gear.shaft_hz
        self.observer = Observer(fresh_s=max(0.5, 5 / revs_per_s), max_lag=args.max_lag)
        self.onset_rev = max(100, int(args.check_s / 3 * revs_per_s))
        self.faults: list[Fault] = []
        self.killed: Counter[str] = Counter()  # kill -9 by the bench, per service
        self.crack: Fault | None = None
        self.crack_epoch_t: float | None = None  # the cracked plant's first block heard
        self.onset_t: float | None = None  # its block of the onset revolution heard
        self.stopped_plant: int | None = None
        self.timeline: Timeline | None = None
        self.t0 = 0.0

    # -- start-up ----------------------------------------------------------------------
    def start(self) -> None:
        self.no_disk = self.disk.mount()
        write_config(self.config, self.disk.root, "healthy", 0)
        router_up = threading.Event()
        with self.up_log.open("w") as stderr:
            self.up = procs.start(
                ["up", "--router", self.endpoint, "--state-dir", str(self.state),
                 "--credentials", str(self.creds), "--config", str(self.config), "--speed",
                 str(self.args.speed), "--control", "adaptive", "--control-start-rev",
                 str(self.args.control_start_rev), "--noise", str(NOISE_M_PER_S2),
                 "--no-dashboard", "--no-exporter"],
                stdout=subprocess.PIPE, stderr=stderr, text=True)

        def read_stdout() -> None:
            assert self.up is not None and self.up.stdout is not None
            for line in self.up.stdout:
                log.info("up: %s", line.rstrip())
                if line.startswith("router up:"):
                    router_up.set()

        threading.Thread(target=read_stdout, name="up-stdout", daemon=True).start()
        self.expect(self.wait(router_up.is_set, START_TIMEOUT_S),
                    f"meshguard up did not start its router (see {self.up_log})")
        try:
            self.session = open_session_as("viewer", self.endpoint, self.creds,
                                           stop=self.stop, log=log, timeout_s=START_TIMEOUT_S)
        except ConnectInterrupted:
            raise Stopped from None
        for topic in (keys.SENSOR_ACCEL, keys.CONTROL_STATE, keys.MONITOR_METRICS,
                      keys.MONITOR_ALERTS):
            self.session.declare_subscriber(keys.topic(RIG, topic), self.observer.on_sample)
        missing = procs.wait_alive(self.session, {(RIG, s) for s in SERVICES},
                                   timeout_s=START_TIMEOUT_S, stop=self.stop)
        self.expect(not missing, f"not up within {START_TIMEOUT_S:g} s: {sorted(missing)}")
        settled = self.args.control_start_rev + 50
        o = self.observer

        def converging() -> bool:
            with o.lock:
                return (o.controller is not None and o.controller.mode == "adaptive"
                        and o.controller.rev >= settled and o.metrics_rev >= 0)

        self.expect(self.wait(converging, START_TIMEOUT_S), f"the controller was not "
                    f"adaptive at revolution {settled} within {START_TIMEOUT_S:g} s"
                    + self.controller_said())
        with o.lock:
            o.reference = []
        self.stop.wait(self.args.reference_s)
        with o.lock:
            ref, o.reference, last = o.reference, None, o.controller
        self.expect(bool(ref) and last is not None and last.mode == "adaptive",
                    "the controller left adaptive control in the reference window"
                    + self.controller_said())
        o.error_limit = self.args.error_factor * float(np.median(ref))
        log.info("converged error: %.4g m/s² (%g × the median of %d revolutions)",
                 o.error_limit, self.args.error_factor, len(ref or []))
        self.t0 = time.monotonic()
        self.timeline = Timeline(o, self.children, self.args.tick_s)

    def controller_said(self) -> str:
        with self.observer.lock:
            last = self.observer.controller
        said = "no controller state heard" if last is None else (
            f"its last state: revolution {last.rev}, mode {last.mode}"
            + (", diverged" if last.diverged else ""))
        return (f" ({said}); on a busy machine (up's log: 'plant stalled', watchdog ramps) "
                f"try later or a lower --speed")

    def expect(self, ok: bool, failure: str) -> None:
        if self.stop.is_set():
            raise Stopped
        if not ok:
            raise RuntimeError(failure)

    def wait(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``condition`` until it holds (True), ``timeout_s`` or stop (False)."""
        deadline = time.monotonic() + timeout_s
        while not self.stop.is_set():
            if condition():
                return True
            if time.monotonic() > deadline:
                return False
            self.stop.wait(0.05)
        return False

    def children(self) -> dict[int, str]:
        return children_of(self.up.pid) if self.up is not None else {}

    def pid_of(self, service: str) -> int | None:
        pids = [p for p, s in self.children().items() if s == service]
        return pids[0] if len(pids) == 1 else None

    # -- the faults -------------------------------------------------------------------
    def run(self) -> None:
        a = self.args
        for n in range(int((a.duration_s - a.check_s) // a.fault_every_s)):
            if not self.until(self.t0 + n * a.fault_every_s):
                return
            fault = Fault(n + 1, FAULTS[n % len(FAULTS)], time.monotonic() - self.t0)
            log.info("fault %d at %.0f s: %s", fault.n, fault.t_s, fault.kind)
            self.faults.append(fault)
            {"stop plant": self.stop_plant, "disk full": self.disk_full,
             "forged stream": self.forge}.get(fault.kind, self.kill_fault)(fault)
        if self.until(self.t0 + a.duration_s - a.check_s):
            self.install_crack()
            self.until(self.t0 + a.duration_s)

    def until(self, t: float) -> bool:
        """Wait until monotonic ``t``; False if stopped (or ``up`` died) meanwhile."""
        while not self.stop.is_set():
            if self.up is not None and self.up.poll() is not None:
                log.error("meshguard up exited (%s)", procs.exit_reason(self.up.returncode))
                self.stop.set()
                break
            if (left := t - time.monotonic()) <= 0:
                return True
            self.stop.wait(min(left, 0.5))
        return False

    def kill_fault(self, fault: Fault) -> None:
        service = fault.kind.split()[-1]
        if (pid := self.pid_of(service)) is None:
            fault.skipped = f"no single {service} process found"
            return
        fault.mark()
        fault.detail, fault.back_s = self.kill(service, pid)

    def kill(self, service: str, pid: int) -> tuple[str, float | None]:
        """``kill -9`` of ``pid``: what happened, and when its successor was back (s)."""
        t = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        self.killed[service] += 1
        if service == "router":
            port = int(self.endpoint.rsplit(":", 1)[1])
            back = lambda: (self.pid_of("router") not in (None, pid)  # noqa: E731
                            and procs.port_accepts("127.0.0.1", port))
        else:
            session = self.session
            assert session is not None
            back = lambda: any(a.service == service and a.pid != pid  # noqa: E731
                               for a in procs.alive(session, RIG, timeout_s=0.5))
        if not self.wait(back, BACK_TIMEOUT_S):
            return f"{service} pid {pid} killed, not back", None
        return f"{service} pid {pid} → {self.pid_of(service)}", time.monotonic() - t

    def stop_plant(self, fault: Fault) -> None:
        if (pid := self.pid_of("plant")) is None:
            fault.skipped = "no single plant process found"
            return
        fault.mark()
        os.kill(pid, signal.SIGSTOP)
        self.stopped_plant = pid
        try:
            self.stop.wait(self.args.stop_s)
        finally:
            self.continue_plant()
        fault.detail = f"plant pid {pid}, SIGSTOP, {self.args.stop_s:g} s, SIGCONT"

    def continue_plant(self) -> None:
        if self.stopped_plant is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.stopped_plant, signal.SIGCONT)
            self.stopped_plant = None

    def disk_full(self, fault: Fault) -> None:
        if not self.disk.mounted:
            fault.skipped = f"skipped: {self.no_disk}"
            return
        fault.mark()
        self.disk.fs.fill()
        size_mb = self.disk.fs.filler.stat().st_size / 1e6
        try:
            self.stop.wait(self.args.disk_full_s / 6)
            killed = ""
            if (pid := self.pid_of("controller")) is not None and not self.stop.is_set():
                killed, _ = self.kill("controller", pid)
            self.stop.wait(max(0.0, fault.t_mono + self.args.disk_full_s - time.monotonic()))
        finally:
            self.disk.fs.free()
        fault.detail = (f"filler {size_mb:.1f} MB for {self.args.disk_full_s:g} s, meanwhile "
                        f"{killed or 'no controller to kill'}")

    def forge(self, fault: Fault) -> None:
        """Valid-looking blocks as the rig's own sensor (module docstring)."""
        with self.observer.lock:
            real = self.observer.block
        if real is None:
            fault.skipped = "no real block heard to imitate"
            return
        jumped, duplicated = new_epoch(), new_epoch()
        with self.observer.lock:
            self.observer.forged.update((jumped, duplicated))
        spr, n = real.samples_per_rev, real.n
        rate = self.args.speed * real.fs_hz / n  # the plant's blocks per second
        half = self.args.forge_s / 2
        seq = {jumped: 0, duplicated: 0}
        index = {jumped: real.first_index + 1000 * spr,
                 duplicated: real.first_index + 2000 * spr}
        done = sent = 0
        conf = client_config_for(self.creds, "sensor", self.endpoint, rig=RIG,
                                 connect_timeout_ms=10_000)
        with zenoh.open(conf) as session:
            pub = session.declare_publisher(keys.topic(RIG, keys.SENSOR_ACCEL))
            fault.mark()
            while not self.stop.is_set() and (
                    elapsed := time.monotonic() - fault.t_mono) < 2 * half:
                epoch = jumped if elapsed < half else duplicated
                for _ in range(int(elapsed * rate) + 1 - done):
                    first = index[epoch]
                    angle = real.angle_rad + 2 * math.pi * (first - real.first_index) / spr
                    for _ in range(1 if epoch == jumped else 2):
                        pub.put(SampleBlock(
                            rig=RIG, epoch=epoch, seq=seq[epoch], first_index=first,
                            fs_hz=real.fs_hz, samples_per_rev=spr, angle_rad=angle,
                            samples=real.samples).encode())
                        seq[epoch] += 1
                        sent += 1
                    jump = epoch == jumped and seq[epoch] % 8 == 0
                    index[epoch] += n + (3 * spr if jump else 0)
                    done += 1
                self.stop.wait(0.005)
            pub.undeclare()
        fault.detail = (f"{sent} blocks as sensor of {RIG}, epochs {jumped:x} (jumped), "
                        f"{duplicated:x} (duplicated)")

    def install_crack(self) -> None:
        """The check phase: the plant restarted with the crack (module docstring)."""
        fault = Fault(0, "crack: restart plant", time.monotonic() - self.t0)
        self.crack = fault
        write_config(self.config, self.disk.root, "cracked", self.onset_rev)
        o = self.observer
        with o.lock:
            epochs_before = len(o.epochs)
        if (pid := self.pid_of("plant")) is None:
            fault.skipped = "no single plant process found: no crack"
            return
        fault.mark()
        fault.detail, fault.back_s = self.kill("plant", pid)
        fault.detail += f", cracked from rev {self.onset_rev}"

        def onset() -> bool:
            with o.lock:
                if len(o.epochs) > epochs_before and self.crack_epoch_t is None:
                    self.crack_epoch_t = o.epochs[epochs_before][0]
                return (self.crack_epoch_t is not None and o.block is not None
                        and o.block.epoch == o.epochs[epochs_before][1]
                        and o.block.rev >= self.onset_rev)

        if self.wait(onset, self.args.check_s):
            self.onset_t = time.monotonic()

    # -- the end ----------------------------------------------------------------------
    def history(self) -> tuple[list[dict[str, Any]] | None, str]:
        """``meshguard alerts --history --json`` of the rig (None and why, if it failed)."""
        try:
            proc = subprocess.run(procs.meshguard_argv(
                "alerts", "--history", "--json", "--router", self.endpoint, "--state-dir",
                str(self.state), "--credentials", str(self.creds), "--rig", RIG,
                "--timeout", "10"), capture_output=True, text=True, timeout=120,
                stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            return None, "meshguard alerts --history did not finish within 120 s"
        if proc.returncode != 0:
            return None, f"FAILED, exit {proc.returncode}: {proc.stderr.strip()[-500:]}"
        return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()], ""

    def close(self) -> list[int]:
        """Stop everything; the children still alive after ``up`` stopped (then killed)."""
        self.continue_plant()
        self.disk.fs.free()
        if self.timeline is not None:
            self.timeline.finish()
        seen = set(self.timeline.rss if self.timeline else ()) | set(self.children())
        if self.session is not None:
            self.session.close()
        if self.up is not None:
            if self.up.poll() is None:
                self.up.send_signal(signal.SIGTERM)
            try:
                self.up.wait(timeout=60)
            except subprocess.TimeoutExpired:
                procs.kill(self.up)
            if self.up.stdout is not None:
                self.up.stdout.close()
        deadline = time.monotonic() + 15
        while any(rss_mb(p) is not None for p in seen) and time.monotonic() < deadline:
            time.sleep(0.1)
        leftover = sorted(p for p in seen if rss_mb(p) is not None)  # a zombie has no pages
        for pid in leftover:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.disk.unmount()
        return leftover


# -- the report -----------------------------------------------------------------------------


def windows(soak: Soak, alerts: list[dict[str, Any]]) -> Counter[tuple[str, str]]:
    """(kind, the window it was raised in: ``start``, ``#n`` or ``crack``) of ``alerts``."""
    marks = [(f.t_wall, f.label) for f in [*soak.faults, soak.crack] if f and f.t_wall]
    return Counter((a["kind"] + (f" tooth {a['tooth']}" if a.get("tooth") is not None else ""),
                    max(((t, label) for t, label in marks if a["t_ns"] / 1e9 >= t),
                        default=(0.0, "start"))[1]) for a in alerts)


def by_kind(counts: Counter[tuple[str, str]]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for (kind, window), n in sorted(counts.items()):
        out.setdefault(kind, {})[window] = n
    return out


def summarize(soak: Soak, history: list[dict[str, Any]] | None, history_error: str,
              stalls: str, leftover: list[int]) -> dict[str, Any]:
    """Everything the report prints (and ``--json`` writes)."""
    timeline, now = soak.timeline, time.monotonic()
    assert timeline is not None
    rows = [f for f in [*soak.faults, soak.crack] if f and not f.skipped]
    live = {a.id: to_json(a) for a in soak.observer.alerts}
    stored = {a["id"]: a for a in history or []}
    every = {**stored, **live}
    for f, following in zip(rows, [*rows[1:], None], strict=True):
        f.t_end = min(now, following.t_mono if following else (soak.onset_t or now))
        f.recovery_s, before, f.upsets_later = timeline.recovery(f.t_mono, f.t_end,
                                                                 soak.args.hold_s)
        f.before = reasons(before)
        end_wall = f.t_wall + f.t_end - f.t_mono
        inside = [a for a in every.values() if f.t_wall <= a["t_ns"] / 1e9 < end_wall]
        kinds = Counter(a["kind"] + ("↓" if a["cleared"] else "↑") for a in inside)
        f.alerts = " ".join(k if c == 1 else f"{k}×{c}" for k, c in sorted(kinds.items()))
        f.alarms = sum(not a["cleared"] and a["severity"] == "alarm" for a in inside)
        f.warnings = sum(not a["cleared"] and a["severity"] == "warning" for a in inside)
    # the true alarm: the first tooth_fault alarm of the cracked epoch from the onset on
    raised = sorted((a for a in every.values() if not a["cleared"]), key=lambda a: a["t_ns"])
    crack_wall = (None if soak.crack is None or soak.crack_epoch_t is None else
                  soak.crack.t_wall + soak.crack_epoch_t - soak.crack.t_mono)
    cracked = [a for a in raised if crack_wall is not None and a["t_ns"] / 1e9 >= crack_wall
               and a["rev"] >= soak.onset_rev]
    true = next((a for a in cracked if a["kind"] == "tooth_fault"
                 and a["severity"] == "alarm"), None)
    crack_indicators = [a for a in cracked if a["kind"] == "indicator_excursion"]
    # a forged stream's own alarm is true: two live streams on the rig (one expected a forgery)
    forged = [(f.t_wall, f.t_wall + f.t_end - f.t_mono) for f in soak.faults
              if f.kind == "forged stream"]
    conflicts = [a for a in raised if a["kind"] == "sensor_conflict"
                 and any(lo <= a["t_ns"] / 1e9 < hi for lo, hi in forged)]
    false = [a for a in raised if a["severity"] == "alarm" and a is not true
             and a not in crack_indicators and a not in conflicts]
    memory = []
    for service in ("router", *SERVICES):
        runs = sorted((s for name, s in timeline.rss.values() if name == service and s),
                      key=lambda s: s[0][0])
        if runs:  # a process's own growth: from its first sample 10 s after its start
            grown = [[x for x in s if x[0] >= s[0][0] + PROCESS_START_S] or s[-1:]
                     for s in runs]
            longest = max(grown, key=lambda s: s[-1][0] - s[0][0])
            memory.append({"child": service, "processes": len(runs),
                           "first_mb": runs[0][0][1], "last_mb": runs[-1][-1][1],
                           "peak_mb": max(mb for s in runs for _, mb in s),
                           "longest_mb": (longest[0][1], longest[-1][1]),
                           "longest_min": (longest[-1][0] - longest[0][0]) / 60,
                           "samples": [[round(t - soak.t0, 1), round(mb, 1)]
                                       for s in runs for t, mb in s]})
    text = soak.up_log.read_text(errors="replace") if soak.up_log.exists() else ""
    deaths = Counter(re.findall(r"\] WARNING (\w+)(?: of rig \S+)? died \(", text))
    caused = soak.killed
    return {
        "faults": [asdict(f) for f in sorted([*soak.faults, *([soak.crack] if soak.crack
                                                               else [])], key=lambda f: f.t_s)],
        "error_limit_m_per_s2": soak.observer.error_limit, "onset_rev": soak.onset_rev,
        "alerts_live": len(live), "alerts_history": None if history is None else len(stored),
        "history_error": history_error,
        "alerts_lost": sorted(set(live) - set(stored)) if history is not None else [],
        "history_only": sorted(set(stored) - set(live)),
        "true_alarm": true, "true_alarm_in_history": bool(true and true["id"] in stored),
        "crack_indicator_alarms": crack_indicators, "forgery_alarms": conflicts,
        "false_alarms": false,
        "false_by_kind": by_kind(windows(soak, false)),
        "warnings_by_kind": by_kind(windows(soak, [a for a in raised
                                                   if a["severity"] == "warning"])),
        "alert_counts": sorted(Counter(
            (a["kind"], "cleared" if a["cleared"] else a["severity"],
             "live" if i in live else "history only") for i, a in every.items()).items()),
        "memory": memory,
        "unexpected_deaths": {s: deaths[s] - caused[s] for s in deaths if deaths[s] > caused[s]},
        "log_errors": [line for line in text.splitlines()
                       if " ERROR " in line or "Traceback" in line][:20],
        "leftover_pids": leftover, "stalls": stalls}


def print_report(r: dict[str, Any]) -> None:
    rows, details = [], []
    for f in r["faults"]:
        label = f"#{f['n']}" if f["n"] else "crack"
        if f["skipped"]:
            rows.append([label, f"{f['t_s']:.0f}", f["kind"], f["skipped"], *[""] * 5])
            continue
        rows.append([label, f"{f['t_s']:.0f}", f["kind"],
                     "–" if f["back_s"] is None else f"{f['back_s']:.1f}",
                     "not recovered" if f["recovery_s"] is None else f"{f['recovery_s']:.1f}",
                     f["before"], str(f["upsets_later"]), str(f["alarms"]),
                     str(f["warnings"])])
        details.append(f"  {label} {f['kind']}: {f['detail']}; alerts {f['alerts'] or 'none'}")
    print(table(rows, ["#", "t s", "fault", "back s", "recovery s", "wrong before recovery",
                       "upsets later", "alarms", "warnings"]))
    print("\n".join(details))
    print(f"\n  converged error ≤ {r['error_limit_m_per_s2']:.4g} m/s²; the crack from rev "
          f"{r['onset_rev']} of the cracked plant's epoch (tooth {CRACK_TOOTH}, "
          f"{CRACK_SPAN_DEG[0]:g}°–{CRACK_SPAN_DEG[1]:g}°)")
    lost = r["alerts_lost"]
    print(f"  alerts: {r['alerts_live']} heard live, "
          f"{'?' if r['alerts_history'] is None else r['alerts_history']} in the history; "
          f"LOST (live, not in the history): {len(lost)}{f' {lost}' if lost else ''}; only "
          f"in the history: {len(r['history_only'])}")
    if r["history_error"]:
        print(f"  history: {r['history_error']}")
    if a := r["true_alarm"]:
        angle = "–" if a["angle_deg"] is None else f"{a['angle_deg']:.1f}°"
        print(f"  true alarm: tooth_fault rev {a['rev']}, tooth {a['tooth']}, {angle}; in the "
              f"history: {'yes' if r['true_alarm_in_history'] else 'NO'}")
    else:
        print("  true alarm: MISSING (no tooth_fault alarm in the cracked epoch)")
    if r["crack_indicator_alarms"]:
        names = sorted({a["message"].split(" = ")[0].removeprefix("Indicator ")
                        for a in r["crack_indicator_alarms"]})
        print(f"  the crack's indicator alarms: {len(names)} ({', '.join(names)})")

    def listing(groups: dict[str, dict[str, int]]) -> str:
        return "".join(f"\n    {kind} ×{sum(w.values())} (" + ", ".join(
            name if n == 1 else f"{name} ×{n}" for name, n in w.items()) + ")"
            for kind, w in groups.items()) or " none"

    print(f"  the forged streams' sensor_conflict alarms: {len(r['forgery_alarms'])} "
          f"(one a forgery expected)")
    print(f"  FALSE ALARMS: {len(r['false_alarms'])}{listing(r['false_by_kind'])}")
    print(f"  warnings raised:{listing(r['warnings_by_kind'])}")
    print(table([[*key, str(n)] for key, n in r["alert_counts"]],
                ["alert kind", "raised/cleared", "heard", "count"], "    "))
    print(table([[m["child"], str(m["processes"]), f"{m['first_mb']:.0f} → {m['last_mb']:.0f}",
                  f"{m['peak_mb']:.0f}", "{:.0f} → {:.0f}".format(*m["longest_mb"]),
                  f"{m['longest_min']:.1f}"] for m in r["memory"]],
                ["child", "processes", "RSS MB first → last", "peak", "longest process MB",
                 "over min"], "    "))
    print("  deaths up logged that the bench did not cause: " + (", ".join(
        f"{s} ×{c}" for s, c in r["unexpected_deaths"].items()) or "none"))
    if r["log_errors"]:
        print("  errors in up's log:" + "".join(f"\n    {x}" for x in r["log_errors"]))
    if r["leftover_pids"]:
        print(f"  children alive after up stopped (killed): {r['leftover_pids']}")
    print(f"  stalls: {r['stalls']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add = parser.add_argument
    add("--duration-s", type=float, default=3600.0,
        help="the soak after start-up, the check phase included (3600)")
    add("--fault-every-s", type=float, default=180.0, help="(180)")
    add("--check-s", type=float, default=60.0, help="the last phase: the crack, no fault (60)")
    add("--speed", type=float, default=10.0, help="× real time (10)")
    add("--control-start-rev", type=int, default=10, help="(10)")
    add("--stop-s", type=float, default=2.0, help="the plant stopped (2)")
    add("--disk-full-s", type=float, default=30.0, help="the store's disk full (30)")
    add("--forge-s", type=float, default=3.0, help="the forged stream (3)")
    add("--reference-s", type=float, default=10.0,
        help="undisturbed running that fixes the converged error (10)")
    add("--error-factor", type=float, default=4.0,
        help="converged error: this × the reference median (4)")
    add("--hold-s", type=float, default=5.0, help="recovered: normal this long (5)")
    add("--tick-s", type=float, default=0.1, help="judging period (0.1)")
    add("--max-lag", type=int, default=50, help="monitor lag (revolutions) still normal (50)")
    add("--json", metavar="FILE", help="also write the report as JSON")
    add("--keep", metavar="DIR", help="run in DIR and keep it (up's log, the state); "
        "default: a temporary directory, removed")
    args = parser.parse_args()
    if args.duration_s <= args.check_s:
        parser.error(f"--duration-s {args.duration_s:g} must exceed --check-s {args.check_s:g}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    print(header(f"meshguard up soak with faults: {args.duration_s:g} s at {args.speed:g}×, "
                 f"a fault every {args.fault_every_s:g} s"), flush=True)
    work = Path(args.keep).resolve() if args.keep else Path(tempfile.mkdtemp(
        prefix="meshguard-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    soak: Soak | None = None

    def force() -> None:
        if soak is not None and soak.up is not None:
            soak.continue_plant()
            procs.kill(soak.up)

    report = None
    try:
        with graceful_stop(on_force=force) as stop:
            soak = Soak(args, work, stop)
            probe = None
            history, error = None, "not asked: stopped early"
            try:
                soak.start()
                probe = ThreadStallProbe().start()
                soak.run()
                if not stop.is_set():
                    history, error = soak.history()
            except Stopped:
                pass
            except RuntimeError as exc:
                print(f"soak: error: {exc}", file=sys.stderr)
                return 1
            finally:
                stalls = probe.finish().text() if probe is not None else "not measured"
                leftover = soak.close()
            if soak.timeline is not None:
                report = summarize(soak, history, error, stalls, leftover)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    if report is None:
        print("stopped before the soak began: nothing to report")
        return 130
    if stop.is_set():
        print("  (stopped early: the figures cover the run so far)")
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
