"""Index and split checks shared by the store reader, the writer and the split builders."""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np


def index_array(values: Any, what: str) -> np.ndarray:
    """(K,) int64 array of sample or vertex indices; raises TypeError for non-integers."""
    arr = np.asarray(values if values is not None else [])
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim != 1:
        raise ValueError(f"{what}: expected a 1-D list of indices, got shape {arr.shape}")
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{what}: expected integer indices, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def check_split_parts(name: str, parts: Mapping[str, np.ndarray], num_samples: int | None,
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


def first_appearance(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))
