"""A soak with faults: ``meshguard up`` (one rig) for ``--duration-s`` with a fault every
``--fault-every-s``, and what it cost.

The run: ``meshguard up --speed 10`` (plant paced at 10× real time), adaptive control from
``--control-start-rev`` (10), 1 % sensor noise (0.0694 m/s², 1 % of the uncontrolled sensor
rms, as tests/test_closed_loop.py), no dashboard or exporter, a fresh state directory, the
monitor's store (``monitor.data_dir`` of a ``--config`` TOML) on a small tmpfs the bench mounts
when it runs as root. The bench listens as the run's fleet-wide ``viewer`` identity.

Timeline. Start-up (every service's liveliness token, the controller adaptive and past its
first transient, metrics flowing), then ``--reference-s`` (10 s) of undisturbed running that
fixes the *converged error*: ``--error-factor`` (4) × the median, over those revolutions, of
the controller's largest error amplitude at its orders. That is the soak's t = 0. Faults at
t = 0, T, 2T, … (T = ``--fault-every-s``), cycling through :data:`FAULTS`:

- ``kill -9`` of the plant, the allocator, the controller, the monitor, the router (each
  its own fault; ``up`` restarts it, the services reconnect to a restarted router);
- the plant stopped for ``--stop-s`` (2 s: SIGSTOP, then SIGCONT);
- the store's disk full for ``--disk-full-s`` (30 s: a file fills the tmpfs, then is
  deleted); without root (no tmpfs) this fault is skipped and its row says so;
- a forged stream from a stolen sensor identity: with the rig's own sensor credentials
  (``<state>/credentials/rig1/sensor.json``) the bench publishes, for ``--forge-s`` (3 s) at
  the plant's block rate, valid sample blocks (the latest real samples, the right sample rate
  and shaft angles) on ``meshguard/rig1/sensor/accel``: first a new epoch whose indices run
  1000 revolutions ahead of the real stream and jump 3 revolutions every 8th block, then
  another new epoch whose every block is sent twice (duplicate indices).

The last ``--check-s`` (60 s) have no injected fault: the crack. The bench rewrites the
``[plant]`` section of the TOML to the ``cracked`` scenario (10 % stiffness loss over
180°–200°, tooth 8) with ``fault_onset_rev`` = a third of the check phase in revolutions
(2000 at 10×) and restarts the plant (``kill -9``; ``up`` restarts it with that
configuration). Why not one onset for the whole run: a plant's revolution clock starts from 0
at every (re)start (a new stream epoch), so with the plant killed in every cycle of faults
one onset would crack the gear afresh in every plant epoch that lasts long enough, each a
raise (and a return to normal after the next restart) of its own. So the gear is healthy
while faults are injected -- every tooth-fault alarm then is false, by construction -- and
cracks once, at a known revolution of a known plant epoch, in a phase without faults.

Which alarms are true. Exactly one is expected: the first ``tooth_fault`` raised at alarm
severity by the monitor in the cracked plant's epoch, at a revolution ≥ the onset (arriving
after the crack epoch's first block); its tooth and angle are shown beside the crack's
(tooth 8, 180°–200°). ``indicator_excursion`` alarms raised in that epoch from the onset
on are the crack's too (the gear's condition did change) and are listed as such. Every other
alarm-severity raise is a **false alarm** (a second ``tooth_fault`` raise of the one crack
included). Warnings (``watchdog``, ``sensor_gap``, ``store_failed``, ``actuator_saturation``,
a warning-severity ``tooth_fault``) are listed by kind with the fault whose window they
fell in, not counted as false alarms.

Recovery. Every ``--tick-s`` (0.1 s) the bench judges the loop *normal* when, since the
previous tick and now: the controller's ``control/state`` came (the last within ``fresh``
= max(0.5 s, 5 revolutions)) and every one was mode ``adaptive`` (not off, identify or
safe), without ``watchdog`` or ``diverged``, with its largest error amplitude within the
converged error; the allocator's ``control/state`` came within ``fresh``, without
``watchdog``; ``monitor/metrics`` came within ``fresh``, for a revolution at most
``--max-lag`` (50) revolutions behind the plant's latest block. A fault's **recovery time**
is from the fault's start (the kill, the SIGSTOP, the filling, the first forged block) to the
first tick from which the loop is normal for ``--hold-s`` (5 s) without a break, within the
fault's window (until the next fault; for the crack's plant restart, until the onset); 0
when the fault never disturbed it, ``not recovered`` when no such stretch began in the
window. ``back`` is the killed service's new process on the bus (its liveliness token; the
router: its port accepting again). ``upsets later`` counts disturbances after the recovery
within the window (the machine's own stalls trip the allocator's watchdog now and then).

Totals: alerts lost (every alert heard live on ``monitor/alerts`` must be in ``meshguard
alerts --history`` at the end, goal 0; those only in the history were published while the
bench's session was cut off, e.g. by the router's restart), the true alarm (and whether the
history has it), false alarms (goal 0), the warnings; every child's resident memory, first
sample after start-up → last (MB; per service, across its restarts, and its longest-lived
process's own growth), deaths ``up`` logged that the bench did not cause, and the machine's
own stalls (``time.sleep(1 ms)`` overshoot in a thread here, bench/stall_probe.py).

    .venv/bin/python bench/soak.py [--duration-s 3600] [--fault-every-s 180] [--speed 10]
        [--check-s 60] [--json FILE] [--keep DIR]

Every wait has a timeout; the run ends by itself; Ctrl-C (or SIGTERM) stops it cleanly
(the plant is continued, the filler deleted, ``up`` and so every child stopped, the tmpfs
unmounted); a second Ctrl-C kills ``up`` at once (its children die with it). The figures are
this machine's with whatever else runs on it (the header prints the load).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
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
from dataclasses import dataclass, field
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
PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 1e6
CFG = config_mod.Config()
SHAFT_HZ = CFG.gear.shaft_hz
CRACK_SPAN_DEG = (CFG.stiffness.crack_start_deg, CFG.stiffness.crack_end_deg)
CRACK_TOOTH = tooth_index(sum(CRACK_SPAN_DEG) / 2, CFG.gear.teeth)

# what a tick found wrong (bits of the timeline)
NOT_ADAPTIVE, WATCHDOG, DIVERGED, ERROR, NO_CONTROL, NO_ALLOCATOR, NO_METRICS, LAG = (
    1 << i for i in range(8))
REASONS = {NOT_ADAPTIVE: "mode", WATCHDOG: "watchdog", DIVERGED: "diverged", ERROR: "error",
           NO_CONTROL: "no control/state", NO_ALLOCATOR: "no allocator state",
           NO_METRICS: "no metrics", LAG: "monitor lag"}


class Stopped(Exception):
    """Ctrl-C (or SIGTERM) before the soak began."""


def reasons(mask: int) -> str:
    return ", ".join(text for bit, text in REASONS.items() if mask & bit) or "–"


# -- what the viewer hears ------------------------------------------------------------------


@dataclass
class Observer:
    """The latest of every stream and what was wrong since the last tick (zenoh callback
    threads write, the tick thread reads; one lock)."""

    fresh_s: float
    max_lag: int
    error_limit: float = math.inf
    reference: list[float] | None = None  # largest error amplitudes while measuring
    forged: set[int] = field(default_factory=set)  # the bench's own forged epochs
    lock: threading.Lock = field(default_factory=threading.Lock)
    controller: ControllerState | None = None
    controller_t: float = -math.inf
    allocator_t: float = -math.inf
    allocator_watchdog: bool = False
    metrics_t: float = -math.inf
    metrics_rev: int = -1
    block: SampleBlock | None = None  # the latest real one
    epochs: list[tuple[float, int]] = field(default_factory=list)  # (first heard, epoch)
    alerts: list[tuple[float, Alert]] = field(default_factory=list)  # (heard, alert)
    bad: int = 0  # bits since the last tick

    def judge(self, s: ControllerState) -> int:
        worst = float(np.max(s.error_amplitude)) if s.error_amplitude.size else 0.0
        return ((NOT_ADAPTIVE if s.mode != "adaptive" else 0) | (WATCHDOG if s.watchdog else 0)
                | (DIVERGED if s.diverged else 0) | (ERROR if worst > self.error_limit else 0))

    def on_sample(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            msg = decode_any(sample.payload.to_bytes(), key=str(sample.key_expr))
        except MessageError:
            return
        with self.lock:
            if isinstance(msg, SampleBlock):
                if msg.epoch in self.forged:
                    return
                if self.block is None or msg.epoch != self.block.epoch:
                    self.epochs.append((now, msg.epoch))
                self.block = msg
            elif isinstance(msg, ControllerState):
                self.controller, self.controller_t = msg, now
                self.bad |= self.judge(msg)
                if self.reference is not None and msg.error_amplitude.size:
                    self.reference.append(float(np.max(msg.error_amplitude)))
            elif isinstance(msg, AllocatorState):
                self.allocator_t, self.allocator_watchdog = now, msg.watchdog
                self.bad |= WATCHDOG if msg.watchdog else 0
            elif isinstance(msg, Metrics):
                self.metrics_t, self.metrics_rev = now, msg.rev
            elif isinstance(msg, Alert):
                self.alerts.append((now, msg))

    def tick(self, now: float) -> int:
        """What is wrong now or was since the last tick (0: normal)."""
        with self.lock:
            bad, self.bad = self.bad, 0
            if now - self.controller_t > self.fresh_s or self.controller is None:
                bad |= NO_CONTROL
            else:
                bad |= self.judge(self.controller)
            if now - self.allocator_t > self.fresh_s:
                bad |= NO_ALLOCATOR
            if now - self.metrics_t > self.fresh_s:
                bad |= NO_METRICS
            if self.block is not None and self.block.rev - self.metrics_rev > self.max_lag:
                bad |= LAG
        return bad


class Timeline:
    """Ticks of :meth:`Observer.tick` (a thread) and the children's memory every
    ``RSS_EVERY_S`` (``rss[pid] = [service, first MB, last MB, first t, last t]``)."""

    def __init__(self, observer: Observer, children: Callable[[], dict[int, str]],
                 tick_s: float) -> None:
        self.observer, self.children, self.tick_s = observer, children, tick_s
        self.t = array("d")
        self.mask = array("B")
        self.rss: dict[int, list[Any]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="timeline", daemon=True)

    def start(self) -> Timeline:
        self._thread.start()
        return self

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
                self.sample_rss(now)

    def sample_rss(self, now: float) -> None:
        for pid, service in self.children().items():
            mb = rss_mb(pid)
            if mb is None:
                continue
            entry = self.rss.setdefault(pid, [service, mb, mb, now, now])
            entry[2], entry[4] = mb, now

    def recovery(self, t_fault: float, t_end: float, hold_s: float
                 ) -> tuple[float | None, int, int]:
        """(recovery s or None, what was wrong before it, upsets after it) of a fault at
        ``t_fault`` whose window ends at ``t_end`` (module docstring)."""
        t = np.frombuffer(self.t, dtype=np.float64)
        mask = np.frombuffer(self.mask, dtype=np.uint8)
        sel = (t >= t_fault) & (t < t_end)
        t, mask = t[sel], mask[sel]
        if not t.size:
            return None, 0, 0
        bad = mask != 0
        # index of the next bad tick at or after each tick (len(t): none)
        idx = np.where(bad, np.arange(t.size), t.size)
        next_bad = np.minimum.accumulate(idx[::-1])[::-1]
        t_next_bad = np.append(t, np.inf)[next_bad]
        ok = ~bad & (t_next_bad > t + hold_s) & (t + hold_s <= t_end)
        if not ok.any():
            return None, int(np.bitwise_or.reduce(mask)), 0
        i = int(np.argmax(ok))
        upsets = int(np.sum(bad[i + 1:] & ~bad[i:-1])) if i + 1 < t.size else 0
        before = int(np.bitwise_or.reduce(mask[:i])) if i else 0
        return float(t[i] - t_fault), before, upsets


def rss_mb(pid: int) -> float | None:
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_MB
    except (OSError, IndexError, ValueError):
        return None


def children_of(parent: int) -> dict[int, str]:
    """pid → service (``router`` or one of :data:`SERVICES`) of ``parent``'s children, from
    /proc (their command line, or the process title ``meshguard plant rig1``)."""
    found = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text().rsplit(")", 1)[1].split()
            if int(stat[1]) != parent:
                continue
            words = Path(entry.path, "cmdline").read_bytes().replace(b"\0", b" ").decode(
                errors="replace").split()
        except (OSError, IndexError, ValueError):
            continue
        for name in ("router", *SERVICES):
            if name in words:
                found[int(entry.name)] = name
                break
    return found


# -- the run ----------------------------------------------------------------------------------


@dataclass
class FaultRecord:
    """One injected fault and what it cost (module docstring)."""

    n: int
    kind: str
    t_s: float  # since the soak's t = 0
    detail: str
    back_s: float | None = None
    recovery_s: float | None = None
    before: str = ""  # what was wrong before the recovery
    upsets_later: int = 0
    alarms: int = 0  # alarm-severity alerts raised in its window
    warnings: int = 0  # warning-severity alerts raised in its window
    alerts: str = ""  # alerts raised (↑) and cleared (↓) in its window, by kind
    skipped: str = ""
    t_mono: float = 0.0
    t_wall: float = 0.0
    t_end_mono: float = 0.0


class StoreDisk:
    """The monitor's store on a tmpfs of its own (root only): ``mount`` says why not."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.fs = SmallFs(root)
        self.mounted = False

    def mount(self) -> str | None:
        """None once mounted, else why not (then ``root`` is a plain directory)."""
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
        return None

    def unmount(self) -> None:
        self.fs.free()
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.root)], capture_output=True, timeout=30)
            self.mounted = False


def config_text(data_dir: Path, scenario: str, onset_rev: int) -> str:
    return (f'[monitor]\ndata_dir = "{data_dir}"\n\n'
            f'[plant]\nscenario = "{scenario}"\nfault_onset_rev = {onset_rev}\n')


def write_config(path: Path, text: str) -> None:
    """Write ``text`` over ``path`` at once (a restarting child reads it whole), checked."""
    partial = path.with_suffix(".partial")
    partial.write_text(text)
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
        self.up_log = work / "up.log"
        self._up_log: Any = None
        self.up: subprocess.Popen[str] | None = None
        self.session: zenoh.Session | None = None
        revs_per_s = args.speed * SHAFT_HZ
        self.observer = Observer(fresh_s=max(0.5, 5 / revs_per_s), max_lag=args.max_lag)
        self.onset_rev = max(100, int(args.check_s / 3 * revs_per_s))
        self.faults: list[FaultRecord] = []
        self.stopped_plant: int | None = None
        self.timeline: Timeline | None = None
        self.t0 = 0.0
        self.t0_wall = 0.0
        self.crack: FaultRecord | None = None
        self.crack_epoch_t: float | None = None
        self.onset_t: float | None = None
        self.no_disk = ""

    # -- start-up --------------------------------------------------------------------------
    def start(self) -> None:
        self.no_disk = self.disk.mount() or ""
        write_config(self.config, config_text(self.disk.root, "healthy", 0))
        router_up = threading.Event()
        self._up_log = self.up_log.open("w")
        self.up = procs.start(
            ["up", "--router", self.endpoint, "--state-dir", str(self.state), "--credentials",
             str(self.creds), "--config", str(self.config), "--speed", str(self.args.speed),
             "--control", "adaptive", "--control-start-rev", str(self.args.control_start_rev),
             "--noise", str(NOISE_M_PER_S2), "--no-dashboard", "--no-exporter"],
            stdout=subprocess.PIPE, stderr=self._up_log, text=True)

        def read_stdout() -> None:
            assert self.up is not None and self.up.stdout is not None
            for line in self.up.stdout:
                log.info("up: %s", line.rstrip())
                if line.startswith("router up:"):
                    router_up.set()

        threading.Thread(target=read_stdout, name="up-stdout", daemon=True).start()
        if not self.wait(router_up.is_set, START_TIMEOUT_S):
            self.check_stop()
            raise RuntimeError(f"meshguard up did not start its router (see {self.up_log})")
        try:
            self.session = open_session_as("viewer", self.endpoint, self.creds,
                                           stop=self.stop, log=log, timeout_s=START_TIMEOUT_S)
        except ConnectInterrupted:
            raise Stopped from None
        for topic in (keys.SENSOR_ACCEL, keys.CONTROL_STATE, keys.MONITOR_METRICS,
                      keys.MONITOR_ALERTS):
            self.session.declare_subscriber(keys.topic(RIG, topic), self.observer.on_sample)
        if procs.wait_alive(self.session, {(RIG, s) for s in SERVICES},
                            timeout_s=START_TIMEOUT_S, stop=self.stop):
            self.check_stop()
            raise RuntimeError(f"not every service came up within {START_TIMEOUT_S:g} s")
        settled = self.args.control_start_rev + 50

        def converging() -> bool:
            o = self.observer
            with o.lock:
                return (o.controller is not None and o.controller.mode == "adaptive"
                        and o.controller.rev >= settled and o.metrics_rev >= 0)

        if not self.wait(converging, START_TIMEOUT_S):
            self.check_stop()
            raise RuntimeError(f"the controller was not adaptive at revolution {settled} "
                               f"within {START_TIMEOUT_S:g} s")
        with self.observer.lock:
            self.observer.reference = []
        self.stop.wait(self.args.reference_s)
        self.check_stop()
        with self.observer.lock:
            ref, self.observer.reference = self.observer.reference or [], None
            if not ref:
                raise RuntimeError("no controller state during the reference window")
            self.observer.error_limit = self.args.error_factor * float(np.median(ref))
        log.info("converged error: %.4g m/s² (%g × the median of %d revolutions)",
                 self.observer.error_limit, self.args.error_factor, len(ref))
        self.t0, self.t0_wall = time.monotonic(), time.time()
        self.timeline = Timeline(self.observer, self.children, self.args.tick_s).start()

    def check_stop(self) -> None:
        if self.stop.is_set():
            raise Stopped

    def wait(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``condition`` until true (True), ``timeout_s`` or stop (False)."""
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

    # -- the faults -----------------------------------------------------------------------
    def run(self) -> None:
        every, duration, check = (self.args.fault_every_s, self.args.duration_s,
                                  self.args.check_s)
        count = int((duration - check) // every)
        for n in range(count):
            if not self.until(self.t0 + n * every):
                return
            kind = FAULTS[n % len(FAULTS)]
            record = FaultRecord(n + 1, kind, time.monotonic() - self.t0, "")
            log.info("fault %d at %.0f s: %s", n + 1, record.t_s, kind)
            self.faults.append(record)
            self.inject(record)
        if not self.until(self.t0 + duration - check):
            return
        self.install_crack()
        self.until(self.t0 + duration)

    def until(self, t: float) -> bool:
        """Wait until monotonic ``t``; False if stopped (or ``up`` died) meanwhile."""
        while not self.stop.is_set():
            if self.up is not None and self.up.poll() is not None:
                log.error("meshguard up exited (%s)", procs.exit_reason(self.up.returncode))
                self.stop.set()
                break
            left = t - time.monotonic()
            if left <= 0:
                return True
            self.stop.wait(min(left, 0.5))
        return False

    def mark(self, record: FaultRecord) -> None:
        record.t_mono, record.t_wall = time.monotonic(), time.time()

    def inject(self, record: FaultRecord) -> None:
        kind = record.kind
        if kind.startswith("kill "):
            self.kill(record, kind.split()[1])
        elif kind == "stop plant":
            self.stop_plant(record)
        elif kind == "disk full":
            self.disk_full(record)
        elif kind == "forged stream":
            self.forge(record)

    def kill(self, record: FaultRecord, service: str) -> None:
        pid = self.pid_of(service)
        if pid is None:
            record.skipped = f"no single {service} process found"
            return
        self.mark(record)
        os.kill(pid, signal.SIGKILL)
        record.detail = f"pid {pid}"
        back: Callable[[], bool]
        if service == "router":
            host, port = "127.0.0.1", int(self.endpoint.rsplit(":", 1)[1])
            back = lambda: (self.pid_of("router") not in (None, pid)  # noqa: E731
                            and procs.port_accepts(host, port))
        else:
            assert self.session is not None
            session = self.session
            back = lambda: any(a.service == service and a.pid != pid  # noqa: E731
                               for a in procs.alive(session, RIG, timeout_s=0.5))
        if self.wait(back, BACK_TIMEOUT_S):
            record.back_s = time.monotonic() - record.t_mono
            new = self.pid_of(service)
            record.detail += f" → {new}" if new else ""

    def stop_plant(self, record: FaultRecord) -> None:
        pid = self.pid_of("plant")
        if pid is None:
            record.skipped = "no single plant process found"
            return
        self.mark(record)
        os.kill(pid, signal.SIGSTOP)
        self.stopped_plant = pid
        try:
            self.stop.wait(self.args.stop_s)
        finally:
            self.continue_plant()
        record.detail = f"pid {pid}, SIGSTOP {self.args.stop_s:g} s, SIGCONT"

    def continue_plant(self) -> None:
        if self.stopped_plant is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.stopped_plant, signal.SIGCONT)
            self.stopped_plant = None

    def disk_full(self, record: FaultRecord) -> None:
        if not self.disk.mounted:
            record.skipped = f"skipped: {self.no_disk}"
            return
        self.mark(record)
        self.disk.fs.fill()
        size = self.disk.fs.filler.stat().st_size / 1e6
        try:
            self.stop.wait(self.args.disk_full_s)
        finally:
            self.disk.fs.free()
        record.detail = f"filler {size:.1f} MB for {self.args.disk_full_s:g} s"

    def forge(self, record: FaultRecord) -> None:
        """Valid-looking blocks as the rig's own sensor (module docstring)."""
        with self.observer.lock:
            real = self.observer.block
        if real is None:
            record.skipped = "no real sample block heard to imitate"
            return
        conf = client_config_for(self.creds, "sensor", self.endpoint, rig=RIG,
                                 connect_timeout_ms=10_000)
        jumped, duplicated = new_epoch(), new_epoch()
        with self.observer.lock:
            self.observer.forged.update((jumped, duplicated))
        spr, n = real.samples_per_rev, real.n
        rate = self.args.speed * real.fs_hz / n  # the plant's blocks per second
        sent = 0
        with zenoh.open(conf) as session:
            pub = session.declare_publisher(keys.topic(RIG, keys.SENSOR_ACCEL))
            self.mark(record)
            start = time.monotonic()
            half = self.args.forge_s / 2
            seq = {jumped: 0, duplicated: 0}
            index = {jumped: real.first_index + 1000 * spr,
                     duplicated: real.first_index + 2000 * spr}
            k = 0
            while not self.stop.is_set() and (elapsed := time.monotonic() - start) < 2 * half:
                due = int(elapsed * rate) + 1
                for _ in range(max(0, due - k)):
                    epoch = jumped if elapsed < half else duplicated
                    copies = 1 if epoch == jumped else 2
                    first = index[epoch]
                    for _ in range(copies):
                        pub.put(SampleBlock(
                            rig=RIG, epoch=epoch, seq=seq[epoch], first_index=first,
                            fs_hz=real.fs_hz, samples_per_rev=spr,
                            angle_rad=real.angle_rad + 2 * math.pi * (first - real.first_index)
                            / spr, samples=real.samples).encode())
                        seq[epoch] += 1
                        sent += 1
                    index[epoch] += n + (3 * spr if epoch == jumped and seq[epoch] % 8 == 0
                                         else 0)
                    k += 1
                self.stop.wait(0.005)
            pub.undeclare()
        record.detail = (f"{sent} blocks as sensor of {RIG} in {self.args.forge_s:g} s, "
                         f"epochs {jumped:x} (jumped), {duplicated:x} (duplicated)")

    def install_crack(self) -> None:
        """The check phase: the plant restarted with the crack (module docstring)."""
        record = FaultRecord(0, "crack: restart plant", time.monotonic() - self.t0, "")
        write_config(self.config, config_text(self.disk.root, "cracked", self.onset_rev))
        with self.observer.lock:
            epochs_before = len(self.observer.epochs)
        self.kill(record, "plant")
        record.detail += f", cracked from rev {self.onset_rev}"
        self.crack = record

        def onset() -> bool:
            o = self.observer
            with o.lock:
                if len(o.epochs) > epochs_before and self.crack_epoch_t is None:
                    self.crack_epoch_t = o.epochs[-1][0]
                return (self.crack_epoch_t is not None and o.block is not None
                        and o.block.epoch == o.epochs[-1][1] and o.block.rev >= self.onset_rev)

        if self.wait(onset, self.args.check_s):
            self.onset_t = time.monotonic()

    # -- the end ---------------------------------------------------------------------------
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
            return None, f"exit {proc.returncode}: {proc.stderr.strip()[-500:]}"
        return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()], ""

    def close(self) -> list[int]:
        """Stop everything; the pids of children still alive afterwards (killed)."""
        self.continue_plant()
        if self.timeline is not None:
            self.timeline.finish()
        seen = set(self.timeline.rss) if self.timeline is not None else set()
        if self.up is not None:
            seen |= set(self.children())
        if self.session is not None:
            with contextlib.suppress(Exception):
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
        if self._up_log is not None:
            self._up_log.close()
        leftover = []
        deadline = time.monotonic() + 15
        for pid in sorted(seen):
            while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            if rss_mb(pid) is not None:  # alive (a zombie has no statm pages)
                leftover.append(pid)
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        self.disk.unmount()
        return leftover


# -- the report ----------------------------------------------------------------------------


@dataclass
class Report:
    faults: list[dict[str, Any]]
    alerts_live: int
    alerts_history: int | None
    alerts_lost: list[str]
    history_only: list[str]
    history_error: str
    true_alarm: dict[str, Any] | None
    true_alarm_in_history: bool
    false_alarms: list[dict[str, Any]]
    crack_indicator_alarms: list[dict[str, Any]]
    warnings: dict[str, dict[str, int]]  # kind → window → raised
    false_by_kind: dict[str, dict[str, int]]  # kind → window → raised
    alert_table: list[list[str]]
    memory: list[dict[str, Any]]
    unexpected_deaths: dict[str, int]
    log_errors: list[str]
    leftover_pids: list[int]
    stalls: str
    error_limit: float
    onset_rev: int


def alert_dict(a: Alert | dict[str, Any]) -> dict[str, Any]:
    if isinstance(a, Alert):
        return {"id": a.id, "kind": a.kind, "severity": a.severity, "rev": a.rev,
                "cleared": a.cleared, "tooth": a.tooth, "angle_deg": a.angle_deg,
                "t_ns": a.t_ns, "message": a.message}
    return {k: a.get(k) for k in ("id", "kind", "severity", "rev", "cleared", "tooth",
                                  "angle_deg", "t_ns", "message")}


def window_of(soak: Soak, t_wall: float) -> str:
    """The fault (``#n``) whose window holds wall time ``t_wall`` (``start``, ``crack``)."""
    found = "start"
    for f in soak.faults:
        if f.t_wall and t_wall >= f.t_wall:
            found = f"#{f.n}"
    if soak.crack is not None and soak.crack.t_wall and t_wall >= soak.crack.t_wall:
        found = "crack"
    return found


def build_report(soak: Soak, history: list[dict[str, Any]] | None, history_error: str,
                 stalls: str, leftover: list[int]) -> Report:
    args, timeline = soak.args, soak.timeline
    assert timeline is not None
    # windows and recoveries
    rows = [f for f in soak.faults if not f.skipped] + ([soak.crack] if soak.crack else [])
    ends = [f.t_mono for f in rows[1:]] + [math.inf]
    for f, end in zip(rows, ends, strict=True):
        if f is soak.crack:
            end = soak.onset_t or time.monotonic()
        f.t_end_mono = min(end, time.monotonic())
        f.recovery_s, before, f.upsets_later = timeline.recovery(f.t_mono, f.t_end_mono,
                                                                 args.hold_s)
        f.before = reasons(before)
    # alerts: live by id, history by id
    live = {a.id: (t, a) for t, a in soak.observer.alerts}
    stored = {a["id"]: a for a in history or []}
    every = {i: alert_dict(a) for i, (_, a) in live.items()}
    every.update({i: alert_dict(a) for i, a in stored.items() if i not in every})
    lost = sorted(set(live) - set(stored)) if history is not None else []
    only_stored = sorted(set(stored) - set(live))
    # the true alarm: the first tooth_fault alarm of the crack epoch from the onset on
    crack_wall = None
    if soak.crack_epoch_t is not None:
        crack_wall = soak.t0_wall + (soak.crack_epoch_t - soak.t0)
    raised = sorted((a for a in every.values() if not a["cleared"]), key=lambda a: a["t_ns"])
    in_crack = [a for a in raised if crack_wall is not None and a["t_ns"] / 1e9 >= crack_wall
                and a["rev"] >= soak.onset_rev]
    true = next((a for a in in_crack if a["kind"] == "tooth_fault"
                 and a["severity"] == "alarm"), None)
    crack_indicators = [a for a in in_crack if a["kind"] == "indicator_excursion"]
    false = [a for a in raised if a["severity"] == "alarm" and a is not true
             and a not in crack_indicators]
    warnings = Counter((a["kind"], window_of(soak, a["t_ns"] / 1e9)) for a in raised
                       if a["severity"] != "alarm")
    false_by = Counter((a["kind"] + (f" tooth {a['tooth']}" if a["tooth"] is not None else ""),
                        window_of(soak, a["t_ns"] / 1e9)) for a in false)
    # per fault: alerts raised ↑ and cleared ↓ in its window
    for f in rows:
        end_wall = f.t_wall + (f.t_end_mono - f.t_mono)
        inside = [a for a in every.values() if f.t_wall <= a["t_ns"] / 1e9 < end_wall]
        kinds = Counter(f"{a['kind']}{'↓' if a['cleared'] else '↑'}" for a in inside)
        f.alerts = " ".join(f"{k}×{c}" if c > 1 else k for k, c in sorted(kinds.items()))
        f.alarms = sum(not a["cleared"] and a["severity"] == "alarm" for a in inside)
        f.warnings = sum(not a["cleared"] and a["severity"] == "warning" for a in inside)
    by_kind: Counter[tuple[str, str, str]] = Counter()
    for i, a in every.items():
        state = "cleared" if a["cleared"] else a["severity"]
        by_kind[(a["kind"], state, "live" if i in live else "history only")] += 1
    alert_table = [[k, s, w, str(c)] for (k, s, w), c in sorted(by_kind.items())]
    # memory per service
    memory = []
    for service in ("router", *SERVICES):
        entries = sorted((e for e in timeline.rss.values() if e[0] == service),
                         key=lambda e: e[3])
        if not entries:
            continue
        longest = max(entries, key=lambda e: e[4] - e[3])
        memory.append({"service": service, "processes": len(entries),
                       "first_mb": entries[0][1], "last_mb": entries[-1][2],
                       "longest_first_mb": longest[1], "longest_last_mb": longest[2],
                       "longest_min": (longest[4] - longest[3]) / 60})
    # deaths up logged that the bench did not cause
    text = soak.up_log.read_text(errors="replace") if soak.up_log.exists() else ""
    deaths = Counter(m.group(1) for m in re.finditer(r"(\w+)(?: of rig \S+)? died \(", text))
    caused = Counter(f.kind.split()[-1] for f in [*soak.faults, *filter(None, [soak.crack])]
                     if f.kind.startswith(("kill", "crack")) and not f.skipped)
    unexpected = {s: deaths[s] - caused[s] for s in deaths if deaths[s] > caused[s]}
    errors = [line for line in text.splitlines()
              if " ERROR " in line or "Traceback" in line][:20]
    return Report(
        faults=[dataclasses.asdict(f) for f in rows + [f for f in soak.faults if f.skipped]],
        alerts_live=len(live), alerts_history=None if history is None else len(stored),
        alerts_lost=lost, history_only=only_stored, history_error=history_error,
        true_alarm=true, true_alarm_in_history=bool(true and true["id"] in stored),
        false_alarms=false, crack_indicator_alarms=crack_indicators,
        warnings=by_window(warnings), false_by_kind=by_window(false_by),
        alert_table=alert_table, memory=memory,
        unexpected_deaths=unexpected, log_errors=errors, leftover_pids=leftover,
        stalls=stalls, error_limit=soak.observer.error_limit, onset_rev=soak.onset_rev)


def by_window(counts: Counter[tuple[str, str]]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for (kind, window), n in sorted(counts.items()):
        out.setdefault(kind, {})[window] = n
    return out


def windows_text(windows: dict[str, int]) -> str:
    total = sum(windows.values())
    return f"×{total} (" + ", ".join(w if n == 1 else f"{w} ×{n}"
                                     for w, n in windows.items()) + ")"


def fmt_s(value: float | None) -> str:
    return "not recovered" if value is None else f"{value:.1f}"


def print_report(r: Report) -> None:
    rows, details = [], []
    for f in sorted(r.faults, key=lambda f: f["t_s"]):
        n = f"#{f['n']}" if f["n"] else "crack"
        if f["skipped"]:
            rows.append([n, f"{f['t_s']:.0f}", f["kind"], f["skipped"], "", "", "", "", ""])
            continue
        rows.append([n, f"{f['t_s']:.0f}", f["kind"],
                     "–" if f["back_s"] is None else f"{f['back_s']:.1f}",
                     fmt_s(f["recovery_s"]), f["before"], str(f["upsets_later"]),
                     str(f["alarms"]), str(f["warnings"])])
        details.append(f"  {n} {f['kind']}: {f['detail']}; alerts {f['alerts'] or 'none'}")
    print(table(rows, ["#", "t s", "fault", "back s", "recovery s", "wrong before recovery",
                       "upsets later", "alarms", "warnings"]))
    print("\n".join(details))
    print(f"\n  converged error ≤ {r.error_limit:.4g} m/s²; crack onset at rev {r.onset_rev} "
          f"of the cracked plant's epoch (tooth {CRACK_TOOTH}, "
          f"{CRACK_SPAN_DEG[0]:g}°–{CRACK_SPAN_DEG[1]:g}°)")
    history = "?" if r.alerts_history is None else str(r.alerts_history)
    print(f"  alerts: {r.alerts_live} heard live, {history} in the history; LOST (live, not "
          f"in the history): {len(r.alerts_lost)}"
          + (f" {r.alerts_lost}" if r.alerts_lost else "")
          + f"; only in the history: {len(r.history_only)}")
    if r.history_error:
        print(f"  history: {r.history_error}")
    if r.true_alarm:
        a = r.true_alarm
        angle = "–" if a["angle_deg"] is None else f"{a['angle_deg']:.1f}°"
        print(f"  true alarm: tooth_fault rev {a['rev']}, tooth {a['tooth']}, {angle}; in the "
              f"history: {'yes' if r.true_alarm_in_history else 'NO'}")
    else:
        print("  true alarm: MISSING (no tooth_fault alarm in the cracked epoch)")
    if r.crack_indicator_alarms:
        print(f"  the crack's indicator alarms: {len(r.crack_indicator_alarms)} ("
              + ", ".join(sorted({a['message'].split(' = ')[0].removeprefix('Indicator ')
                                  for a in r.crack_indicator_alarms})) + ")")
    print(f"  FALSE ALARMS: {len(r.false_alarms)}" + "".join(
        f"\n    {kind} {windows_text(w)}" for kind, w in r.false_by_kind.items()))
    print("  warnings raised:" + ("".join(f"\n    {kind} {windows_text(w)}"
                                         for kind, w in r.warnings.items()) or " none"))
    print(table(r.alert_table, ["alert kind", "raised/cleared", "heard", "count"], "    "))
    print(table([[m["service"], str(m["processes"]),
                  f"{m['first_mb']:.0f} → {m['last_mb']:.0f}",
                  f"{m['longest_first_mb']:.0f} → {m['longest_last_mb']:.0f}",
                  f"{m['longest_min']:.1f}"] for m in r.memory],
                ["child", "processes", "RSS MB first → last", "longest process MB",
                 "its min"], "    "))
    print("  deaths up logged that the bench did not cause: "
          + (", ".join(f"{s} ×{c}" for s, c in r.unexpected_deaths.items()) or "none"))
    if r.log_errors:
        print("  errors in up's log:" + "".join(f"\n    {line}" for line in r.log_errors))
    if r.leftover_pids:
        print(f"  children still alive after up stopped (killed): {r.leftover_pids}")
    print(f"  stalls: {r.stalls}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration-s", type=float, default=3600.0,
                        help="the soak after start-up, the check phase included (3600)")
    parser.add_argument("--fault-every-s", type=float, default=180.0, help="(180)")
    parser.add_argument("--check-s", type=float, default=60.0,
                        help="the last phase: no injected fault, the crack (60)")
    parser.add_argument("--speed", type=float, default=10.0, help="× real time (10)")
    parser.add_argument("--control-start-rev", type=int, default=10, help="(10)")
    parser.add_argument("--stop-s", type=float, default=2.0, help="plant stopped (2)")
    parser.add_argument("--disk-full-s", type=float, default=30.0, help="store full (30)")
    parser.add_argument("--forge-s", type=float, default=3.0, help="forged stream (3)")
    parser.add_argument("--reference-s", type=float, default=10.0,
                        help="undisturbed running that fixes the converged error (10)")
    parser.add_argument("--error-factor", type=float, default=4.0,
                        help="converged error: this × the reference median (4)")
    parser.add_argument("--hold-s", type=float, default=5.0,
                        help="recovered: normal for this long without a break (5)")
    parser.add_argument("--tick-s", type=float, default=0.1, help="judging period (0.1)")
    parser.add_argument("--max-lag", type=int, default=50,
                        help="monitor lag (revolutions) still normal (50)")
    parser.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    parser.add_argument("--keep", metavar="DIR",
                        help="run in DIR and keep it (up's log, state); default: a temporary "
                             "directory, removed")
    args = parser.parse_args()
    if args.duration_s <= args.check_s:
        parser.error(f"--duration-s {args.duration_s:g} must exceed --check-s "
                     f"{args.check_s:g}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s",
                        stream=sys.stderr)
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
            leftover: list[int] = []
            history: list[dict[str, Any]] | None = None
            error = "not asked: stopped early"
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
                sys.exit(1)
            finally:
                stalls = probe.finish().text() if probe is not None else "not measured"
                leftover = soak.close()
            if soak.timeline is not None:
                report = build_report(soak, history, error, stalls, leftover)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    if report is None:
        print("stopped before the soak began; nothing to report")
        return
    if stop.is_set():
        print("  (stopped early: the figures cover the run so far)")
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(dataclasses.asdict(report), indent=1,
                                              default=str))


if __name__ == "__main__":
    main()
