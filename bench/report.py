"""Plain-text output shared by the benches: aligned tables, median/p99/max cells, and the
header that says where and on what code the figures were measured."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent


def fmt_stats(stats: tuple[float, float, float], digits: int = 2) -> str:
    """``median / p99 / max`` with ``digits`` decimals."""
    return " / ".join("–" if math.isnan(v) else f"{v:.{digits}f}" for v in stats)


def table(rows: Sequence[Sequence[str]], header: Sequence[str], indent: str = "  ") -> str:
    """A left-aligned first column and right-aligned others."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = []
    for r in [header, *rows]:
        cells = [str(r[0]).ljust(widths[0])] + [str(c).rjust(w)
                                                for c, w in zip(r[1:], widths[1:], strict=True)]
        lines.append(indent + "  ".join(cells).rstrip())
    return "\n".join(lines)


def git_state() -> str:
    """HEAD and the files that differ from it (others may be editing while this runs)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                              capture_output=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, text=True, capture_output=True,
                               timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown (no git)"
    files = [line[3:] for line in dirty if line.strip()]
    return f"HEAD {head}" + (f", modified: {' '.join(files)}" if files else ", clean")


def header(title: str) -> str:
    """Title, date, machine, versions and load; the command line; the code measured."""
    version = getattr(zenoh, "__version__", "1.10")
    return "\n".join([
        f"{title} — {time.strftime('%Y-%m-%d %H:%M:%S')}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}, zenoh {version}; load average "
        f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}",
        "command: " + " ".join([Path(sys.executable).name, *sys.argv]),
        f"code: {git_state()}"])
