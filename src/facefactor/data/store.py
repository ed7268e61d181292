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

:class:`Store` opens one, checks it thoroughly and gives the memory-mapped arrays, the samples
table, index look-ups, the mean face (in bounded chunks), splits and a torch Dataset view.
:class:`~facefactor.data.store_writer.StoreWriter` builds one (``store_writer.py``);
:func:`~facefactor.data.store_export.export_store` writes one out as mesh files (``store_export.py``).
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from facefactor._batching import batches
from facefactor._atomic import PARTIAL_MARKER
from facefactor._jsonfile import read_json
from facefactor.data._checks import index_array, check_split_parts, first_appearance
from facefactor.data.tables import GroupMeans, NeutralTable, group_means, neutral_table

__all__ = [
    "FORMAT_VERSION",
    "SampleTable",
    "SPLIT_PARTS",
    "Split",
    "Store",
    "open_store",
]

#: Version of the on-disk layout written by :class:`StoreWriter` and accepted by :meth:`Store.open`.
FORMAT_VERSION = 1

SAMPLE_COLUMNS = ("index", "identity", "expression", "intensity", "is_neutral", "source")

#: Which samples of a split :meth:`Store.resolve` gives; "all" ignores the split (every sample).
SPLIT_PARTS = ("train", "test", "val", "all")

# Bytes of vertex data read at a time by the chunked reductions (mean face, bounding box).
_CHUNK_BYTES = 32 * 1024 * 1024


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
        self._neutrals: NeutralTable | None = None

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
        meta = read_json(meta_path, "; the store is damaged or was not written completely")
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

    def tensor(self, indices: Sequence[int] | np.ndarray | None = None, dtype: Any = None) -> Any:
        """Vertices (B, V, 3) of ``indices`` (default every sample) as a torch tensor, in mm.

        A copy out of the read-only memory map (so torch does not warn about a non-writable
        array); ``dtype`` defaults to torch.float32.

        Raises:
            ValueError: an index out of range.
        """
        import torch

        idx = np.arange(len(self)) if indices is None else self._check_indices(indices)
        verts = np.array(self._vertices[idx], dtype=np.float32)  # a writable copy
        out = torch.from_numpy(verts)
        return out if dtype is None else out.to(dtype)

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

    def _known(self, names: list[str], known: list[str], what: str) -> list[str]:
        unknown = [x for x in names if x not in known]
        if unknown:
            shown = ", ".join(map(repr, known[:10])) + (", ..." if len(known) > 10 else "")
            raise ValueError(f"unknown {what} {unknown[0]!r} in store {self.path} (it has: {shown})")
        return names

    def _mask(self, values: str | Sequence[str] | None, known: list[str], column: np.ndarray,
              what: str) -> np.ndarray:
        if values is None:
            return np.ones(len(self), dtype=bool)
        names = self._known([values] if isinstance(values, str) else list(values), known, what)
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

    def neutral_table(self, indices: Sequence[int] | np.ndarray | None = None) -> NeutralTable:
        """Each identity's reference neutral (its first neutral sample) among ``indices``.

        See :func:`facefactor.data.tables.neutral_table`; the table of all samples (``indices``
        None) is computed once per open store.

        Raises:
            ValueError: an index out of range.
        """
        s = self._samples
        if indices is not None:
            return neutral_table(s.identity, s.is_neutral, self._check_indices(indices))
        if self._neutrals is None:
            self._neutrals = neutral_table(s.identity, s.is_neutral)
        return self._neutrals

    def neutral_index(self, identity: str) -> int | None:
        """Index of the first neutral sample of ``identity``, or None if it has none.

        Raises:
            ValueError: ``identity`` is not in the store.
        """
        self._known([identity], self._identities, "identity")
        i = int(self.neutral_table().of([identity])[0])
        return i if i >= 0 else None

    def neutral_indices(self, identities: Sequence[str] | None = None) -> np.ndarray:
        """(K,) int64: the neutral sample of each identity (all identities by default), in order.

        Raises:
            ValueError: an identity not in the store, or one without a neutral sample.
        """
        names = self._identities if identities is None else self._known(list(identities), self._identities,
                                                                         "identity")
        out = self.neutral_table().of(names)
        if (out < 0).any():  # the error names them
            self.neutral_table(self.indices(identity=names)).require(f"in store {self.path}")
        return out

    def group_means(self, by: str = "expression", indices: Sequence[int] | np.ndarray | None = None) -> GroupMeans:
        """The mean face of each group of the samples ``indices`` (all by default) by a samples column.

        Args:
            by: "expression" or "identity".
            indices: (n,) sample indices.

        Returns:
            :class:`facefactor.data.tables.GroupMeans` with ``means`` (G, V, 3) float64 in mm,
            summed over the memory map in bounded chunks.

        Raises:
            ValueError: an unknown column, no samples or an index out of range.
        """
        if by not in ("expression", "identity"):
            raise ValueError(f"group_means: by must be 'expression' or 'identity', got {by!r}")
        idx = np.arange(len(self)) if indices is None else self._check_indices(indices)
        keys = np.asarray(getattr(self._samples, by))[idx]
        return group_means(self._vertices, keys, idx, chunk=max(1, _CHUNK_BYTES // max(1, self.num_vertices * 12)))

    def _check_indices(self, indices: Any, what: str = "indices") -> np.ndarray:
        idx = index_array(indices, what)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            bad = idx[(idx < -len(self)) | (idx >= len(self))][0]
            raise ValueError(f"{what}: sample index {bad} is out of range for {len(self)} samples")
        return np.where(idx < 0, idx + len(self), idx)

    def _chunks(self, indices: np.ndarray) -> Iterator[np.ndarray]:
        """Yield (B, V, 3) float32 blocks of ``vertices[indices]`` of at most ~_CHUNK_BYTES each."""
        rows = max(1, _CHUNK_BYTES // max(1, self.num_vertices * 12))
        for block in batches(indices, rows):
            yield np.asarray(self._vertices[block])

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
            finite = np.isfinite(block)
            if not finite.all():  # a damaged store: the box of what is finite (see nonfinite_samples)
                lo = np.minimum(lo, np.where(finite, block, np.inf).min(axis=(0, 1)))
                hi = np.maximum(hi, np.where(finite, block, -np.inf).max(axis=(0, 1)))
                continue
            lo = np.minimum(lo, block.min(axis=(0, 1)))
            hi = np.maximum(hi, block.max(axis=(0, 1)))
        return lo, hi

    def nonfinite_samples(self, indices: Sequence[int] | np.ndarray | None = None) -> dict[int, int]:
        """Samples whose vertices hold NaN or inf (a damaged store: the writer refuses them), read in
        bounded chunks.

        Returns:
            ``{sample index: first vertex index with a non-finite coordinate}``, in sample order
            (empty for a sound store).
        """
        idx = np.arange(len(self)) if indices is None else np.sort(self._check_indices(indices))
        bad: dict[int, int] = {}
        start = 0
        for block in self._chunks(idx):
            rows = ~np.isfinite(block).all(axis=2)  # (B, V)
            for r in np.flatnonzero(rows.any(axis=1)):
                bad[int(idx[start + r])] = int(np.argmax(rows[r]))
            start += len(block)
        return bad

    def check_finite(self, indices: Sequence[int] | np.ndarray | None = None) -> None:
        """Raise ValueError naming the first samples with non-finite vertices, if any."""
        bad = self.nonfinite_samples(indices)
        if bad:
            raise ValueError(f"store {self.path}: {len(bad)} sample(s) have non-finite vertices (NaN or inf): "
                             + _describe_nonfinite(self, bad) + " (the store is damaged; `facefactor data info` "
                             "lists them; re-create it)")

    # -- labels, landmarks, regions, splits ----------------------------------------------------

    @property
    def label_names(self) -> list[str]:
        return list(self.meta.get("labels", {}))

    def label_columns(self, name: str) -> list[str]:
        """Column names of label array ``name``."""
        self._check_label(name)
        return list(self.meta["labels"][name])

    def label_aliases(self, name: str) -> dict[str, list[str]]:
        """Named groups of the columns of label ``name`` (``meta["label_aliases"]``; {} without)."""
        self._check_label(name)
        return {str(k): [str(c) for c in v] for k, v in self.meta.get("label_aliases", {}).get(name, {}).items()}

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

    def _meta_names(self, key: str) -> list[str] | None:
        names = self.meta.get(key)
        return list(names) if names is not None else None

    @property
    def landmark_names(self) -> list[str] | None:
        """Names of the landmarks (meta ``landmark_names``), or None."""
        return self._meta_names("landmark_names")

    @property
    def regions(self) -> np.ndarray | None:
        """(V,) int16 region id of each vertex (indices into :attr:`region_names`), or None."""
        return self._regions

    @property
    def region_names(self) -> list[str] | None:
        """Names of the regions (meta ``region_names``), or None."""
        return self._meta_names("region_names")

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

    def default_split(self) -> str | None:
        """The split used where none is named: "default" if the store has it, else its first split
        (None for a store without splits)."""
        if "default" in self._splits:
            return "default"
        return next(iter(self._splits), None)

    def resolve(self, split: str | None = None, part: str = "train") -> tuple[str | None, np.ndarray]:
        """The samples of ``part`` of a split: the one rule training, evaluation and the
        applications use to turn a (split, part) pair into sample indices.

        Args:
            split: a split name; None: :meth:`default_split`.
            part: "train", "test", "val" or "all" (every sample of the store; the split is ignored).

        Returns:
            ``(the split name used, or None for part "all"; (n,) int64 sample indices)``.

        Raises:
            ValueError: unknown part, no such split, a store without splits, an empty part.
        """
        if part not in SPLIT_PARTS:
            raise ValueError(f"unknown split part {part!r}; expected one of {', '.join(SPLIT_PARTS)}")
        if part == "all":
            return None, np.arange(len(self), dtype=np.int64)
        if split is None:
            split = self.default_split()
            if split is None:
                raise ValueError(f"store {self.path} has no splits; give --part all to use every sample")
        idx = getattr(self.split(split), part)
        if idx is None or len(idx) == 0:
            raise ValueError(f"split {split!r} of store {self.path} has no {part} samples")
        return split, np.asarray(idx, dtype=np.int64)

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
    try:
        return _read_samples_csv(path, n)
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); the store is damaged") from None
    except csv.Error as err:
        raise ValueError(f"{path}: malformed CSV ({err}); the store is damaged") from None


def _read_samples_csv(path: Path, n: int) -> SampleTable:
    identity, expression, intensity, neutral, source = [], [], [], [], []
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or tuple(header) != SAMPLE_COLUMNS:
            raise ValueError(f"{path}:1: expected header {','.join(SAMPLE_COLUMNS)}, got "
                             f"{repr(','.join(header))[:200] if header else 'an empty file'}")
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
            if not abs(value) <= float(np.finfo(np.float32).max):  # NaN, inf and what float32 cannot hold
                raise ValueError(f"{path}:{line}: intensity {row[3]!r} is not a finite float32")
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


def _check_vocab(meta_path: Path, key: str, vocab: list[Any], column: np.ndarray) -> None:
    order = first_appearance(column.tolist())
    if list(vocab) != order:
        raise ValueError(f"{meta_path}: {key} {vocab[:5]}... disagree with samples.csv, whose first-appearance "
                         f"order is {order[:5]}...")


def _read_splits(path: Path, n: int) -> dict[str, Split]:
    if not path.exists():
        return {}
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected an object {{name: {{train, test, val?}}}}")
    splits = {}
    for name, parts in doc.items():
        if not isinstance(parts, dict) or "train" not in parts or "test" not in parts:
            raise ValueError(f"{path}: split {name!r} must have 'train' and 'test' lists")
        extra = set(parts) - {"train", "test", "val"}
        if extra:
            raise ValueError(f"{path}: split {name!r} has unknown parts {sorted(extra)}")
        arrays = {k: index_array(parts[k], f"{path}: split {name!r} {k}") for k in parts}
        check_split_parts(name, arrays, n, str(path))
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


def _describe_nonfinite(store: Store, bad: dict[int, int], limit: int = 3) -> str:
    ident, expr = store.samples.identity, store.samples.expression
    shown = [f"sample {i} ({ident[i]}/{expr[i]}) at vertex {v}" for i, v in list(bad.items())[:limit]]
    return ", ".join(shown) + (f", and {len(bad) - limit} more" if len(bad) > limit else "")
