"""Building a dataset store: :class:`StoreWriter`.

The writer builds the store (layout: :mod:`facefactor.data.store`) in a temporary sibling directory
(``facefactor._atomic.atomic_dir``) and renames it into place only when it closes without error,
streaming vertex rows to disk so it never holds more than one added batch in memory.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import json
import math
import os
import re
import struct
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

import facefactor
from facefactor._atomic import PARTIAL_MARKER, atomic_dir
from facefactor.data._checks import index_array, check_split_parts, first_appearance
from facefactor.data.store import FORMAT_VERSION, SAMPLE_COLUMNS

__all__ = ["StoreWriter"]

# Total size of the .npy header StoreWriter reserves (magic + version + length + dict), a multiple of 64.
_NPY_HEADER_BYTES = 256


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def _npy_header(shape: tuple[int, ...], dtype: np.dtype) -> bytes:
    """A .npy version 1.0 header of exactly _NPY_HEADER_BYTES bytes for a C-ordered array."""
    body = "{'descr': %r, 'fortran_order': False, 'shape': %r, }" % (
        np.lib.format.dtype_to_descr(np.dtype(dtype)), tuple(int(s) for s in shape))
    size = _NPY_HEADER_BYTES - 10
    if len(body) + 1 > size:  # pragma: no cover - only for absurd shapes
        raise ValueError(f"array shape {shape} is too large for the store header")
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", size) + (body.ljust(size - 1) + "\n").encode("latin1")


class _RowFile:
    """Append rows of fixed shape to a .npy file on disk; the header is written at close."""

    def __init__(self, path: Path, row_shape: tuple[int, ...], dtype: Any) -> None:
        self.path = path
        self.row_shape = tuple(row_shape)
        self.dtype = np.dtype(dtype)
        self.rows = 0
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(path, "wb")
        self._fh.write(_npy_header((0,) + self.row_shape, self.dtype))

    def append(self, block: np.ndarray) -> None:
        block = np.ascontiguousarray(block, dtype=self.dtype)
        self._fh.write(block.tobytes())
        self.rows += block.shape[0]

    def close(self) -> None:
        if self._fh.closed:
            return
        self._fh.seek(0)
        self._fh.write(_npy_header((self.rows,) + self.row_shape, self.dtype))
        self._fh.close()

    def discard(self) -> None:
        self._fh.close()


def _broadcast(value: Any, b: int, what: str) -> list[Any]:
    """One value per batch row: a scalar (or str) is repeated, a sequence must have b entries."""
    if isinstance(value, (str, bytes)) or np.ndim(value) == 0:
        return [value] * b
    values = list(value)
    if len(values) != b:
        raise ValueError(f"{what}: expected one value per mesh ({b}), got {len(values)}")
    return values


class StoreWriter:
    """Build a dataset store at ``path`` atomically, one mesh (or batch of meshes) at a time.

    Use as a context manager::

        with StoreWriter(out, name="fw", faces=faces, num_vertices=V) as w:
            w.add(verts, identity="Tester_1", expression="shape_0", is_neutral=True, source="...")
            w.add_split("default", train=[...], test=[...])
            w.meta["provenance"]["importer"] = "facewarehouse"

    Everything is built in a temporary sibling directory holding a ``.facefactor-partial`` marker,
    then renamed onto ``path`` when the block exits without an exception; on an exception the
    temporary directory is removed and ``path`` is untouched. Vertex rows are streamed straight to
    ``vertices.npy`` as they are added, so memory use does not grow with the number of samples.

    Args:
        path: the store directory to create.
        name: the dataset's name (meta.json).
        faces: (F, 3) integer triangles shared by all samples.
        num_vertices: V, the vertex count of every sample.
        num_samples: the number of samples that will be added, checked at close; None to accept
            any number (the store grows as samples come).
        overwrite: replace an existing store at ``path`` (a path that is not a store is never replaced).
        labels: ``{name: [column names]}`` of per-sample numeric labels every :meth:`add` must give.

    Raises:
        FileExistsError: ``path`` exists and not ``overwrite``.
        ValueError: bad faces; ``path`` exists but is not a dataset store.
    """

    def __init__(self, path: str | os.PathLike, *, name: str, faces: np.ndarray, num_vertices: int,
                 num_samples: int | None = None, overwrite: bool = False,
                 labels: Mapping[str, Sequence[str]] | None = None) -> None:
        self.path = Path(path)
        if not isinstance(num_vertices, (int, np.integer)) or num_vertices <= 0:
            raise ValueError(f"num_vertices must be a positive integer, got {num_vertices!r}")
        self.num_vertices = int(num_vertices)
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"expected faces of shape (F, 3), got {faces.shape}")
        if faces.dtype == bool or not np.issubdtype(faces.dtype, np.integer):
            raise TypeError(f"expected integer faces, got dtype {faces.dtype}")
        if faces.size and (faces.min() < 0 or faces.max() >= self.num_vertices):
            raise ValueError(f"face vertex indices must lie in [0, {self.num_vertices}), found "
                             f"[{faces.min()}, {faces.max()}]")
        self.faces = faces.astype(np.int64)
        if num_samples is not None and (not isinstance(num_samples, (int, np.integer)) or num_samples < 0):
            raise ValueError(f"num_samples must be a non-negative integer or None, got {num_samples!r}")
        self.num_samples = None if num_samples is None else int(num_samples)
        self.name = str(name)
        if self.path.exists() and overwrite:
            _check_replaceable(self.path)
        self.meta: dict[str, Any] = {"provenance": {}}
        self._identity: list[str] = []
        self._expression: list[str] = []
        self._intensity: list[float] = []
        self._neutral: list[bool] = []
        self._source: list[str] = []
        self._splits: dict[str, dict[str, list[int]]] = {}
        self._landmarks: np.ndarray | None = None
        self._landmark_names: list[str] | None = None
        self._regions: np.ndarray | None = None
        self._region_names: list[str] | None = None
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_dir(self.path, overwrite=overwrite))
        self._closed = False
        try:
            self._vertices = _RowFile(self._tmp / "vertices.npy", (self.num_vertices, 3), np.float32)
            self._labels: dict[str, tuple[list[str], _RowFile]] = {}
            self._label_aliases: dict[str, dict[str, list[str]]] = {}
            for label, columns in (labels or {}).items():
                self.declare_label(label, columns)
        except BaseException as err:
            self._abort(err)
            raise

    # -- context manager ------------------------------------------------------------------------

    def __enter__(self) -> "StoreWriter":
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if exc is None:
            self.close()
        else:
            self._abort(exc)

    def __len__(self) -> int:
        return len(self._identity)

    @property
    def tmp_path(self) -> Path:
        """The temporary directory being written (renamed onto ``path`` at close)."""
        return self._tmp

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"StoreWriter for {self.path} is closed")

    # -- content --------------------------------------------------------------------------------

    def declare_label(self, name: str, columns: Sequence[str],
                      aliases: Mapping[str, Sequence[str]] | None = None) -> None:
        """Declare a per-sample label array ``name`` with K named columns (before any :meth:`add`).

        ``aliases`` names groups of columns (e.g. a FACS action unit "AU12" for the two smile
        columns of an ICT-named "au" label); they go to ``meta["label_aliases"][name]``, so a model
        trained on the store learns the names from the data, not from a data source's table.
        """
        self._check_open()
        if len(self):
            raise ValueError(f"declare label {name!r} before adding samples")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or name.startswith("."):
            raise ValueError(f"label name {name!r} must be letters, digits, '_', '-' or '.'")
        if name in self._labels:
            raise ValueError(f"label {name!r} is declared twice")
        cols = [str(c) for c in columns]
        if not cols:
            raise ValueError(f"label {name!r} needs at least one column")
        groups = {str(k): [str(c) for c in v] for k, v in (aliases or {}).items()}
        for alias, members in groups.items():
            if not members or any(c not in cols for c in members):
                raise ValueError(f"label {name!r} alias {alias!r}: expected columns of the label, got {members}")
        self._labels[name] = (cols, _RowFile(self._tmp / "labels" / f"{name}.npy", (len(cols),), np.float32))
        if groups:
            self._label_aliases[name] = groups

    def add(self, vertices: np.ndarray, identity: str | Sequence[str], expression: str | Sequence[str], *,
            intensity: float | Sequence[float] | None = None, is_neutral: bool | Sequence[bool] = False,
            source: str | Sequence[str] = "", labels: Mapping[str, np.ndarray] | None = None) -> None:
        """Append one mesh (V, 3) or a batch (B, V, 3) of meshes, in mm.

        Args:
            vertices: (V, 3) or (B, V, 3) float vertex positions in mm (stored as float32).
            identity: identity name, or one per mesh.
            expression: expression label, or one per mesh.
            intensity: expression intensity (one or per mesh); default 0 for neutral meshes, 1 otherwise.
            is_neutral: whether the mesh is its identity's neutral face (one or per mesh).
            source: free text, usually the file the mesh came from (one or per mesh).
            labels: ``{name: (K,) or (B, K) values}`` for every declared label.

        Raises:
            ValueError: wrong shapes, non-finite coordinates, empty names, missing labels.
        """
        self._check_open()
        v = np.asarray(vertices)
        if v.ndim == 2:
            v = v[None]
        if v.ndim != 3 or v.shape[1:] != (self.num_vertices, 3):
            raise ValueError(f"expected vertices of shape (V, 3) or (B, V, 3) with V={self.num_vertices}, "
                             f"got {np.shape(vertices)} (sample {len(self)}"
                             + (f", {source!r})" if isinstance(source, str) and source else ")"))
        if not np.issubdtype(v.dtype, np.number) or v.dtype == bool:
            raise TypeError(f"expected float vertices, got dtype {v.dtype}")
        b = v.shape[0]
        ids = [str(x) for x in _broadcast(identity, b, "identity")]
        exprs = [str(x) for x in _broadcast(expression, b, "expression")]
        neutral = [bool(x) for x in _broadcast(is_neutral, b, "is_neutral")]
        sources = [str(x) for x in _broadcast(source, b, "source")]
        if intensity is None:
            values = [0.0 if n else 1.0 for n in neutral]
        else:
            values = [float(x) for x in _broadcast(intensity, b, "intensity")]
        v32 = v.astype(np.float32)
        for j in range(b):
            where = f"sample {len(self) + j}" + (f" ({sources[j]})" if sources[j] else "")
            if not ids[j]:
                raise ValueError(f"empty identity name for {where}")
            if not exprs[j]:
                raise ValueError(f"empty expression label for {where}")
            if not math.isfinite(values[j]):
                raise ValueError(f"intensity {values[j]} is not finite for {where}")
            if not np.isfinite(v32[j]).all():
                raise ValueError(f"non-finite vertex coordinates (NaN, inf or beyond float32) in {where}")
        label_rows = {}
        given = dict(labels or {})
        unknown = set(given) - set(self._labels)
        if unknown:
            raise ValueError(f"label(s) {sorted(unknown)} were not declared (declared: {sorted(self._labels)})")
        for name, (cols, _) in self._labels.items():
            if name not in given:
                raise ValueError(f"label {name!r} is missing for sample {len(self)}")
            arr = np.asarray(given[name], dtype=np.float64)
            if arr.ndim == 1:
                arr = arr[None]
            if arr.shape != (b, len(cols)):
                raise ValueError(f"label {name!r}: expected shape ({len(cols)},) or ({b}, {len(cols)}), "
                                 f"got {np.shape(given[name])} (sample {len(self)})")
            if not np.isfinite(arr).all():
                raise ValueError(f"label {name!r}: non-finite values for sample {len(self)}")
            label_rows[name] = arr
        if self.num_samples is not None and len(self) + b > self.num_samples:
            raise ValueError(f"more samples than the declared num_samples={self.num_samples}")
        self._vertices.append(v32)
        for name, arr in label_rows.items():
            self._labels[name][1].append(arr)
        self._identity += ids
        self._expression += exprs
        self._intensity += values
        self._neutral += neutral
        self._source += sources

    def set_landmarks(self, indices: Sequence[int] | np.ndarray, names: Sequence[str] | None = None) -> None:
        """Store (L,) landmark vertex indices (and optionally their names)."""
        self._check_open()
        idx = index_array(indices, "landmarks")
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_vertices):
            raise ValueError(f"landmark vertex indices must lie in [0, {self.num_vertices}), found "
                             f"[{idx.min()}, {idx.max()}]")
        if names is not None and len(names) != idx.size:
            raise ValueError(f"{len(names)} landmark names for {idx.size} landmarks")
        self._landmarks = idx
        self._landmark_names = None if names is None else [str(x) for x in names]

    def set_regions(self, regions: Sequence[int] | np.ndarray, names: Sequence[str]) -> None:
        """Store a region id per vertex: (V,) integers indexing ``names`` (e.g. rest, nose, eyes, mouth)."""
        self._check_open()
        reg = index_array(regions, "regions")
        names = [str(x) for x in names]
        if reg.shape != (self.num_vertices,):
            raise ValueError(f"expected regions of shape ({self.num_vertices},), got {np.shape(regions)}")
        if not names or len(set(names)) != len(names) or not all(names):
            raise ValueError(f"region names must be distinct non-empty strings, got {names}")
        if len(names) > np.iinfo(np.int16).max:
            raise ValueError(f"too many regions ({len(names)})")
        if reg.min() < 0 or reg.max() >= len(names):
            raise ValueError(f"region ids must lie in [0, {len(names)}) for names {names}, found "
                             f"[{reg.min()}, {reg.max()}]")
        self._regions = reg.astype(np.int16)
        self._region_names = names

    def add_split(self, name: str, train: Sequence[int] | np.ndarray, test: Sequence[int] | np.ndarray,
                  val: Sequence[int] | np.ndarray | None = None) -> None:
        """Record a split of sample indices (checked against the final sample count at close)."""
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError(f"split name must be a non-empty string, got {name!r}")
        parts = {"train": index_array(train, f"split {name!r} train"),
                 "test": index_array(test, f"split {name!r} test")}
        if val is not None:
            parts["val"] = index_array(val, f"split {name!r} val")
        for part, idx in parts.items():
            if idx.size and idx.min() < 0:
                raise ValueError(f"split {name!r} {part} has a negative index {idx.min()}")
        check_split_parts(name, parts, self.num_samples, "add_split")
        self._splits[name] = {k: np.sort(x).tolist() for k, x in parts.items()}

    # -- finishing ------------------------------------------------------------------------------

    def close(self) -> Path:
        """Finish the store and rename it onto ``path``; returns ``path``.

        Raises:
            ValueError: no samples; fewer samples than ``num_samples``; a split index out of range.
        """
        if self._closed:
            return self.path
        try:
            n = len(self)
            if n == 0:
                raise ValueError(f"no samples were added to {self.path}")
            if self.num_samples is not None and n != self.num_samples:
                raise ValueError(f"{n} samples were added to {self.path}, num_samples={self.num_samples}")
            for name, parts in self._splits.items():
                check_split_parts(name, {k: np.asarray(x, dtype=np.int64) for k, x in parts.items()}, n,
                                   f"store {self.path}")
            self._vertices.close()
            for _, rows in self._labels.values():
                rows.close()
            tmp = self._tmp
            np.save(tmp / "faces.npy", self.faces)
            with open(tmp / "samples.csv", "w", newline="", encoding="utf-8") as fh:
                writer = csv.writer(fh, lineterminator="\n")
                writer.writerow(SAMPLE_COLUMNS)
                for i in range(n):
                    writer.writerow([i, self._identity[i], self._expression[i], repr(self._intensity[i]),
                                     int(self._neutral[i]), self._source[i]])
            if self._landmarks is not None:
                np.save(tmp / "landmarks.npy", self._landmarks)
            if self._regions is not None:
                np.save(tmp / "regions.npy", self._regions)
            if self._splits:
                (tmp / "splits.json").write_text(json.dumps(self._splits) + "\n", encoding="utf-8")
            provenance = dict(self.meta.get("provenance") or {})
            provenance.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
            provenance.setdefault("facefactor_version", facefactor.__version__)
            meta: dict[str, Any] = {
                "format_version": FORMAT_VERSION,
                "name": self.name,
                "units": "mm",
                "num_samples": n,
                "num_vertices": self.num_vertices,
                "num_faces": int(self.faces.shape[0]),
                "identities": first_appearance(self._identity),
                "expressions": first_appearance(self._expression),
                "labels": {k: cols for k, (cols, _) in self._labels.items()},
                **({"label_aliases": self._label_aliases} if self._label_aliases else {}),
                "region_names": self._region_names,
                "landmark_names": self._landmark_names,
            }
            for key, value in self.meta.items():  # extras never replace the computed fields
                if key not in meta and key != "provenance":
                    meta[key] = value
            meta["provenance"] = provenance
            # meta.json last: a store without it is never taken for complete.
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n",
                                           encoding="utf-8")
        except BaseException as err:
            self._abort(err)
            raise
        self._closed = True
        self._stack.close()  # atomic_dir: remove the marker, rename onto path
        return self.path

    def abort(self) -> None:
        """Give up: remove the temporary directory; ``path`` is left as it was."""
        self._abort(RuntimeError("StoreWriter aborted"))

    def _abort(self, err: BaseException) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._vertices.discard()
        for _, rows in getattr(self, "_labels", {}).values():
            with contextlib.suppress(Exception):
                rows.discard()
        # Hand the exception to atomic_dir so that it removes the temporary directory.
        self._stack.__exit__(type(err), err, err.__traceback__)


def _check_replaceable(path: Path) -> None:
    """Refuse to overwrite anything but a store (or an unfinished one, or an empty directory)."""
    if not path.is_dir():
        raise ValueError(f"refusing to overwrite {path}: it is not a dataset store (not a directory)")
    if (path / "meta.json").exists() or (path / PARTIAL_MARKER).exists() or not any(path.iterdir()):
        return
    raise ValueError(f"refusing to overwrite {path}: it is not a dataset store (no meta.json)")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in meta.json")
