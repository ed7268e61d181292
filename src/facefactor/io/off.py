"""Object File Format (OFF): read the ASCII variant.

Layout: a keyword line ``OFF`` (``COFF``, ``NOFF``, ``CNOFF``, ``STOFF``... are accepted: the
extra per-vertex values they announce are skipped), a counts line ``V F [E]`` (which may share
the keyword's line), V vertex lines ``x y z [...]``, then F face lines ``k i0 ... ik-1 [colour]``
with 0-based indices. ``#`` starts a comment; blank lines are skipped. Polygons are
fan-triangulated: ``(p0, pi, pi+1)`` for ``i = 1..k-2``. Binary OFF is refused.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ._common import (bad_token, check_face_range, check_finite, check_nonempty, fan_triangulate,
                      parse_numbers, read_capped, show_token, token_counts)
from .mesh import DEFAULT_MAX_BYTES, Mesh, MeshFormatError

__all__ = ["read_off"]

_KEYWORD = re.compile(rb"(ST)?C?N?OFF")


def read_off(path: str | os.PathLike, *, max_bytes: int | None = DEFAULT_MAX_BYTES) -> Mesh:
    """Read an ASCII OFF file: vertices in file order, polygons fan-triangulated.

    Args:
        path: the .off file.
        max_bytes: size cap in bytes (None: none); see ``facefactor.io.read_mesh``.

    Returns:
        Mesh with vertices (V, 3) float64 and faces (F, 3) int64.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        MeshFormatError: naming the file and line, for a missing keyword or counts line, binary
            data, fewer lines than the counts say (truncated) or more, non-numeric or
            non-finite values, faces with fewer than 3 vertices, indices out of range, an empty
            mesh, or a file over the size cap.
    """
    data = read_capped(path, max_bytes)
    nul = data.find(b"\0")
    if nul >= 0:
        raise MeshFormatError(path, "binary data (a NUL byte) where a text OFF file was expected",
                              data.count(b"\n", 0, nul) + 1)
    if b"#" in data:
        data = re.sub(rb"#[^\n]*", b"", data)
    lines = data.split(b"\n")

    # keyword and counts
    i = 0
    while i < len(lines) and not lines[i].strip():
        i += 1
    if i == len(lines):
        raise MeshFormatError(path, "empty file: expected an 'OFF' line")
    words = lines[i].split()
    if _KEYWORD.fullmatch(words[0]) is None:
        raise MeshFormatError(path, f"not an OFF file: expected 'OFF' first, got "
                                    f"{show_token(words[0])}", i + 1)
    if len(words) > 1 and words[1].upper() == b"BINARY":
        raise MeshFormatError(path, "binary OFF is not supported", i + 1)
    counts_words = words[1:]
    counts_line = i + 1
    if not counts_words:
        i += 1
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i == len(lines):
            raise MeshFormatError(path, "truncated file: no 'V F E' counts line", counts_line)
        counts_words = lines[i].split()
        counts_line = i + 1
    if not 2 <= len(counts_words) <= 3 or not all(w.isdigit() for w in counts_words):
        raise MeshFormatError(path, f"bad counts line: expected 'V F [E]' (non-negative "
                                    f"integers), got {show_token(b' '.join(counts_words))}",
                              counts_line)
    nv, nf = int(counts_words[0]), int(counts_words[1])
    check_nonempty(path, nv, nf)
    body = counts_line  # index (0-based) of the first line after the counts

    # rows: the next nv + nf lines, unless there are blank lines among them
    chunk = lines[body:body + nv + nf]
    if len(chunk) == nv + nf and all(r.strip() for r in chunk):
        rows = np.arange(body, body + nv + nf)
        tail = range(body + nv + nf, len(lines))
    else:
        nonblank = [k for k in range(body, len(lines)) if lines[k].strip()]
        if len(nonblank) < nv + nf:
            if len(nonblank) < nv:
                reason = f"expected {nv} vertex lines, found {len(nonblank)}"
            else:
                reason = f"expected {nf} face lines, found {len(nonblank) - nv}"
            raise MeshFormatError(path, f"truncated file: {reason}",
                                  nonblank[-1] + 1 if nonblank else counts_line)
        rows = np.array(nonblank[:nv + nf], dtype=np.int64)
        chunk = [lines[k] for k in rows]
        tail = nonblank[nv + nf:]
    for k in tail:
        if lines[k].strip():
            raise MeshFormatError(path, f"unexpected data after the last face: "
                                        f"{show_token(lines[k].strip())} (are the counts right?)",
                                  k + 1)
    v_rows, f_rows = rows[:nv], rows[nv:nv + nf]

    vertices = _vertices(path, chunk[:nv], v_rows)
    indices, k = _faces(path, chunk[nv:], f_rows)
    faces, polygon = fan_triangulate(indices, k)
    check_finite(path, vertices, lambda r: int(v_rows[r]) + 1)
    check_face_range(path, faces, nv, lambda t: int(f_rows[polygon[t]]) + 1)
    return Mesh(vertices, faces)


def _numbers(path, rows: list[bytes], line_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(flat float64 values, tokens per row) of ``rows``; errors name the bad token's line."""
    block = b"\n".join(rows)
    counts, token_starts = token_counts(block, len(rows))
    values = parse_numbers(block, np.float64, len(token_starts))
    if values is None:
        for r, row in enumerate(rows):
            tokens = row.split()
            bad = bad_token(tokens, np.float64)
            if bad is not None:
                raise MeshFormatError(path, f"non-numeric value {show_token(tokens[bad])}",
                                      int(line_of[r]) + 1)
        raise MeshFormatError(path, "unreadable values")  # pragma: no cover
    return values, counts


def _vertices(path, rows, line_of) -> np.ndarray:
    values, counts = _numbers(path, rows, line_of)
    short = counts < 3
    if short.any():
        r = int(np.flatnonzero(short)[0])
        raise MeshFormatError(path, f"a vertex needs 3 coordinates x y z, got {counts[r]} (are "
                                    f"the counts right?)", int(line_of[r]) + 1)
    if (counts == 3).all():
        return values.reshape(-1, 3)
    start = np.cumsum(counts) - counts
    return values[start[:, None] + np.arange(3)]


def _faces(path, rows, line_of) -> tuple[np.ndarray, np.ndarray]:
    values, counts = _numbers(path, rows, line_of)
    start = np.cumsum(counts) - counts
    k = values[np.minimum(start, max(values.size - 1, 0))] if values.size else np.zeros(0)
    k = np.where(counts > 0, k, 0)
    bad = (k != np.round(k)) | (k < 3) | (counts < k + 1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        if k[r] != np.round(k[r]) or counts[r] == 0:
            reason = "a face line must start with its vertex count"
        elif k[r] < 3:
            reason = f"a face needs at least 3 vertices, got {k[r]:g}"
        else:
            reason = (f"face says {k[r]:g} vertices but lists {counts[r] - 1} (are the counts "
                      f"right?)")
        raise MeshFormatError(path, reason, int(line_of[r]) + 1)
    k = k.astype(np.int64)
    first = np.cumsum(k) - k
    at = np.repeat(start + 1 - first, k) + np.arange(int(k.sum()))
    flat = values[at]
    integral = flat == np.round(flat)
    if not integral.all():
        t = int(np.flatnonzero(~integral)[0])
        r = int(np.searchsorted(np.cumsum(k), t, side="right"))
        raise MeshFormatError(path, f"face index {flat[t]:g} is not an integer",
                              int(line_of[r]) + 1)
    return flat.astype(np.int64), k
