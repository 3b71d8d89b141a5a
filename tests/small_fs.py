"""A real small file system for the alert store's failure tests: a tmpfs of its own, mounted
by root (as here and in CI), that a test fills up, empties again, or views through a
read-only bind mount. Without root (or without mount) :func:`mounted` skips the test with the
reason printed; :func:`file_size_limit` (RLIMIT_FSIZE) needs no privilege."""

from __future__ import annotations

import contextlib
import errno
import os
import resource
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

CHUNK = 4096


def _mount(*args: str) -> None:
    subprocess.run(["mount", *args], check=True, capture_output=True, text=True, timeout=30)


class SmallFs:
    """A tmpfs of ``size_bytes`` at ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.filler = root / "filler"
        self.views: list[Path] = []

    def fill(self) -> None:
        """Take every free byte (a filler file, written until ENOSPC)."""
        with self.filler.open("ab") as f:
            try:
                while True:
                    f.write(b"\0" * CHUNK)
                    f.flush()
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
            with contextlib.suppress(OSError):  # the buffer's rest has no room either
                f.close()

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)

    @contextlib.contextmanager
    def full(self) -> Iterator[None]:
        """Full while the block runs."""
        self.fill()
        try:
            yield
        finally:
            self.free()

    def read_only_view(self, at: Path) -> Path:
        """``root`` seen read-only at ``at`` (a bind mount; :meth:`writable` undoes it)."""
        at.mkdir(parents=True, exist_ok=True)
        _mount("--bind", str(self.root), str(at))
        self.views.append(at)
        _mount("-o", "remount,bind,ro", str(at))
        return at

    def writable(self, view: Path) -> None:
        _mount("-o", "remount,bind,rw", str(view))


@contextlib.contextmanager
def mounted(root: Path, size_bytes: int) -> Iterator[SmallFs]:
    """A tmpfs of ``size_bytes`` at ``root`` while the block runs (lazily unmounted after it,
    with its views); skips the test, saying why, when it cannot be mounted."""
    if os.geteuid() != 0:
        reason = "a tmpfs of its own needs root (mount); not root here"
        print(f"SKIPPED: {reason}")
        pytest.skip(reason)
    root.mkdir(parents=True, exist_ok=True)
    try:
        _mount("-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(root))
    except (OSError, subprocess.CalledProcessError) as exc:
        reason = f"cannot mount a tmpfs: {getattr(exc, 'stderr', None) or exc}"
        print(f"SKIPPED: {reason}")
        pytest.skip(reason)
    fs = SmallFs(root)
    try:
        yield fs
    finally:
        for view in reversed(fs.views):
            subprocess.run(["umount", "-l", str(view)], capture_output=True, timeout=30)
        subprocess.run(["umount", "-l", str(root)], capture_output=True, timeout=30)


@contextlib.contextmanager
def file_size_limit(size_bytes: int) -> Iterator[None]:
    """RLIMIT_FSIZE of this process at ``size_bytes`` while the block runs: a write beyond
    that offset of any file fails with EFBIG (Python ignores SIGXFSZ)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size_bytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
