"""Wavefront OBJ: read vertices and faces, write them back.

Reading keeps ``v`` and ``f`` statements. Face vertices may be written ``v``, ``v/vt``,
``v/vt/vn`` or ``v//vn`` (mixed freely); only the vertex index is used. Indices count from 1;
negative indices count back from the last vertex defined above the face (``-1`` is the latest).
Polygons are fan-triangulated: ``(p0, pi, pi+1)`` for ``i = 1..k-2``. Values after ``x y z`` on a
``v`` line (a ``w`` or vertex colours) are ignored. Texture coordinates, normals, groups, objects,
smoothing groups, materials, line/point elements, free-form statements and comments are ignored;
any other statement is an error.

Parsing is vectorised: the file is read as bytes, lines are classified by their first bytes with
numpy, the ``v`` and ``f`` lines are gathered into two blocks and each block is parsed by one
``np.fromstring`` call. Validation is vectorised too; the offending line is looked up only once an
error is known to exist.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ._common import (bad_token, check_finite, check_write_input, fan_triangulate, parse_numbers, read_capped,
                      show_token, token_counts, token_start_mask, ws_mask)
from .mesh import DEFAULT_MAX_BYTES, Mesh, MeshFormatError

__all__ = ["read_obj", "write_obj", "OBJ_FLOAT_FORMAT"]

#: printf format of coordinates written by ``write_obj``: 17 significant digits, so that every
#: float64 reads back bit for bit (``%.9g`` would be enough for float32 data).
OBJ_FLOAT_FORMAT = "%.17g"

_IGNORED = frozenset(
    b"vt vn vp g o s mg usemtl mtllib l p cstype deg bmat step curv curv2 surf parm trim hole "
    b"scrv sp end con bevel c_interp d_interp lod shadow_obj trace_obj ctech stech".split())

_FACE_REF = re.compile(rb"[+-]?\d+(/([+-]?\d+)?(/([+-]?\d+)?)?)?")


def read_obj(path: str | os.PathLike, *, max_bytes: int | None = DEFAULT_MAX_BYTES) -> Mesh:
    """Read an OBJ file's vertices (in file order) and faces (fan-triangulated).

    Args:
        path: the .obj file.
        max_bytes: size cap in bytes (None: none); see ``facefactor.io.read_mesh``.

    Returns:
        Mesh with vertices (V, 3) float64 and faces (F, 3) int64, 0-based.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        MeshFormatError: naming the file and line, for binary data, an unknown statement, a
            non-numeric or non-finite coordinate, a ``v`` line with fewer than 3 values, a face
            with fewer than 3 vertices, a bad vertex reference, index 0, an index out of range,
            or a file without vertices or faces; also for a file over the size cap.
    """
    data = read_capped(path, max_bytes)
    vertices, faces = _parse_obj(data, path)
    return Mesh(vertices, faces)


def _line_at(data: bytes | bytearray, offset: int) -> int:
    """1-based line number of byte ``offset``."""
    return data.count(b"\n", 0, offset) + 1


def _gather(buf: bytearray, starts: np.ndarray, ends: np.ndarray, lines: np.ndarray) -> bytes:
    """The text of ``lines`` (sorted line indices) joined by newlines, copying runs at once."""
    breaks = np.flatnonzero(np.diff(lines) != 1) + 1
    first = np.concatenate([[0], breaks])
    last = np.concatenate([breaks, [len(lines)]]) - 1
    return b"\n".join(buf[starts[lines[a]]:ends[lines[b]]] for a, b in zip(first, last))


def _parse_obj(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    """Parse OBJ bytes into (V, 3) float64 vertices and (F, 3) int64 faces (0-based)."""
    nul = data.find(b"\0")
    if nul >= 0:
        raise MeshFormatError(path, "binary data (a NUL byte) where a text OBJ file was expected",
                              _line_at(data, nul))
    n = len(data)
    buf = bytearray(n + 3)  # the file and 3 newlines, so that c0..c2 below never run off
    buf[:n] = data
    buf[n:] = b"\n\n\n"
    pad = np.frombuffer(buf, dtype=np.uint8)  # a writable view of buf
    arr = pad[:n]
    newlines = np.flatnonzero(arr == 10)
    starts = np.concatenate([[0], newlines + 1])
    ends = np.concatenate([newlines, [n]])

    if b"#" in data:  # blank comments, from '#' to the end of its line
        hashes = np.flatnonzero(arr == 35)
        line_of = np.searchsorted(newlines, hashes)
        _, first = np.unique(line_of, return_index=True)
        first_hash, line_end = hashes[first], ends[line_of[first]]
        if len(first) < 256:
            for a, b in zip(first_hash.tolist(), line_end.tolist()):
                buf[a:b] = b" " * (b - a)
        else:
            delta = (np.bincount(first_hash, minlength=n + 1)
                     - np.bincount(line_end, minlength=n + 1))
            arr[np.cumsum(delta[:n]) > 0] = 32
    if b"\\" in data:
        cont = re.search(rb"\\[ \t]*\r?\n", buf)
        if cont is not None:
            raise MeshFormatError(path, "line continuation ('\\' at the end of a line) is not "
                                        "supported", _line_at(data, cont.start()))

    key = starts.copy()  # where each line's first token begins
    c0 = pad[key]
    lead = np.flatnonzero((c0 == 32) | (c0 == 9) | (c0 == 11) | (c0 == 12))
    for i in lead:  # rare: leading blanks
        line = buf[key[i]:ends[i]]
        key[i] += len(line) - len(line.lstrip())
    if lead.size:
        c0 = pad[key]
    c1 = pad[key + 1]
    c2 = pad[key + 2]
    blank = (c0 == 10) | (c0 == 13)
    sep1 = c1 <= 32
    is_v = (c0 == 118) & sep1  # 'v '
    is_f = (c0 == 102) & sep1  # 'f '
    is_v2 = (c0 == 118) & ((c1 == 116) | (c1 == 110) | (c1 == 112)) & (c2 <= 32)  # vt vn vp
    for i in np.flatnonzero(~(blank | is_v | is_f | is_v2)):
        keyword = bytes(buf[key[i]:ends[i]]).split(None, 1)[0]
        if keyword not in _IGNORED:
            raise MeshFormatError(
                path, f"unknown OBJ statement {show_token(keyword)} (expected 'v', 'f', 'vt', 'vn', "
                      f"'g', 'o', 's', 'usemtl', 'mtllib', ... or a comment)", int(i) + 1)

    v_lines = np.flatnonzero(is_v)
    f_lines = np.flatnonzero(is_f)
    if v_lines.size == 0:
        raise MeshFormatError(path, "empty mesh: no vertices (no 'v' lines)")
    arr[key[v_lines]] = 32  # blank the keywords: blocks hold only numbers
    arr[key[f_lines]] = 32
    vertices = _parse_vertices(path, buf, starts, ends, v_lines)
    if f_lines.size == 0:
        raise MeshFormatError(path, f"empty mesh: {v_lines.size} vertices but no faces "
                                    f"(no 'f' lines)")
    faces = _parse_faces(path, buf, starts, ends, v_lines, f_lines, len(vertices))
    check_finite(path, vertices, lambda i: int(v_lines[i]) + 1)
    return vertices, faces


def _parse_vertices(path, buf, starts, ends, v_lines) -> np.ndarray:
    block = _gather(buf, starts, ends, v_lines)
    counts, token_starts = token_counts(block, len(v_lines))
    values = parse_numbers(block, np.float64, len(token_starts))
    if values is None:
        for i in v_lines:
            tokens = bytes(buf[starts[i]:ends[i]]).split()
            bad = bad_token(tokens, np.float64)
            if bad is not None:
                raise MeshFormatError(path, f"non-numeric vertex coordinate {show_token(tokens[bad])}",
                                      int(i) + 1)
        raise MeshFormatError(path, "unreadable vertex coordinates")  # pragma: no cover
    short = counts < 3
    if short.any():
        i = int(np.flatnonzero(short)[0])
        raise MeshFormatError(path, f"a vertex needs 3 coordinates x y z, got {counts[i]}",
                              int(v_lines[i]) + 1)
    if (counts == 3).all():
        return values.reshape(-1, 3)
    first = np.cumsum(counts) - counts
    return values[first[:, None] + np.arange(3)]


def _parse_faces(path, buf, starts, ends, v_lines, f_lines, n_vertices) -> np.ndarray:
    block = _gather(buf, starts, ends, f_lines)
    counts, token_starts = token_counts(block, len(f_lines))
    idx = None
    if b"/" in block:
        # Parse every number with '/' read as a blank, then keep the numbers that begin where a
        # token began: the vertex indices. (A token that begins with '/' has no vertex index.)
        arr = np.frombuffer(block, dtype=np.uint8)
        ws = ws_mask(arr)
        split_starts = np.flatnonzero(token_start_mask(ws | (arr == 47)))
        values = parse_numbers(block.replace(b"/", b" "), np.int64, len(split_starts))
        if values is not None:
            is_vertex = token_start_mask(ws)[split_starts]
            if np.count_nonzero(is_vertex) == len(token_starts):
                idx = values[is_vertex]
    else:
        idx = parse_numbers(block, np.int64, len(token_starts))
    if idx is None:
        for i in f_lines:
            for tok in bytes(buf[starts[i]:ends[i]]).split():
                if _FACE_REF.fullmatch(tok) is None:
                    raise MeshFormatError(
                        path, f"bad face vertex {show_token(tok)} (expected v, v/vt, v/vt/vn or "
                              f"v//vn with integer indices)", int(i) + 1)
        raise MeshFormatError(path, "unreadable face indices")  # pragma: no cover
    short = counts < 3
    if short.any():
        i = int(np.flatnonzero(short)[0])
        raise MeshFormatError(path, f"a face needs at least 3 vertices, got {counts[i]}",
                              int(f_lines[i]) + 1)

    def line_of_token(t: int) -> int:
        return int(f_lines[np.searchsorted(np.cumsum(counts), t, side="right")]) + 1

    zero = idx == 0
    if zero.any():
        raise MeshFormatError(path, "face index 0: OBJ indices start at 1",
                              line_of_token(int(np.flatnonzero(zero)[0])))
    neg = idx < 0
    if neg.any():
        defined = np.repeat(np.searchsorted(v_lines, f_lines), counts)  # vertices above each line
        resolved = np.where(neg, defined + idx, idx - 1)
        before = neg & (resolved < 0)
        if before.any():
            t = int(np.flatnonzero(before)[0])
            raise MeshFormatError(
                path, f"relative face index {idx[t]} refers before the first vertex: only "
                      f"{defined[t]} vertices are defined above this line", line_of_token(t))
    else:
        resolved = idx - 1
    over = resolved >= n_vertices
    if over.any():
        t = int(np.flatnonzero(over)[0])
        raise MeshFormatError(path, f"face index {idx[t]} out of range: the file has "
                                    f"{n_vertices} vertices (valid 1..{n_vertices})",
                              line_of_token(t))
    faces, _ = fan_triangulate(resolved, counts)
    return faces


def write_obj(path: str | os.PathLike, vertices, faces) -> Path:
    """Write a triangle mesh as OBJ (``v`` and ``f`` lines only), atomically.

    Coordinates are written with ``OBJ_FLOAT_FORMAT`` (``%.17g``), so float64 values read back
    exactly; indices are 1-based. Vertex order is kept.

    Args:
        path: the output .obj file; its directory is created if missing.
        vertices: (V, 3) float array.
        faces: (F, 3) int array of 0-based vertex indices.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: if the arrays are malformed, not finite, out of range or empty.
        TypeError: if ``faces`` is not integer.
    """
    vertices, faces = check_write_input(vertices, faces)
    f = OBJ_FLOAT_FORMAT
    text = ((f"v {f} {f} {f}\n" * len(vertices)) % tuple(vertices.ravel().tolist())
            + ("f %d %d %d\n" * len(faces)) % tuple((faces + 1).ravel().tolist()))
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"# written by facefactor\n" + text.encode("ascii"))
    return path
