"""One writer per output: an exclusive lock beside a store, an export or a run while it is written.

``with output_lock(OUT):`` holds ``.<name>.lock`` in OUT's parent, a file created with ``O_CREAT``
that holds the writer's pid, host, start time and command, and that is locked with ``flock``
(exclusive, non-blocking). The kernel drops a ``flock`` when its process dies, however it dies
(SIGKILL included), so a lock left behind by a killed writer is *stale* by construction: the next
writer takes it over and says so; a second live writer fails at once with one line naming the
holder. The file is removed on release (after checking, on acquire, that the locked file is still
the one at the path, so an unlink racing an open cannot give two holders).

Holding the lock, :func:`output_lock` also removes what interrupted writes of that output left
beside it (``.<name>.partial-*`` folders with the partial marker of :func:`facefactor._atomic.atomic_dir`,
``.<name>.old-*`` folders of an interrupted replace): no live process can own them.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import socket
import sys
import time
from pathlib import Path
from typing import Iterator

from facefactor._atomic import PARTIAL_MARKER

__all__ = ["OutputLockedError", "output_lock", "lock_path", "stale_partials"]


class OutputLockedError(FileExistsError):
    """Another live process is writing the same output."""


def lock_path(out: str | os.PathLike) -> Path:
    """The lock file of output ``out``: ``.<name>.lock`` beside it."""
    out = Path(os.path.abspath(out))
    return out.with_name(f".{out.name}.lock")


def _describe(info: str) -> str:
    try:
        doc = json.loads(info)
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(doc.get("started", 0))))
        return f"pid {doc.get('pid')} on {doc.get('host')}, since {since}: {doc.get('command', '')}".rstrip(": ")
    except (ValueError, TypeError, AttributeError, OverflowError):
        return "an unknown process"


def stale_partials(out: str | os.PathLike) -> list[Path]:
    """Folders that interrupted writes of ``out`` left beside it (only safe to remove under its lock)."""
    out = Path(os.path.abspath(out))
    found = []
    if not out.parent.is_dir():
        return found
    for p in out.parent.iterdir():
        if not p.is_dir() or p.is_symlink():
            continue
        if p.name.startswith(f".{out.name}.partial-") and (p / PARTIAL_MARKER).is_file():
            found.append(p)
        elif p.name.startswith(f".{out.name}.old-"):
            found.append(p)
    return sorted(found)


@contextlib.contextmanager
def output_lock(out: str | os.PathLike, *, log=None) -> Iterator[Path]:
    """Hold the exclusive lock of output ``out`` (see the module docstring).

    Args:
        out: the store, export or run directory about to be written.
        log: ``log(message)`` for what was cleaned up (default: a line on stderr).

    Raises:
        OutputLockedError: another live process holds the lock (naming it).
    """
    say = log or (lambda msg: print(f"facefactor: {msg}", file=sys.stderr, flush=True))
    lock = lock_path(out)
    lock.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            os.close(fd)
            raise OutputLockedError(f"{out} is being written by another facefactor process ({_describe(holder)}); "
                                    f"wait for it to finish (lock {lock})") from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder removed it between our open and our lock: try again
    else:  # pragma: no cover - a lock churned 100 times in a row
        raise OutputLockedError(f"{out}: could not take its lock {lock}")
    try:
        previous = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        if previous.strip():
            say(f"took over the stale lock of {out} ({_describe(previous)}: that process is gone)")
        info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
                           "command": " ".join(sys.argv)[:300]})
        os.ftruncate(fd, 0)
        os.pwrite(fd, info.encode("utf-8"), 0)
        os.fsync(fd)
        stale = stale_partials(out)
        for p in stale:
            shutil.rmtree(p, ignore_errors=True)
        if stale:
            size = len(stale)
            say(f"removed {size} folder(s) that an interrupted write of {out} left: "
                + ", ".join(p.name for p in stale[:3]) + (" ..." if size > 3 else ""))
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
        os.close(fd)
