"""Writing a dataset store out as mesh files in one of the dataset layouts (``export_store``)."""

from __future__ import annotations

import csv
import io as _io
import os
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from facefactor._atomic import atomic_dir
from facefactor.data.store import Store

__all__ = ["EXPORT_LAYOUTS", "export_store"]

EXPORT_LAYOUTS = ("flat", "facewarehouse", "coma")


# ----------------------------------------------------------------------------------------------
# Export
# ----------------------------------------------------------------------------------------------

_SAFE = re.compile(r"[^A-Za-z0-9._-]")


def _safe_component(name: str) -> str:
    out = _SAFE.sub("_", name)
    return "_" if out in ("", ".", "..") else out


def export_store(store: Store | str | os.PathLike, out: str | os.PathLike, *, format: str = "obj",
                 layout: str = "flat", indices: Sequence[int] | np.ndarray | None = None,
                 overwrite: bool = False) -> Path:
    """Write store samples back out as mesh files, so any other tool can check them.

    Layouts (``<ext>`` is ``obj`` or ``ply``):

    - ``flat``: ``<index:06d>.<ext>``.
    - ``facewarehouse``: ``Tester_<k>/Blendshape/shape_<j>.<ext>``; identities named ``Tester_<k>``
      keep their name, others become ``Tester_<position + 1>``; expressions named ``shape_<j>`` keep
      ``j``, otherwise the neutral sample is ``shape_0`` and the other expressions are numbered from 1
      in store vocabulary order. Needs one sample per (identity, expression).
    - ``coma``: ``<identity>/<expression>/<expression>.<frame:06d>.<ext>``, frames numbered from 1
      in store order within each (identity, expression) sequence.

    Every layout also writes ``manifest.csv`` (``path,identity,expression,intensity,is_neutral``), so
    ``facefactor data import manifest OUT/manifest.csv`` rebuilds the exported samples exactly.
    Names are made filesystem-safe (characters outside ``[A-Za-z0-9._-]`` become ``_``). The folder is
    written atomically (temporary sibling, then renamed).

    Returns:
        ``out``.

    Raises:
        ValueError: unknown format or layout; samples that would land on the same file.
        FileExistsError: ``out`` exists and not ``overwrite``.
    """
    from facefactor.io import write_mesh

    store = store if isinstance(store, Store) else Store.open(store)
    out = Path(out)
    fmt = str(format).lower().lstrip(".")
    if fmt not in ("obj", "ply"):
        raise ValueError(f"unknown export format {format!r} (expected obj or ply)")
    if layout not in EXPORT_LAYOUTS:
        raise ValueError(f"unknown export layout {layout!r} (expected one of {', '.join(EXPORT_LAYOUTS)})")
    idx = np.arange(len(store), dtype=np.int64) if indices is None else store._check_indices(indices, "indices")
    if idx.size == 0:
        raise ValueError("nothing to export: indices is empty")
    if np.unique(idx).size != idx.size:
        raise ValueError("indices lists a sample more than once")
    paths = _export_paths(store, idx, layout, fmt)
    if overwrite and out.exists():
        if not out.is_dir():
            raise ValueError(f"refusing to overwrite {out}: not a directory")
        if (out / "meta.json").exists():
            raise ValueError(f"refusing to overwrite {out}: it is a dataset store, not an export")
    s = store.samples
    with atomic_dir(out, overwrite=overwrite) as tmp:
        buf = _io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["path", "identity", "expression", "intensity", "is_neutral"])
        faces = np.asarray(store.faces)
        for i, rel in zip(idx.tolist(), paths):
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            write_mesh(target, np.asarray(store.vertices[i], dtype=np.float64), faces)
            writer.writerow([rel, s.identity[i], s.expression[i], repr(float(s.intensity[i])),
                             int(s.is_neutral[i])])
        (tmp / "manifest.csv").write_text(buf.getvalue(), encoding="utf-8")
    return out


def _export_paths(store: Store, idx: np.ndarray, layout: str, fmt: str) -> list[str]:
    s = store.samples
    if layout == "flat":
        paths = [f"{i:06d}.{fmt}" for i in idx.tolist()]
    elif layout == "facewarehouse":
        identities = store.identities()
        id_dir = {}
        for k, name in enumerate(identities):
            id_dir[name] = name if re.fullmatch(r"Tester_\d+", name) else f"Tester_{k + 1}"
        numbered = {}
        others = []
        for name in store.expressions():
            m = re.fullmatch(r"shape_(\d+)", name)
            if m:
                numbered[name] = int(m.group(1))
            else:
                others.append(name)
        neutral_names = {str(e) for e, n in zip(s.expression, s.is_neutral) if n and e in others}
        j = {}
        nxt = 1
        for name in others:
            if name in neutral_names and 0 not in j.values() and 0 not in numbered.values():
                j[name] = 0
            else:
                while nxt in numbered.values():
                    nxt += 1
                j[name] = nxt
                nxt += 1
        j.update(numbered)
        paths = [f"{id_dir[s.identity[i]]}/Blendshape/shape_{j[s.expression[i]]}.{fmt}" for i in idx.tolist()]
    else:  # coma
        frame: dict[tuple[str, str], int] = {}
        paths = []
        for i in idx.tolist():
            key = (str(s.identity[i]), str(s.expression[i]))
            frame[key] = frame.get(key, 0) + 1
            ident, expr = _safe_component(key[0]), _safe_component(key[1])
            paths.append(f"{ident}/{expr}/{expr}.{frame[key]:06d}.{fmt}")
    seen: dict[str, int] = {}
    for i, p in zip(idx.tolist(), paths):
        key = p.lower()  # also catch clashes on case-insensitive file systems
        if key in seen:
            raise ValueError(f"samples {seen[key]} and {i} would both be written to {p} in the {layout} "
                             "layout (it needs one sample per identity and expression); use --layout flat")
        seen[key] = i
    return paths
