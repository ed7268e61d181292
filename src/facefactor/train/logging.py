"""Training logs: CSV files, optional TensorBoard, and a progress line on stderr.

- :class:`CsvLog`: one row per call, columns grow as new keys appear (the file is rewritten with
  the wider header then, which is rare: e.g. the first validation). ``truncate`` keeps the rows of
  the epochs a resumed run kept.
- :class:`TensorBoardLog`: scalars to ``RUN/tensorboard`` when the ``tensorboard`` package is
  installed; otherwise it does nothing (the CSV logs always exist).
- :class:`Progress` (re-exported from :mod:`facefactor.progress`, the project's one progress
  implementation): the trainer's bar with the running loss and the ETA, a tqdm bar on a terminal;
  on anything else (a CI log, a file) plain lines at every tenth of the epoch.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterable

from facefactor.progress import Progress, format_duration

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
