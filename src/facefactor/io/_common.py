"""Checks and parsers shared by the mesh readers and writers (private to ``facefactor.io``)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from .mesh import MAX_BYTES_ENV, Mesh, MeshFormatError, resolve_max_bytes


def read_capped(path: str | os.PathLike, max_bytes: int | None) -> bytes:
    """Read a whole file after checking it against the size cap.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        MeshFormatError: if the file is larger than the cap.
    """
    path = Path(path)
    cap = resolve_max_bytes(max_bytes)
    if not path.exists():
        raise FileNotFoundError(f"mesh file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"expected a mesh file, got a directory: {path}")
    size = path.stat().st_size
    if cap is not None and size > cap:
        raise MeshFormatError(
            path, f"file is {size} bytes, over the cap of {cap} bytes "
                  f"(pass max_bytes or set {MAX_BYTES_ENV} to raise it)")
    with open(path, "rb") as fh:
        data = fh.read(size + 1 if cap is None else min(size, cap) + 1)
    if cap is not None and len(data) > cap:  # grew while we read it
        raise MeshFormatError(path, f"file is over the cap of {cap} bytes")
    return data


def check_finite(path, vertices: np.ndarray, line_of: Callable[[int], int | None]) -> None:
    """Raise MeshFormatError naming the first non-finite vertex (and its line)."""
    finite = np.isfinite(vertices)
    if not finite.all():
        bad = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise MeshFormatError(path, f"vertex {bad} has a non-finite coordinate "
                                    f"{vertices[bad].tolist()}", line_of(bad))


def check_nonempty(path, n_vertices: int, n_faces: int) -> None:
    if n_vertices == 0:
        raise MeshFormatError(path, "empty mesh: no vertices")
    if n_faces == 0:
        raise MeshFormatError(path, f"empty mesh: {n_vertices} vertices but no faces")


def check_face_range(path, faces: np.ndarray, n_vertices: int,
                      line_of: Callable[[int], int | None], base: int = 0) -> None:
    """Raise MeshFormatError naming the first triangle with an index outside ``[0, V)``.

    ``base`` is added to the indices in the message (1 for OBJ, which counts from 1).
    """
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        bad = int(np.flatnonzero(((faces < 0) | (faces >= n_vertices)).any(axis=1))[0])
        row = faces[bad]
        idx = int(row[(row < 0) | (row >= n_vertices)][0]) + base
        raise MeshFormatError(
            path, f"face index {idx} out of range: the file has {n_vertices} vertices "
                  f"(valid {base}..{n_vertices - 1 + base})", line_of(bad))


def fan_triangulate(indices: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons given as a flat index array and per-polygon vertex counts.

    Args:
        indices: (sum(counts),) int64 vertex indices of all polygons, concatenated.
        counts: (P,) int64 number of vertices of each polygon, each >= 3.

    Returns:
        faces: (F, 3) int64 triangles ``(p0, pi, pi+1)`` for ``i = 1..k-2``, polygon by polygon.
        polygon: (F,) int64 index of the polygon each triangle came from.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.size and (counts == 3).all():
        return indices.reshape(-1, 3), np.arange(len(counts), dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ntri = counts - 2
    polygon = np.repeat(np.arange(len(counts), dtype=np.int64), ntri)
    first_tri = np.cumsum(ntri) - ntri
    i = np.arange(int(ntri.sum()), dtype=np.int64) - first_tri[polygon] + 1  # 1..k-2
    base = starts[polygon]
    faces = np.stack([indices[base], indices[base + i], indices[base + i + 1]], axis=1)
    return faces, polygon


def check_write_input(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validate arrays for writing; returns them as (V, 3) float64 and (F, 3) int64.

    Raises:
        ValueError: on bad shapes, non-finite vertices, out-of-range or too-large indices, or an
            empty mesh.
        TypeError: on non-integer faces.
    """
    mesh = Mesh(vertices, faces)
    if mesh.n_vertices == 0 or mesh.n_faces == 0:
        raise ValueError(f"refusing to write an empty mesh (V={mesh.n_vertices}, "
                         f"F={mesh.n_faces})")
    return mesh.vertices, mesh.faces


# ---------------------------------------------------------------------------------------------
# Vectorised text parsing shared by the text readers.


def ws_mask(arr: np.ndarray) -> np.ndarray:
    """(N,) bool: bytes that separate tokens (space and all control characters)."""
    return arr <= 32


def token_start_mask(ws: np.ndarray) -> np.ndarray:
    """(N,) bool: the first byte of each token, given the separator mask ``ws``."""
    start = ~ws
    start[1:] &= ws[:-1]
    return start


def token_counts(block: bytes, n_lines: int) -> tuple[np.ndarray, np.ndarray]:
    """Tokens per line of ``block`` (lines split by ``\\n``, tokens by whitespace).

    Args:
        block: text of ``n_lines`` lines joined by ``\\n``.
        n_lines: number of lines (``block.count(b"\\n") + 1``, or fewer if it ends with one).

    Returns:
        counts: (n_lines,) int64 tokens on each line.
        token_starts: (T,) int64 byte offset of each token in ``block``.
    """
    arr = np.frombuffer(block, dtype=np.uint8)
    token_starts = np.flatnonzero(token_start_mask(ws_mask(arr)))
    newlines = np.flatnonzero(arr == 10)
    line_of = np.searchsorted(newlines, token_starts)
    counts = np.bincount(line_of, minlength=n_lines)[:n_lines]
    return counts.astype(np.int64, copy=False), token_starts


def parse_numbers(block: bytes, dtype, n_tokens: int) -> np.ndarray | None:
    """Parse ``n_tokens`` whitespace-separated numbers; None if any token is not a number."""
    if n_tokens == 0:
        return np.empty(0, dtype=dtype)  # np.fromstring(b"  ") gives [-1.]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            values = np.fromstring(block, dtype=dtype, sep=" ")
    except (ValueError, DeprecationWarning):
        return None
    return values if values.size == n_tokens else None


def bad_token(tokens: list[bytes], dtype) -> int | None:
    """Index of the first token that ``np.fromstring`` does not read as one ``dtype`` number."""
    for i, tok in enumerate(tokens):
        if parse_numbers(tok, dtype, 1) is None:
            return i
    return None


def show_token(token: bytes, limit: int = 40) -> str:
    """A token for an error message: decoded, quoted, shortened."""
    text = token.decode("utf-8", errors="backslashreplace")
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)
