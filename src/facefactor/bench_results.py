"""The one results schema of every benchmark in ``bench/``.

Every bench script prints its table and writes ``<out_dir>/<experiment>.json`` (the scripts pass
their ``bench/results``; the library never guesses where a checkout is)::

    {
      "schema": "facefactor.bench/1",
      "experiment": "dr_roundtrip",           # file name stem
      "command": "python bench/bench_dr.py",  # how to reproduce it
      "date": "2026-12-13T18:00:00+00:00",
      "git_revision": "c2a6084" (+ "-dirty" when the tree had uncommitted changes),
      "machine": {"platform": ..., "processor": ..., "cpus": 2, "torch": ..., "numpy": ..., "device": "cpu"},
      "wall_time_s": 12.3,                    # the whole script
      "params": {...},                        # the knobs the run used
      "columns": ["name", "value", ...],      # table column order
      "rows": [{"name": ..., ...}, ...],      # the table, one dict a row
      "notes": "free text"
    }
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence

from facefactor._atomic import atomic_path

__all__ = ["SCHEMA", "machine_info", "git_revision", "write_result", "format_table"]

SCHEMA = "facefactor.bench/1"


def git_revision() -> str:
    """The git revision of the checkout this package runs from (``-dirty`` with uncommitted
    changes), or "unknown" for an installed copy outside a git checkout of facefactor."""
    root = Path(__file__).resolve().parent
    try:
        top = Path(subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root, capture_output=True,
                                  text=True, check=True).stdout.strip())
        if not (top / "src" / "facefactor" / "__init__.py").is_file():
            return "unknown"  # installed inside somebody else's repository
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("-dirty" if dirty else "")


def machine_info() -> dict[str, Any]:
    import numpy
    import torch

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": sys.version.split()[0],
        "numpy": numpy.__version__,
        "torch": torch.__version__,
        "device": "cpu",
    }
    if torch.cuda.is_available():
        info["device"] = torch.cuda.get_device_name(0)
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A markdown table of ``rows`` (floats with 4 significant digits)."""
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def write_result(experiment: str, rows: Sequence[dict[str, Any]], *, command: str | None = None,
                 params: dict[str, Any] | None = None, wall_time_s: float | None = None,
                 notes: str = "", columns: Sequence[str] | None = None,
                 out_dir: str | os.PathLike) -> Path:
    """Write one experiment's results as ``<out_dir>/<experiment>.json`` (atomically)."""
    out = Path(out_dir)
    doc = {
        "schema": SCHEMA,
        "experiment": experiment,
        "command": command or " ".join([Path(sys.argv[0]).name if sys.argv else "?"] + sys.argv[1:]),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "git_revision": git_revision(),
        "machine": machine_info(),
        "wall_time_s": wall_time_s,
        "params": params or {},
        "columns": list(columns or (rows[0].keys() if rows else [])),
        "rows": list(rows),
        "notes": notes,
    }
    path = out / f"{experiment}.json"
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
    return path


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__} in a bench result")
