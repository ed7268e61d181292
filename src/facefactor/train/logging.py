"""Training logs: CSV files, optional TensorBoard, and a progress line on stderr.

- :class:`CsvLog`: one row per call, columns grow as new keys appear (the file is rewritten with
  the wider header then, which is rare: e.g. the first validation). ``truncate`` keeps the rows of
  the epochs a resumed run kept.
- :class:`TensorBoardLog`: scalars to ``RUN/tensorboard`` when the ``tensorboard`` package is
  installed; otherwise it does nothing (the CSV logs always exist).
- :class:`Progress`: a bar with the running loss and the ETA, redrawn in place on a terminal; on
  anything else (a CI log, a file) plain lines at every tenth of the epoch.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, TextIO

__all__ = ["CsvLog", "TensorBoardLog", "Progress", "format_duration"]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


class CsvLog:
    """An append-only CSV file whose header is the union of the keys seen so far.

    Args:
        path: the CSV file (created with its parent directory).
        leading: columns always first, in this order (e.g. ("epoch", "step")).
    """

    def __init__(self, path: str | os.PathLike, leading: Iterable[str] = ()):
        self.path = Path(path)
        self.columns: list[str] = list(leading)
        self.rows: list[dict[str, str]] = []
        if self.path.is_file():
            with open(self.path, newline="") as fh:
                reader = csv.DictReader(fh)
                for name in reader.fieldnames or []:
                    if name not in self.columns:
                        self.columns.append(name)
                self.rows = [{k: v for k, v in row.items() if k is not None} for row in reader]
        self._rewrite()

    def _rewrite(self) -> None:
        from facefactor._atomic import atomic_path

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path) as tmp:
            with open(tmp, "w", newline="") as fh:
                writer = csv.DictWriter(fh, fieldnames=self.columns, restval="")
                writer.writeheader()
                writer.writerows(self.rows)

    def append(self, row: dict[str, Any]) -> None:
        """Add one row (values: numbers, strings or None for an empty cell)."""
        cells = {k: _cell(v) for k, v in row.items()}
        self.rows.append(cells)
        new = [k for k in cells if k not in self.columns]
        if new:
            self.columns.extend(new)
            self._rewrite()
            return
        with open(self.path, "a", newline="") as fh:
            csv.DictWriter(fh, fieldnames=self.columns, restval="").writerow(cells)

    def rewrite(self, rows: Iterable[dict[str, Any]]) -> None:
        """Replace the whole file by ``rows`` (e.g. a resumed run's history)."""
        self.rows = []
        for row in rows:
            cells = {k: _cell(v) for k, v in row.items()}
            self.columns.extend(k for k in cells if k not in self.columns)
            self.rows.append(cells)
        self._rewrite()

    def truncate(self, keep: Callable[[dict[str, str]], bool]) -> None:
        """Keep only the rows for which ``keep(row)`` is true (cells are strings); rewrite."""
        self.rows = [row for row in self.rows if keep(row)]
        self._rewrite()


class TensorBoardLog:
    """Scalars to TensorBoard event files if ``tensorboard`` is installed, else nothing.

    Args:
        directory: where the event files go.
        enabled: False to never write (e.g. on ranks other than 0).
    """

    def __init__(self, directory: str | os.PathLike, enabled: bool = True):
        self.writer = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # the tensorboard package is optional
            return
        self.writer = SummaryWriter(log_dir=str(directory))

    @property
    def active(self) -> bool:
        return self.writer is not None

    def scalars(self, values: dict[str, float], step: int) -> None:
        if self.writer is None:
            return
        for name, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.writer.add_scalar(name, value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def format_duration(seconds: float) -> str:
    """``83.2`` -> ``"01:23"``, ``4000`` -> ``"1:06:40"``; ``"?"`` for an unknown duration."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """Progress of one epoch on a stream (stderr by default).

    Args:
        total: number of batches in the epoch.
        desc: prefix, e.g. ``"epoch 3/10"``.
        stream: where to write (default ``sys.stderr``).
        enabled: False for a silent bar.
        tty: force terminal (True) or plain-line (False) mode; default: ``stream.isatty()``.
        min_interval: seconds between redraws on a terminal.
    """

    def __init__(self, total: int, desc: str = "", stream: TextIO | None = None, enabled: bool = True,
                 tty: bool | None = None, min_interval: float = 0.1):
        self.total = max(int(total), 0)
        self.desc = desc
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty()) if tty is None and callable(isatty) else bool(tty)
        self.min_interval = min_interval
        self.count = 0
        self.start = time.perf_counter()
        self._last_draw = -math.inf
        self._next_line = 1

    def _text(self, postfix: str) -> str:
        elapsed = time.perf_counter() - self.start
        rate = self.count / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.count) / rate if rate > 0 else math.inf
        frac = self.count / self.total if self.total else 1.0
        width = 20
        filled = int(round(frac * width))
        bar = "#" * filled + "." * (width - filled)
        return (f"{self.desc} [{bar}] {self.count}/{self.total} {postfix} "
                f"{format_duration(elapsed)}<{format_duration(eta)}").strip()

    def update(self, n: int = 1, postfix: str = "") -> None:
        """Count ``n`` more batches; ``postfix`` (e.g. ``"loss 0.123"``) follows the bar."""
        self.count += n
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty:
            if now - self._last_draw >= self.min_interval or self.count >= self.total:
                self.stream.write("\r" + self._text(postfix) + "\x1b[K")
                self.stream.flush()
                self._last_draw = now
        elif self.total and self.count * 10 >= self._next_line * self.total and self.count < self.total:
            self.stream.write(self._text(postfix) + "\n")
            self.stream.flush()
            while self.count * 10 >= self._next_line * self.total:
                self._next_line += 1

    def close(self, summary: str = "") -> None:
        """End the epoch's line(s) with ``summary`` (e.g. the epoch's mean losses)."""
        if not self.enabled:
            return
        elapsed = format_duration(time.perf_counter() - self.start)
        line = f"{self.desc} {summary} ({elapsed})".strip()
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
