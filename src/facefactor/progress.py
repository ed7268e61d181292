"""Progress of long steps: a tqdm bar with an ETA on a terminal, plain lines otherwise.

Every step that can take more than a couple of seconds (training epochs, evaluation's DIV/SP,
the report's figures, the linear fit, imports) goes through :class:`Progress`, the project's one
progress implementation; tqdm draws and formats it.

- On a terminal (the stream, stderr by default, is a TTY) it is a tqdm bar with the step's name,
  the count, rate, elapsed time and ETA, and a status after it (e.g. the running loss), cleared
  when the step ends.
- When the stream is not a terminal (a log file, a pipe, a test) nothing is redrawn: it writes
  whole lines, each tqdm's text of the bar at that moment, e.g.
  ``epoch 1/8:  10%|#         | 42/412 [00:02<00:18, 20.00batches/s, loss 0.5749]``, at every
  tenth of the total where asked for (``lines=10``), and at an update or status change once
  ``interval`` seconds (30 by default) have passed since the last line, so that a long step is
  never silent in a log.
- Either way the step ends with one plain line, ``"eval DIV/SP: 2000/2000 pairs in 12.3 s"``,
  followed by a summary where one is given (an epoch's mean losses).
- With quiet mode on (``facefactor --quiet``, :func:`set_quiet`, or ``FACEFACTOR_QUIET=1``) it
  writes nothing.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Any, Iterable, Iterator, TextIO

__all__ = ["Progress", "format_duration", "is_quiet", "progress", "set_quiet", "track"]

_QUIET: bool | None = None


def set_quiet(quiet: bool) -> None:
    """Turn every progress bar and progress line off (True) or back on (False)."""
    global _QUIET
    _QUIET = bool(quiet)


def is_quiet() -> bool:
    if _QUIET is not None:
        return _QUIET
    return os.environ.get("FACEFACTOR_QUIET", "") not in ("", "0")


def format_duration(seconds: float) -> str:
    """``83.2`` -> ``"01:23"``, ``4000`` -> ``"1:06:40"``; ``"?"`` for an unknown duration."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """A progress counter: a tqdm bar on a terminal, plain lines otherwise (see the module).

    Use as a context manager, or call :meth:`close`; ``update(n, postfix)`` advances it,
    ``set(text)`` changes the status shown after the bar.

    Args:
        total: number of units (None: unknown, no ETA).
        desc: the step's name, e.g. ``"epoch 3/10"`` or ``"eval DIV/SP"``.
        unit: what is counted (``"batches"``, ``"pairs"``, ``"meshes"``).
        enabled: False for a silent counter (quiet mode also silences it).
        stream: where to write (default ``sys.stderr``).
        tty: force terminal (True) or plain-line (False) mode; default: ``stream.isatty()``.
        lines: off a terminal, write a line at every ``1/lines`` of the total (0: none).
        interval: off a terminal, write a line at an update or :meth:`set` once ``interval``
            seconds have passed since the last one (None: never).
        min_interval: seconds between redraws of the bar on a terminal.
    """

    def __init__(self, total: int | None, desc: str = "", unit: str = "it", *, enabled: bool = True,
                 stream: TextIO | None = None, tty: bool | None = None, lines: int = 0,
                 interval: float | None = 30.0, min_interval: float = 0.1):
        self.total = None if total is None else max(int(total), 0)
        self.desc, self.unit = desc, unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled and not is_quiet()
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty()) if callable(isatty) else False
        self.tty = bool(tty)
        self.lines, self.interval = max(int(lines), 0), interval
        self.count = 0
        self.postfix = ""
        self.t0 = self._last_line = time.perf_counter()
        self._next_tenth = 1
        self._bar = None
        if self.enabled and self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=desc, unit=unit, leave=False, dynamic_ncols=True,
                             file=self.stream, mininterval=min_interval)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def text(self) -> str:
        """The bar as one line of text (tqdm's format, ASCII), as written off a terminal."""
        from tqdm import tqdm

        return tqdm.format_meter(self.count, self.total, self.elapsed, prefix=self.desc, unit=self.unit,
                                 postfix=self.postfix or None, ascii=True)

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        """Count ``n`` more units; ``postfix`` (e.g. ``"loss 0.123"``) replaces the status."""
        self.count += n
        if postfix is not None:
            self.postfix = postfix
        if not self.enabled:
            return
        if self._bar is not None:
            if postfix is not None:
                self._bar.set_postfix_str(postfix, refresh=False)
            self._bar.update(n)
            return
        due = False
        if self.lines and self.total:
            while self.count * self.lines >= self._next_tenth * self.total:
                self._next_tenth += 1
                due = True
        self._line(due)

    def _line(self, due: bool) -> None:
        """Off a terminal: write the bar's line when ``due`` or when ``interval`` has passed."""
        now = time.perf_counter()
        if self.interval is not None and now - self._last_line >= self.interval:
            due = True
        if due and (self.total is None or self.count < self.total):
            self.stream.write(self.text() + "\n")
            self.stream.flush()
            self._last_line = now

    def set(self, text: str) -> None:
        """Show ``text`` after the bar (and in the next plain line)."""
        self.postfix = text
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=False)
        else:
            self._line(False)

    def close(self, summary: str = "") -> None:
        """End the step: clear the bar, write ``"DESC: COUNT/TOTAL UNIT in S s  SUMMARY"``."""
        if not self.enabled:
            return
        elapsed = self.elapsed
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        total = "" if self.total is None else f"/{self.total}"
        line = f"{self.desc}: {self.count}{total} {self.unit} in {elapsed:.1f} s"
        self.stream.write(line + (f"  {summary}" if summary else "") + "\n")
        self.stream.flush()
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def progress(total: int | None, desc: str, unit: str = "it", *, enabled: bool = True, **kwargs: Any) -> Progress:
    """A :class:`Progress` of ``total`` units named ``desc`` (keywords as :class:`Progress`)."""
    return Progress(total, desc, unit, enabled=enabled, **kwargs)


def track(items: Iterable[Any], desc: str, total: int | None = None, unit: str = "it", *,
          enabled: bool = True, **kwargs: Any) -> Iterator[Any]:
    """Iterate ``items`` with a :class:`Progress` (``total`` defaults to ``len(items)``)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with progress(total, desc, unit, enabled=enabled, **kwargs) as bar:
        for item in items:
            yield item
            bar.update(1)
