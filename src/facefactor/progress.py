"""Progress of long steps: a tqdm bar with an ETA on a terminal, plain lines otherwise.

Every step that can take more than a couple of seconds (evaluation's DIV/SP, the report's
figures, the linear fit, training phases) goes through :func:`progress`. On a terminal (stderr a
TTY) it is a tqdm bar with the step's name, rate and ETA; when stderr is not a terminal (a log
file, a pipe, a test) it writes one plain line when the step ends ("eval DIV/SP: 2000/2000 in
12.3 s"); with quiet mode on (``facefactor --quiet``, :func:`set_quiet`, or
``FACEFACTOR_QUIET=1``) it writes nothing.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any, Iterable, Iterator

__all__ = ["Progress", "is_quiet", "progress", "set_quiet", "track"]

_QUIET: bool | None = None


def set_quiet(quiet: bool) -> None:
    """Turn every progress bar and progress line off (True) or back on (False)."""
    global _QUIET
    _QUIET = bool(quiet)


def is_quiet() -> bool:
    if _QUIET is not None:
        return _QUIET
    return os.environ.get("FACEFACTOR_QUIET", "") not in ("", "0")


class Progress:
    """A progress counter: a tqdm bar on a terminal, one closing line otherwise (see module).

    Use as a context manager; ``update(n)`` advances it, ``set(text)`` shows a status after the
    bar (e.g. the current loss).
    """

    def __init__(self, total: int | None, desc: str, unit: str = "it", *, enabled: bool = True):
        self.total, self.desc, self.unit = total, desc, unit
        self.count = 0
        self.t0 = time.perf_counter()
        self.enabled = enabled and not is_quiet()
        self._bar = None
        if self.enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True,
                             file=sys.stderr)

    def update(self, n: int = 1) -> None:
        self.count += n
        if self._bar is not None:
            self._bar.update(n)

    def set(self, text: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)

    def close(self) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        total = "" if self.total is None else f"/{self.total}"
        print(f"{self.desc}: {self.count}{total} {self.unit} in {elapsed:.1f} s", file=sys.stderr, flush=True)
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def progress(total: int | None, desc: str, unit: str = "it", *, enabled: bool = True) -> Progress:
    """A :class:`Progress` of ``total`` units named ``desc``."""
    return Progress(total, desc, unit, enabled=enabled)


def track(items: Iterable[Any], desc: str, total: int | None = None, unit: str = "it", *,
          enabled: bool = True) -> Iterator[Any]:
    """Iterate ``items`` with a :class:`Progress` (``total`` defaults to ``len(items)``)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress(total, desc, unit, enabled=enabled) as bar:
        for item in items:
            yield item
            bar.update(1)
