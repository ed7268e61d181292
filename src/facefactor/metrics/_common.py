"""Input checks shared by the metric modules (private).

Metrics take numpy arrays or torch tensors and compute in float64. Vertex arrays are (V, 3)
for one mesh or (B, V, 3) for a batch; results keep or drop the batch axis accordingly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__: list[str] = []


def _is_torch(x: Any) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def to_numpy(x: Any, name: str, *, dtype: Any = np.float64) -> np.ndarray:
    """``x`` (numpy, torch, sequence) as a numpy array of ``dtype`` (None keeps the dtype)."""
    if _is_torch(x):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric array, got {type(x).__name__}") from exc


def check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: contains NaN or inf (first at index {tuple(int(i) for i in bad)})")


def as_vertex_batch(x: Any, name: str, *, allow_empty: bool = False) -> tuple[np.ndarray, bool]:
    """Return ``(verts (B, V, 3) float64, batched)``; ``batched`` is False for (V, 3) input."""
    arr = to_numpy(x, name)
    if arr.ndim == 2 and arr.shape[-1] == 3:
        arr, batched = arr[None], False
    elif arr.ndim == 3 and arr.shape[-1] == 3:
        batched = True
    else:
        raise ValueError(f"{name}: expected shape (V, 3) or (B, V, 3), got {tuple(arr.shape)}")
    if arr.shape[1] == 0 and not allow_empty:
        raise ValueError(f"{name}: expected at least one vertex, got shape {tuple(arr.shape)}")
    check_finite(arr, name)
    return arr, batched


def vertex_pair(pred: Any, gt: Any, pred_name: str = "pred", gt_name: str = "gt"
                ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Two corresponded vertex arrays of the same shape, as (B, V, 3) float64."""
    p, pb = as_vertex_batch(pred, pred_name)
    g, gb = as_vertex_batch(gt, gt_name)
    if pb != gb or p.shape != g.shape:
        raise ValueError(f"{pred_name} and {gt_name}: expected the same shape, got "
                         f"{tuple(to_numpy(pred, pred_name).shape)} and {tuple(to_numpy(gt, gt_name).shape)}")
    return p, g, pb


def _vertex_indices(x: Any, num_vertices: int, name: str, shape: str, axis: int, what: str) -> np.ndarray:
    """An int64 index array of ``shape`` ("(F, 3)": axis 1 of size 3; "(2, E)": axis 0 of size 2)
    with every index in [0, num_vertices); ``what`` names an item (a row for faces, a column for
    edges) in the out-of-range message."""
    arr = to_numpy(x, name, dtype=None)
    size = 3 if axis == 1 else 2
    if arr.ndim != 2 or arr.shape[axis] != size:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(arr.shape)}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name}: expected integer vertex indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    if arr.size and (arr.min() < 0 or arr.max() >= num_vertices):
        k = int(np.argwhere((arr < 0) | (arr >= num_vertices))[0, 1 - axis])
        item = arr[k] if axis == 1 else arr[:, k]
        raise ValueError(f"{name}: vertex index out of range [0, {num_vertices}) in {what} {k}: {item.tolist()}")
    return arr


def as_faces(faces: Any, num_vertices: int, name: str = "faces") -> np.ndarray:
    """(F, 3) int64 triangles with indices in [0, num_vertices)."""
    return _vertex_indices(faces, num_vertices, name, "(F, 3)", 1, "face")


def as_edges(edges: Any, num_vertices: int, name: str = "edges") -> np.ndarray:
    """(2, E) int64 edges with indices in [0, num_vertices) and no self-loops."""
    arr = _vertex_indices(edges, num_vertices, name, "(2, E)", 0, "edge")
    loops = np.flatnonzero(arr[0] == arr[1])
    if loops.size:
        raise ValueError(f"{name}: edge {int(loops[0])} joins vertex {int(arr[0, loops[0]])} to itself")
    return arr


def as_labels(labels: Any, n: int, name: str) -> np.ndarray:
    """A 1-D label array of length ``n`` (any hashable dtype numpy can sort)."""
    arr = to_numpy(labels, name, dtype=None)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValueError(f"{name}: expected shape ({n},), got {tuple(arr.shape)}")
    return arr


def rng_from(seed: Any) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)):
        return np.random.default_rng(seed)
    raise TypeError(f"seed: expected None, an int or a numpy Generator, got {type(seed).__name__}")


def positive_int(value: Any, name: str, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return int(value)
