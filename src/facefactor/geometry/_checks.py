"""The input checks of the geometry functions, in one place.

``check_faces`` / ``check_vertices``: a triangle list (no repeated vertex in a triangle) and
vertex positions, numpy only; ``check_points`` / ``check_triangles``: point sets and a non-empty
triangle list, torch tensors accepted (detached and converted); ``num_vertices_of``: the vertex
count a triangle list implies.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["check_faces", "check_points", "check_triangles", "check_vertices", "is_torch", "num_vertices_of"]


def check_faces(faces, num_vertices: int | None = None, *, name: str = "faces") -> np.ndarray:
    """Validate a triangle list and return it as a C-contiguous (F, 3) int64 array.

    Args:
        faces: (F, 3) integer array (numpy or anything ``np.asarray`` accepts).
        num_vertices: if given, every index must lie in ``[0, num_vertices)``.
        name: what to call the array in error messages.

    Returns:
        (F, 3) int64 array.

    Raises:
        TypeError: if ``faces`` is not of an integer dtype.
        ValueError: if the shape is not (F, 3), an index is negative or ``>= num_vertices``, or a
            triangle repeats a vertex.
    """
    arr = np.asarray(faces)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"expected {name} of shape (F, 3), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"expected integer {name}, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    if arr.size:
        lo = int(arr.min())
        if lo < 0:
            bad = int(np.argwhere(arr < 0)[0, 0])
            raise ValueError(f"{name} has a negative vertex index {lo} (face {bad})")
        if num_vertices is not None:
            hi = int(arr.max())
            if hi >= num_vertices:
                bad = int(np.argwhere(arr >= num_vertices)[0, 0])
                raise ValueError(
                    f"{name} index {hi} out of range for {num_vertices} vertices (face {bad})")
        rep = (arr[:, 0] == arr[:, 1]) | (arr[:, 1] == arr[:, 2]) | (arr[:, 0] == arr[:, 2])
        if rep.any():
            bad = int(np.flatnonzero(rep)[0])
            raise ValueError(f"{name} {bad} repeats a vertex: {arr[bad].tolist()}")
    return arr


def check_vertices(verts, *, name: str = "verts", batched: bool | None = False) -> np.ndarray:
    """Validate vertex positions and return them as float64.

    Args:
        verts: (V, 3) float (or (B, V, 3) when ``batched`` is True; either when None).
        name: what to call the array in error messages.
        batched: expected rank: False -> (V, 3), True -> (B, V, 3), None -> either.

    Returns:
        float64 array of the same shape (a copy only where the dtype changes).

    Raises:
        TypeError: for a non-numeric dtype.
        ValueError: for a wrong shape or non-finite values.
    """
    arr = np.asarray(verts)
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"expected numeric {name}, got dtype {arr.dtype}")
    ranks = {False: (2,), True: (3,), None: (2, 3)}[batched]
    if arr.ndim not in ranks or arr.shape[-1] != 3:
        want = {False: "(V, 3)", True: "(B, V, 3)", None: "(V, 3) or (B, V, 3)"}[batched]
        raise ValueError(f"expected {name} of shape {want}, got {arr.shape}")
    arr = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise ValueError(f"{name} has a non-finite value at index {bad}")
    return arr


def is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def check_points(x: Any, name: str, *, batched: bool | None = False, channels: int | None = 3,
                  allow_empty: bool = False) -> np.ndarray:
    """Return ``x`` as a finite float64 array of shape (P, C) or (B, P, C).

    ``batched``: False -> (P, C) only; True -> (B, P, C) only; None -> either.
    """
    if is_torch(x):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric array, got {type(x).__name__}") from exc
    allowed = {False: (2,), True: (3,), None: (2, 3)}[batched]
    c = "3" if channels == 3 else ("C" if channels is None else str(channels))
    want = {False: f"(P, {c})", True: f"(B, P, {c})", None: f"(P, {c}) or (B, P, {c})"}[batched]
    if arr.ndim not in allowed or (channels is not None and arr.shape[-1] != channels):
        raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
    if not allow_empty and arr.shape[-2] == 0:
        raise ValueError(f"{name}: expected at least one point, got shape {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        where = tuple(int(i) for i in bad)
        raise ValueError(f"{name}: contains NaN or inf (first at index {where})")
    return arr


def check_triangles(faces: Any, num_vertices: int, name: str = "faces") -> np.ndarray:
    """Return ``faces`` as an int64 (F, 3) array with indices in [0, num_vertices)."""
    if is_torch(faces):
        faces = faces.detach().cpu().numpy()
    arr = np.asarray(faces)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (F, 3), got {tuple(arr.shape)}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise TypeError(f"{name}: expected integer vertex indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one triangle, got shape (0, 3)")
    lo, hi = int(arr.min()), int(arr.max())
    if lo < 0 or hi >= num_vertices:
        bad = lo if lo < 0 else hi
        row = int(np.argwhere((arr < 0) | (arr >= num_vertices))[0, 0])
        raise ValueError(
            f"{name}: vertex index {bad} out of range [0, {num_vertices}) in face {row}"
        )
    return arr


def num_vertices_of(faces: np.ndarray, num_vertices: int | None) -> int:
    if num_vertices is None:
        return int(faces.max()) + 1 if faces.size else 0
    if int(num_vertices) < 0:
        raise ValueError(f"expected num_vertices >= 0, got {num_vertices}")
    return int(num_vertices)
