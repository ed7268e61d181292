"""The on-disk dataset store: N registered face meshes sharing one topology.

A store is a directory::

    meta.json         format_version, name, units ("mm"), num_samples, num_vertices, num_faces,
                      identities / expressions (first-appearance order), labels {name: [columns]},
                      region_names, landmark_names, provenance {...}
    vertices.npy      (N, V, 3) float32, opened memory-mapped (read-only)
    faces.npy         (F, 3) int64
    samples.csv       index, identity, expression, intensity, is_neutral, source
    labels/<name>.npy (N, K) float32 (optional; column names in meta["labels"][name])
    landmarks.npy     (L,) int64 vertex indices (optional)
    regions.npy       (V,) int16 indices into meta["region_names"] (optional)
    splits.json       {name: {"train": [...], "test": [...], "val": [...]?}} sample indices

:class:`StoreWriter` builds a store in a temporary sibling directory (``facefactor._atomic.atomic_dir``)
and renames it into place only when it closes without error, streaming vertex rows to disk so it
never holds more than one added batch in memory. :class:`Store` opens one, checks it thoroughly and
gives the memory-mapped arrays, the samples table, index look-ups, the mean face (in bounded chunks),
splits and a torch Dataset view.
"""

from __future__ import annotations

import contextlib
import csv
import datetime as _dt
import io as _io
import json
import math
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

import facefactor
from facefactor._atomic import PARTIAL_MARKER, atomic_dir

__all__ = [
    "FORMAT_VERSION",
    "SampleTable",
    "Split",
    "Store",
    "StoreWriter",
    "open_store",
    "export_store",
    "EXPORT_LAYOUTS",
]

#: Version of the on-disk layout written by :class:`StoreWriter` and accepted by :meth:`Store.open`.
FORMAT_VERSION = 1

SAMPLE_COLUMNS = ("index", "identity", "expression", "intensity", "is_neutral", "source")
EXPORT_LAYOUTS = ("flat", "facewarehouse", "coma")

# Bytes of vertex data read at a time by the chunked reductions (mean face, bounding box).
_CHUNK_BYTES = 32 * 1024 * 1024
# Total size of the .npy header StoreWriter reserves (magic + version + length + dict), a multiple of 64.
_NPY_HEADER_BYTES = 256


# ----------------------------------------------------------------------------------------------
# Small records
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleTable:
    """Per-sample labels of a store, one entry per sample, in store order.

    Attributes:
        identity: (N,) str, the subject of each sample.
        expression: (N,) str, the expression label of each sample.
        intensity: (N,) float32, expression intensity (0 for neutral samples).
        is_neutral: (N,) bool, True for the neutral sample(s) of an identity.
        source: (N,) str, where the sample came from (usually a path relative to the import source).
    """

    identity: np.ndarray
    expression: np.ndarray
    intensity: np.ndarray
    is_neutral: np.ndarray
    source: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.identity)
        for field in ("expression", "intensity", "is_neutral", "source"):
            if len(getattr(self, field)) != n:
                raise ValueError(f"SampleTable.{field} has {len(getattr(self, field))} entries, "
                                 f"identity has {n}")

    def __len__(self) -> int:
        return len(self.identity)


@dataclass(frozen=True)
class Split:
    """A train/test(/val) partition of a store's samples.

    Attributes:
        name: the split's name in ``splits.json``.
        train: (N_train,) int64 sample indices, sorted.
        test: (N_test,) int64 sample indices, sorted.
        val: (N_val,) int64 sample indices, sorted, or None when the split has no validation part.
    """

    name: str
    train: np.ndarray
    test: np.ndarray
    val: np.ndarray | None = None

    def parts(self) -> dict[str, np.ndarray]:
        """The non-empty parts by name: ``{"train": ..., "test": ..., "val": ...?}``."""
        out = {"train": self.train, "test": self.test}
        if self.val is not None:
            out["val"] = self.val
        return out


def _as_index_array(values: Any, what: str) -> np.ndarray:
    """(K,) int64 array of sample or vertex indices; raises TypeError for non-integers."""
    arr = np.asarray(values if values is not None else [])
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim != 1:
        raise ValueError(f"{what}: expected a 1-D list of indices, got shape {arr.shape}")
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{what}: expected integer indices, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _check_split_parts(name: str, parts: Mapping[str, np.ndarray], num_samples: int | None,
                       where: str) -> None:
    for part, idx in parts.items():
        if idx.size and num_samples is not None and (idx.min() < 0 or idx.max() >= num_samples):
            bad = idx[(idx < 0) | (idx >= num_samples)][0]
            raise ValueError(f"{where}: split {name!r} {part} index {bad} is out of range for "
                             f"{num_samples} samples")
        if np.unique(idx).size != idx.size:
            raise ValueError(f"{where}: split {name!r} {part} lists a sample more than once")
    keys = list(parts)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            common = np.intersect1d(parts[a], parts[b])
            if common.size:
                raise ValueError(f"{where}: split {name!r} has {common.size} samples in both {a} and "
                                 f"{b} (first: {int(common[0])})")


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


def _siblings(path: Path, kind: str) -> list[Path]:
    """Directories ``.<name>.<kind>-*`` beside ``path`` (atomic_dir's temporaries)."""
    parent = path.parent
    if not parent.is_dir():
        return []
    prefix = f".{path.name}.{kind}-"
    return sorted(p for p in parent.iterdir() if p.name.startswith(prefix) and p.is_dir())


class Store:
    """A dataset store opened for reading (see the module docstring for the layout).

    Use :meth:`Store.open` (or :func:`open_store`). Vertices stay on disk, memory-mapped; everything
    else (faces, samples table, labels vocabularies, splits) is small and loaded at open.
    """

    def __init__(self, path: Path, meta: dict[str, Any], vertices: np.ndarray, faces: np.ndarray,
                 samples: SampleTable, splits: dict[str, Split], landmarks: np.ndarray | None,
                 regions: np.ndarray | None) -> None:
        self.path = path
        self.meta = meta
        self._vertices = vertices
        self._faces = faces
        self._samples = samples
        self._splits = splits
        self._landmarks = landmarks
        self._regions = regions
        self._identities = list(meta["identities"])
        self._expressions = list(meta["expressions"])
        id_of = {name: i for i, name in enumerate(self._identities)}
        ex_of = {name: i for i, name in enumerate(self._expressions)}
        self.identity_ids = np.array([id_of[s] for s in samples.identity], dtype=np.int64)
        self.expression_ids = np.array([ex_of[s] for s in samples.expression], dtype=np.int64)
        self.identity_ids.setflags(write=False)
        self.expression_ids.setflags(write=False)
        self._label_cache: dict[str, np.ndarray] = {}

    # -- opening --------------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | os.PathLike) -> "Store":
        """Open and validate the store at ``path``.

        Raises:
            FileNotFoundError: ``path`` does not exist (the message mentions an unfinished write
                left beside it by a killed writer, if there is one).
            ValueError: ``path`` is not a complete store of this format version: a killed writer's
                directory, missing or truncated ``meta.json`` / arrays, shapes or counts that
                disagree with ``meta.json``, indices out of range.
        """
        path = Path(path)
        if not path.exists():
            hint = ""
            leftovers = _siblings(path, "partial")
            moved = _siblings(path, "old")
            if leftovers:
                hint = (f" ({leftovers[0].name} beside it is an unfinished store left by a writer that "
                        "was killed; delete it and import again)")
            elif moved:
                hint = (f" ({moved[0].name} beside it is the previous store, moved aside by an overwrite "
                        "that was interrupted; rename it back to use it)")
            raise FileNotFoundError(f"no dataset store at {path}{hint}")
        if not path.is_dir():
            raise ValueError(f"{path} is not a dataset store (a store is a directory)")
        if (path / PARTIAL_MARKER).exists():
            raise ValueError(f"{path} is an unfinished dataset store: its writer did not finish (it was "
                             f"killed or failed); delete it and import again")
        meta_path = path / "meta.json"
        if not meta_path.exists():
            raise ValueError(f"{path} is not a dataset store: it has no meta.json (an unfinished or "
                             "damaged write?)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError(f"{meta_path}: not valid JSON ({err}); the store is damaged or was not "
                             "written completely") from None
        if not isinstance(meta, dict):
            raise ValueError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(f"{meta_path}: format_version {version!r} is not supported (this facefactor "
                             f"reads version {FORMAT_VERSION})")
        for key in ("num_samples", "num_vertices", "num_faces"):
            if not isinstance(meta.get(key), int) or meta[key] < 0:
                raise ValueError(f"{meta_path}: {key} must be a non-negative integer, got {meta.get(key)!r}")
        for key in ("identities", "expressions"):
            if not isinstance(meta.get(key), list):
                raise ValueError(f"{meta_path}: {key} must be a list, got {meta.get(key)!r}")
        if meta.get("units", "mm") != "mm":
            raise ValueError(f"{meta_path}: units must be 'mm', got {meta.get('units')!r}")
        n, v, f = meta["num_samples"], meta["num_vertices"], meta["num_faces"]

        vertices = _open_npy(path / "vertices.npy", (n, v, 3), np.float32, mmap=True)
        faces = _open_npy(path / "faces.npy", (f, 3), np.int64, mmap=False)
        if faces.size and (faces.min() < 0 or faces.max() >= v):
            raise ValueError(f"{path / 'faces.npy'}: face vertex indices must lie in [0, {v}), found "
                             f"[{faces.min()}, {faces.max()}]")
        faces.setflags(write=False)
        samples = _read_samples(path / "samples.csv", n)
        _check_vocab(meta_path, "identities", meta["identities"], samples.identity)
        _check_vocab(meta_path, "expressions", meta["expressions"], samples.expression)

        labels = meta.get("labels", {})
        if not isinstance(labels, dict):
            raise ValueError(f"{meta_path}: labels must be an object {{name: [columns]}}")
        for name, columns in labels.items():
            if not isinstance(columns, list):
                raise ValueError(f"{meta_path}: labels[{name!r}] must be a list of column names")
            _open_npy(path / "labels" / f"{name}.npy", (n, len(columns)), np.float32, mmap=True)

        landmarks = None
        if (path / "landmarks.npy").exists():
            landmarks = _open_npy(path / "landmarks.npy", None, np.int64, mmap=False)
            if landmarks.ndim != 1:
                raise ValueError(f"{path / 'landmarks.npy'}: expected shape (L,), got {landmarks.shape}")
            if landmarks.size and (landmarks.min() < 0 or landmarks.max() >= v):
                raise ValueError(f"{path / 'landmarks.npy'}: landmark vertex indices must lie in [0, {v}), "
                                 f"found [{landmarks.min()}, {landmarks.max()}]")
            landmarks.setflags(write=False)
        regions = None
        if (path / "regions.npy").exists():
            regions = _open_npy(path / "regions.npy", (v,), np.int16, mmap=False)
            names = meta.get("region_names")
            if not isinstance(names, list) or not names:
                raise ValueError(f"{meta_path}: regions.npy is present but region_names is {names!r}")
            if regions.size and (regions.min() < 0 or regions.max() >= len(names)):
                raise ValueError(f"{path / 'regions.npy'}: region ids must lie in [0, {len(names)}) for "
                                 f"region_names {names}, found [{regions.min()}, {regions.max()}]")
            regions.setflags(write=False)

        splits = _read_splits(path / "splits.json", n)
        return cls(path, meta, vertices, faces, samples, splits, landmarks, regions)

    def __repr__(self) -> str:
        return (f"Store({str(self.path)!r}, samples={len(self)}, vertices={self.num_vertices}, "
                f"identities={len(self._identities)}, expressions={len(self._expressions)})")

    # -- sizes and arrays -----------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.meta["num_samples"])

    @property
    def name(self) -> str:
        return str(self.meta.get("name", self.path.name))

    @property
    def num_vertices(self) -> int:
        return int(self.meta["num_vertices"])

    @property
    def num_faces(self) -> int:
        return int(self.meta["num_faces"])

    @property
    def vertices(self) -> np.ndarray:
        """(N, V, 3) float32 read-only memory map of every sample's vertices, in mm."""
        return self._vertices

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) int64 triangles shared by every sample (read-only)."""
        return self._faces

    @property
    def samples(self) -> SampleTable:
        return self._samples

    # -- look-ups -------------------------------------------------------------------------------

    def identities(self) -> list[str]:
        """Identity names in order of first appearance in the store."""
        return list(self._identities)

    def expressions(self) -> list[str]:
        """Expression labels in order of first appearance in the store."""
        return list(self._expressions)

    def _mask(self, values: str | Sequence[str] | None, known: list[str], column: np.ndarray,
              what: str) -> np.ndarray:
        if values is None:
            return np.ones(len(self), dtype=bool)
        names = [values] if isinstance(values, str) else list(values)
        unknown = [x for x in names if x not in known]
        if unknown:
            shown = ", ".join(map(repr, known[:10])) + (", ..." if len(known) > 10 else "")
            raise ValueError(f"unknown {what} {unknown[0]!r} in store {self.path} (it has: {shown})")
        return np.isin(column, np.array(names, dtype=column.dtype))

    def indices(self, identity: str | Sequence[str] | None = None,
                expression: str | Sequence[str] | None = None) -> np.ndarray:
        """Sample indices with the given identity (or identities) and expression(s).

        Args:
            identity: an identity name or a list of them; None means all.
            expression: an expression label or a list of them; None means all.

        Returns:
            (K,) int64 sample indices in store order.

        Raises:
            ValueError: a name is not in the store.
        """
        mask = self._mask(identity, self._identities, self._samples.identity, "identity")
        mask &= self._mask(expression, self._expressions, self._samples.expression, "expression")
        return np.flatnonzero(mask).astype(np.int64)

    def neutral_index(self, identity: str) -> int | None:
        """Index of the first neutral sample of ``identity``, or None if it has none."""
        idx = self.indices(identity=identity)
        idx = idx[self._samples.is_neutral[idx]]
        return int(idx[0]) if idx.size else None

    def neutral_indices(self, identities: Sequence[str] | None = None) -> np.ndarray:
        """(K,) int64: the neutral sample of each identity (all identities by default), in order.

        Raises:
            ValueError: an identity has no neutral sample.
        """
        names = self._identities if identities is None else list(identities)
        out = []
        missing = []
        for name in names:
            i = self.neutral_index(name)
            if i is None:
                missing.append(name)
            else:
                out.append(i)
        if missing:
            raise ValueError(f"{len(missing)} identities have no neutral sample in {self.path}: "
                             + ", ".join(map(repr, missing[:10])) + (" ..." if len(missing) > 10 else ""))
        return np.array(out, dtype=np.int64)

    def _check_indices(self, indices: Any, what: str = "indices") -> np.ndarray:
        idx = _as_index_array(indices, what)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            bad = idx[(idx < -len(self)) | (idx >= len(self))][0]
            raise ValueError(f"{what}: sample index {bad} is out of range for {len(self)} samples")
        return np.where(idx < 0, idx + len(self), idx)

    def _chunks(self, indices: np.ndarray) -> Iterator[np.ndarray]:
        """Yield (B, V, 3) float32 blocks of ``vertices[indices]`` of at most ~_CHUNK_BYTES each."""
        rows = max(1, _CHUNK_BYTES // max(1, self.num_vertices * 12))
        for start in range(0, len(indices), rows):
            yield np.asarray(self._vertices[indices[start:start + rows]])

    def mean_face(self, indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Mean of the given samples' vertices (all samples by default), summed in float64.

        Reads the memory map in chunks of bounded size, so it works on stores larger than memory.

        Returns:
            (V, 3) float64 mean vertex positions in mm.

        Raises:
            ValueError: ``indices`` is empty or out of range.
        """
        idx = np.arange(len(self)) if indices is None else np.sort(self._check_indices(indices))
        if idx.size == 0:
            raise ValueError(f"mean_face of no samples: indices is empty (store {self.path})")
        total = np.zeros((self.num_vertices, 3), dtype=np.float64)
        for block in self._chunks(idx):
            total += block.sum(axis=0, dtype=np.float64)
        return total / idx.size

    def bounding_box(self, indices: Sequence[int] | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds over the given samples (all by default), read in bounded chunks.

        Returns:
            ``(lo, hi)``, each (3,) float64 in mm.
        """
        idx = np.arange(len(self)) if indices is None else np.sort(self._check_indices(indices))
        if idx.size == 0 or self.num_vertices == 0:
            raise ValueError(f"bounding_box of no vertices (store {self.path})")
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for block in self._chunks(idx):
            lo = np.minimum(lo, block.min(axis=(0, 1)))
            hi = np.maximum(hi, block.max(axis=(0, 1)))
        return lo, hi

    # -- labels, landmarks, regions, splits ----------------------------------------------------

    @property
    def label_names(self) -> list[str]:
        return list(self.meta.get("labels", {}))

    def label_columns(self, name: str) -> list[str]:
        """Column names of label array ``name``."""
        self._check_label(name)
        return list(self.meta["labels"][name])

    def _check_label(self, name: str) -> None:
        if name not in self.meta.get("labels", {}):
            raise ValueError(f"store {self.path} has no label {name!r} (it has: {self.label_names})")

    def labels(self, name: str) -> np.ndarray:
        """(N, K) float32 read-only memory map of label array ``name`` (e.g. action-unit weights)."""
        self._check_label(name)
        if name not in self._label_cache:
            self._label_cache[name] = np.load(self.path / "labels" / f"{name}.npy", mmap_mode="r")
        return self._label_cache[name]

    @property
    def landmarks(self) -> np.ndarray | None:
        """(L,) int64 landmark vertex indices, or None."""
        return self._landmarks

    @property
    def landmark_names(self) -> list[str] | None:
        names = self.meta.get("landmark_names")
        return list(names) if names is not None else None

    @property
    def regions(self) -> np.ndarray | None:
        """(V,) int16 region id of each vertex (indices into :attr:`region_names`), or None."""
        return self._regions

    @property
    def region_names(self) -> list[str] | None:
        names = self.meta.get("region_names")
        return list(names) if names is not None else None

    @property
    def splits(self) -> list[str]:
        """Names of the stored splits."""
        return list(self._splits)

    def split(self, name: str) -> Split:
        """The stored split ``name``.

        Raises:
            ValueError: the store has no such split.
        """
        if name not in self._splits:
            raise ValueError(f"store {self.path} has no split {name!r} (it has: {self.splits})")
        return self._splits[name]

    # -- torch ----------------------------------------------------------------------------------

    def torch_dataset(self, indices: Sequence[int] | np.ndarray | None = None) -> "StoreDataset":
        """A torch ``Dataset`` over the given samples that reads each item from the memory map.

        Items are dicts: ``vertices`` (V, 3) float32 tensor, ``index`` (the store index), ``identity``
        and ``expression`` (integer ids into :meth:`identities` / :meth:`expressions`), ``intensity``
        (float) and ``is_neutral`` (bool). The dataset pickles without its arrays (each DataLoader
        worker opens its own memory map), so ``num_workers > 0`` works.
        """
        idx = np.arange(len(self), dtype=np.int64) if indices is None else self._check_indices(indices)
        return _dataset_class()(self.path, idx, self.identity_ids, self.expression_ids,
                                self._samples.intensity, self._samples.is_neutral)


def open_store(path: str | os.PathLike) -> Store:
    """Open the store at ``path``; same as :meth:`Store.open`."""
    return Store.open(path)


def _open_npy(path: Path, shape: tuple[int, ...] | None, dtype: Any, *, mmap: bool) -> np.ndarray:
    if not path.exists():
        raise ValueError(f"{path} is missing: the store is incomplete or damaged")
    try:
        arr = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path}: unreadable array ({err}); the store is damaged or was not written "
                         "completely") from None
    if arr.dtype != np.dtype(dtype):
        raise ValueError(f"{path}: expected dtype {np.dtype(dtype)}, got {arr.dtype}")
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{path}: expected shape {tuple(shape)} (from meta.json), got {arr.shape}")
    return arr


def _read_samples(path: Path, n: int) -> SampleTable:
    if not path.exists():
        raise ValueError(f"{path} is missing: the store is incomplete or damaged")
    identity, expression, intensity, neutral, source = [], [], [], [], []
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or tuple(header) != SAMPLE_COLUMNS:
            raise ValueError(f"{path}:1: expected header {','.join(SAMPLE_COLUMNS)}, got "
                             f"{','.join(header) if header else 'an empty file'}")
        for row in reader:
            line = reader.line_num
            if len(row) != len(SAMPLE_COLUMNS):
                raise ValueError(f"{path}:{line}: expected {len(SAMPLE_COLUMNS)} fields, got {len(row)}")
            if row[0] != str(len(identity)):
                raise ValueError(f"{path}:{line}: expected index {len(identity)}, got {row[0]!r}")
            try:
                value = float(row[3])
            except ValueError:
                raise ValueError(f"{path}:{line}: intensity {row[3]!r} is not a number") from None
            if row[4] not in ("0", "1"):
                raise ValueError(f"{path}:{line}: is_neutral must be 0 or 1, got {row[4]!r}")
            identity.append(row[1])
            expression.append(row[2])
            intensity.append(value)
            neutral.append(row[4] == "1")
            source.append(row[5])
    if len(identity) != n:
        raise ValueError(f"{path}: has {len(identity)} samples, meta.json says {n}")
    table = SampleTable(identity=np.array(identity, dtype=str), expression=np.array(expression, dtype=str),
                        intensity=np.array(intensity, dtype=np.float32), is_neutral=np.array(neutral, dtype=bool),
                        source=np.array(source, dtype=str))
    for arr in (table.identity, table.expression, table.intensity, table.is_neutral, table.source):
        arr.setflags(write=False)
    return table


def _first_appearance(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def _check_vocab(meta_path: Path, key: str, vocab: list[Any], column: np.ndarray) -> None:
    order = _first_appearance(column.tolist())
    if list(vocab) != order:
        raise ValueError(f"{meta_path}: {key} {vocab[:5]}... disagree with samples.csv, whose first-appearance "
                         f"order is {order[:5]}...")


def _read_splits(path: Path, n: int) -> dict[str, Split]:
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected an object {{name: {{train, test, val?}}}}")
    splits = {}
    for name, parts in doc.items():
        if not isinstance(parts, dict) or "train" not in parts or "test" not in parts:
            raise ValueError(f"{path}: split {name!r} must have 'train' and 'test' lists")
        extra = set(parts) - {"train", "test", "val"}
        if extra:
            raise ValueError(f"{path}: split {name!r} has unknown parts {sorted(extra)}")
        arrays = {k: _as_index_array(parts[k], f"{path}: split {name!r} {k}") for k in parts}
        _check_split_parts(name, arrays, n, str(path))
        for a in arrays.values():
            a.setflags(write=False)
        splits[name] = Split(name, arrays["train"], arrays["test"], arrays.get("val"))
    return splits


# ----------------------------------------------------------------------------------------------
# torch view (the class is created on first use so importing the store does not import torch)
# ----------------------------------------------------------------------------------------------


class _StoreDatasetBase:
    """Map-style dataset over store samples; see :meth:`Store.torch_dataset`."""

    def __init__(self, path: Path, indices: np.ndarray, identity_ids: np.ndarray,
                 expression_ids: np.ndarray, intensity: np.ndarray, is_neutral: np.ndarray) -> None:
        self.path = Path(path)
        self.indices = np.asarray(indices, dtype=np.int64)
        self._identity_ids = np.asarray(identity_ids)
        self._expression_ids = np.asarray(expression_ids)
        self._intensity = np.asarray(intensity)
        self._is_neutral = np.asarray(is_neutral)
        self._vertices: np.ndarray | None = None

    def _memmap(self) -> np.ndarray:
        if self._vertices is None:
            self._vertices = np.load(self.path / "vertices.npy", mmap_mode="r")
        return self._vertices

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_vertices"] = None  # each process maps the file itself; never pickle the data
        return state

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, item: int) -> dict[str, Any]:
        import torch

        i = int(self.indices[item])
        verts = np.array(self._memmap()[i], dtype=np.float32)  # copy out of the read-only map
        return {
            "vertices": torch.from_numpy(verts),
            "index": i,
            "identity": int(self._identity_ids[i]),
            "expression": int(self._expression_ids[i]),
            "intensity": float(self._intensity[i]),
            "is_neutral": bool(self._is_neutral[i]),
        }


_DATASET_CLASS: type | None = None


def _dataset_class() -> type:
    global _DATASET_CLASS
    if _DATASET_CLASS is None:
        import torch.utils.data

        cls = type("StoreDataset", (_StoreDatasetBase, torch.utils.data.Dataset),
                   {"__module__": __name__, "__doc__": _StoreDatasetBase.__doc__})
        cls.__qualname__ = "StoreDataset"
        _DATASET_CLASS = cls
    return _DATASET_CLASS


def __getattr__(name: str) -> Any:
    # ``StoreDataset`` subclasses torch.utils.data.Dataset; it is built on first access so that
    # importing the store (e.g. for ``facefactor data info``) does not import torch. Pickle finds the
    # class by this name in DataLoader worker processes.
    if name == "StoreDataset":
        return _dataset_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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

    def declare_label(self, name: str, columns: Sequence[str]) -> None:
        """Declare a per-sample label array ``name`` with K named columns (before any :meth:`add`)."""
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
        self._labels[name] = (cols, _RowFile(self._tmp / "labels" / f"{name}.npy", (len(cols),), np.float32))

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
        idx = _as_index_array(indices, "landmarks")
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
        reg = _as_index_array(regions, "regions")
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
        parts = {"train": _as_index_array(train, f"split {name!r} train"),
                 "test": _as_index_array(test, f"split {name!r} test")}
        if val is not None:
            parts["val"] = _as_index_array(val, f"split {name!r} val")
        for part, idx in parts.items():
            if idx.size and idx.min() < 0:
                raise ValueError(f"split {name!r} {part} has a negative index {idx.min()}")
        _check_split_parts(name, parts, self.num_samples, "add_split")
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
                _check_split_parts(name, {k: np.asarray(x, dtype=np.int64) for k, x in parts.items()}, n,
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
                "identities": _first_appearance(self._identity),
                "expressions": _first_appearance(self._expression),
                "labels": {k: cols for k, (cols, _) in self._labels.items()},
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
