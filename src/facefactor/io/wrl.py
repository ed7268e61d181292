"""VRML 2.0 (VRML97): read the IndexedFaceSet geometry of a .wrl file, as BU-3DFE ships it.

Each ``IndexedFaceSet`` contributes its ``coord Coordinate { point [ x y z, ... ] }`` and its
``coordIndex [ i0, i1, i2, -1, ... ]`` polygons (the last ``-1`` may be left out). Several
IndexedFaceSets (several Shapes) are concatenated in file order, their indices offset by the
vertices before them. Polygons are fan-triangulated: ``(p0, pi, pi+1)`` for ``i = 1..k-2``.

Everything else is skipped: appearances, textures, texture coordinates, normals, colours, other
nodes, ``DEF`` names and ``USE`` of nodes other than the coordinates. What would change the
geometry and is not supported raises an error rather than being dropped: ``coord USE``, a
``Transform`` with a non-identity translation, rotation or scale, and ``Inline``.

The scanner walks the structure token by token but jumps over numeric arrays with one
``bytes.find``; the point and index arrays it keeps are parsed by one ``np.fromstring`` each.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ._common import (bad_token, check_finite, check_nonempty, fan_triangulate, parse_numbers, read_capped,
                      show_token, token_counts)
from .mesh import DEFAULT_MAX_BYTES, Mesh, MeshFormatError

__all__ = ["read_wrl"]

_TOKEN = re.compile(rb'"(?:[^"\\]|\\.)*"|#[^\n]*|[{}\[\]]|[^\s,{}\[\]"#]+')
_SKIP = re.compile(rb"(?:[\s,]+|#[^\n]*)*")
_COMMENT = re.compile(rb"#[^\n]*")
_CLOSE_OR_COMMENT = re.compile(rb"\]|#[^\n]*")
_NUMERIC_START = frozenset(b"0123456789+-.]")
_TRANSFORM_IDENTITY = {b"translation": (3, (0.0, 0.0, 0.0)), b"scale": (3, (1.0, 1.0, 1.0)),
                       b"rotation": (4, None)}


def read_wrl(path: str | os.PathLike, *, max_bytes: int | None = DEFAULT_MAX_BYTES) -> Mesh:
    """Read the IndexedFaceSets of a VRML 2.0 file into one mesh (vertices in file order).

    Args:
        path: the .wrl file.
        max_bytes: size cap in bytes (None: none); see ``facefactor.io.read_mesh``.

    Returns:
        Mesh with vertices (V, 3) float64 (all IndexedFaceSets' points, concatenated) and faces
        (F, 3) int64.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        MeshFormatError: naming the file and line, for a file that is not VRML 2.0 (VRML 1.0,
            gzip-compressed, binary), unbalanced or truncated structure, non-numeric or
            non-finite values, a point count not a multiple of 3, polygons with fewer than 3
            vertices, indices out of range, an unsupported construct (``coord USE``, a
            non-identity ``Transform``, ``Inline``), no vertices or no faces, or a file over the
            size cap.
    """
    data = read_capped(path, max_bytes)
    if data[:2] == b"\x1f\x8b":
        raise MeshFormatError(path, "gzip-compressed VRML is not supported; decompress it first")
    if not data.startswith(b"#VRML"):
        raise MeshFormatError(path, f"not a VRML file: expected '#VRML V2.0 utf8' first, got "
                                    f"{show_token(data[:16])}", 1)
    if not data.startswith(b"#VRML V2.0"):
        header = data.split(b"\n", 1)[0].strip()
        raise MeshFormatError(path, f"only VRML 2.0 is supported, got {show_token(header)}", 1)
    nul = data.find(b"\0")
    if nul >= 0:
        raise MeshFormatError(path, "binary data (a NUL byte) where a text VRML file was expected",
                              _line(data, nul))
    return _Scanner(path, data).run()


def _line(data: bytes, offset: int) -> int:
    return data.count(b"\n", 0, offset) + 1


class _Scanner:
    """One pass over the file, keeping the IndexedFaceSets' points and coordIndex arrays."""

    def __init__(self, path, data: bytes):
        self.path = path
        self.data = data
        self.stack: list[bytes] = []  # node types for '{', b'[' for '['
        self.words: list[bytes] = []  # last few word tokens
        # per IndexedFaceSet: points, faces, byte offset of each point, of each face
        self.shapes: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.current: dict | None = None  # the IndexedFaceSet being read

    def error(self, reason: str, offset: int | None) -> MeshFormatError:
        return MeshFormatError(self.path, reason, None if offset is None
                               else _line(self.data, offset))

    def run(self) -> Mesh:
        data = self.data
        pos = data.find(b"\n") + 1 if b"\n" in data else len(data)  # past the header line
        while True:
            m = _TOKEN.search(data, pos)
            if m is None:
                break
            tok, start, pos = m.group(), m.start(), m.end()
            first = tok[:1]
            if first == b"#" or first == b'"':
                continue
            if tok == b"{":
                self.open_node(start)
            elif tok == b"}":
                self.close(b"}", start)
            elif tok == b"[":
                field = self.words[-1] if self.words else b""
                skip = _SKIP.match(data, pos).end()
                if skip < len(data) and data[skip] in _NUMERIC_START:
                    pos = self.numeric_array(field, pos, start)
                else:
                    self.stack.append(b"[")
            elif tok == b"]":
                self.close(b"]", start)
            else:
                pos = self.word(tok, start, pos)
        if self.stack:
            raise self.error(f"truncated file: {len(self.stack)} unclosed '{{' or '[' at the end",
                             len(data))
        return self.finish()

    def word(self, tok: bytes, start: int, pos: int) -> int:
        top = self.stack[-1] if self.stack else None
        prev = self.words[-1] if self.words else None
        if tok == b"USE" and prev == b"coord" and top == b"IndexedFaceSet":
            raise self.error("'coord USE' is not supported: give each IndexedFaceSet its own "
                             "Coordinate node", start)
        if tok == b"Inline":
            raise self.error("Inline nodes (geometry in another file) are not supported", start)
        if top == b"Transform" and tok in _TRANSFORM_IDENTITY:
            n, identity = _TRANSFORM_IDENTITY[tok]
            values = []
            while len(values) < n:
                m = _TOKEN.search(self.data, pos)
                if m is None:
                    raise self.error(f"truncated Transform {tok.decode()}", start)
                pos = m.end()
                if not m.group().startswith(b"#"):
                    values.append(m.group())
            try:
                numbers = tuple(float(v) for v in values)
            except ValueError:
                raise self.error(f"Transform {tok.decode()}: expected {n} numbers, got "
                                 f"{show_token(b' '.join(values))}", start) from None
            is_identity = numbers[3] == 0.0 if identity is None else numbers == identity
            if not is_identity:
                raise self.error(f"Transform with {tok.decode()} {' '.join(map(str, numbers))} "
                                 f"is not supported: only identity Transforms (the points are "
                                 f"read as written)", start)
        self.words = (self.words + [tok])[-4:]
        return pos

    def open_node(self, start: int) -> None:
        node = self.words[-1] if self.words else b""
        parent = self.stack[-1] if self.stack else None
        if node == b"IndexedFaceSet":
            if self.current is not None:
                raise self.error("IndexedFaceSet inside an IndexedFaceSet", start)
            self.current = {"points": None, "index": None, "offset": start}
        if node == b"Coordinate" and parent == b"IndexedFaceSet":
            field = self.words[-2] if len(self.words) >= 2 else b""
            if len(self.words) >= 4 and self.words[-3] == b"DEF":
                field = self.words[-4]
            if field == b"coord":
                node = b"Coordinate/coord"  # the coordinates of the current face set
        self.stack.append(node)
        self.words = []

    def close(self, bracket: bytes, start: int) -> None:
        expected = b"[" if bracket == b"]" else None
        if not self.stack or (self.stack[-1] == b"[") != (expected is not None):
            raise self.error(f"unbalanced {bracket.decode()!r}", start)
        node = self.stack.pop()
        if node == b"IndexedFaceSet":
            self.end_face_set(start)
        self.words = []

    def numeric_array(self, field: bytes, pos: int, start: int) -> int:
        end = pos
        while True:  # the closing ']', skipping comments
            m = _CLOSE_OR_COMMENT.search(self.data, end)
            if m is None or m.group() == b"]":
                end = -1 if m is None else m.start()
                break
            end = m.end()
        if end < 0:
            raise self.error(f"truncated file: no ']' closing the {field.decode(errors='replace')}"
                             f" array", start)
        top = self.stack[-1] if self.stack else None
        if top == b"Coordinate/coord" and field == b"point":
            if self.current["points"] is not None:
                raise self.error("two 'point' arrays in one Coordinate", start)
            values, offsets = self.parse(pos, end, np.float64)
            if values.size % 3:
                raise self.error(f"point array has {values.size} numbers, not a multiple of 3 "
                                 f"(x y z per point)", start)
            self.current["points"] = (values.reshape(-1, 3), offsets[::3])
        elif top == b"IndexedFaceSet" and field == b"coordIndex":
            if self.current["index"] is not None:
                raise self.error("two coordIndex arrays in one IndexedFaceSet", start)
            self.current["index"] = self.parse(pos, end, np.int64)
        self.words = []
        return end + 1

    def parse(self, pos: int, end: int, dtype) -> tuple[np.ndarray, np.ndarray]:
        """Numbers between ``pos`` and ``end``: (values, byte offset of each in the file)."""
        segment = self.data[pos:end]
        if b"#" in segment:
            segment = _COMMENT.sub(lambda m: b" " * len(m.group()), segment)
        segment = segment.replace(b",", b" ")
        n_lines = segment.count(b"\n") + 1
        _, token_starts = token_counts(segment, n_lines)
        values = parse_numbers(segment, dtype, len(token_starts))
        if values is None:
            tokens = segment.split()
            bad = bad_token(tokens, dtype)
            kind = "integer index" if dtype == np.int64 else "coordinate"
            where = pos + int(token_starts[bad]) if bad is not None else pos
            raise self.error(f"non-numeric {kind} "
                             f"{show_token(tokens[bad]) if bad is not None else ''}".rstrip(), where)
        return values, token_starts + pos

    def end_face_set(self, start: int) -> None:
        shape, self.current = self.current, None
        if shape["points"] is None or not len(shape["points"][0]):
            if shape["index"] is not None and shape["index"][0].size:
                raise self.error("IndexedFaceSet has a coordIndex but no coord Coordinate points",
                                 shape["offset"])
            return
        points, point_offsets = shape["points"]
        if shape["index"] is None:
            index, index_offsets = np.empty(0, np.int64), np.empty(0, np.int64)
        else:
            index, index_offsets = shape["index"]
        bad = (index < -1) | (index >= len(points))
        if bad.any():
            t = int(np.flatnonzero(bad)[0])
            raise self.error(f"coordIndex {index[t]} out of range: this IndexedFaceSet has "
                             f"{len(points)} points (valid 0..{len(points) - 1}, -1 ends a face)",
                             int(index_offsets[t]))
        ends = np.flatnonzero(index == -1)
        if index.size and index[-1] != -1:
            ends = np.append(ends, index.size)
        counts = np.diff(np.concatenate([[-1], ends])) - 1
        short = counts < 3
        if short.any():
            p = int(np.flatnonzero(short)[0])
            at = int(ends[p] - counts[p])  # first token of that polygon (or its -1)
            at = min(at, index.size - 1)
            raise self.error(f"a face needs at least 3 vertices, got {counts[p]}",
                             int(index_offsets[at]))
        keep = index >= 0
        faces, polygon = fan_triangulate(index[keep], counts)
        first_token = (ends - counts)[polygon]
        self.shapes.append((points, faces, point_offsets, index_offsets[first_token]))

    def finish(self) -> Mesh:
        n_vertices = sum(len(s[0]) for s in self.shapes)
        n_faces = sum(len(s[1]) for s in self.shapes)
        if n_vertices == 0:
            raise MeshFormatError(self.path, "empty mesh: no IndexedFaceSet with coord points")
        check_nonempty(self.path, n_vertices, n_faces)
        vertices = np.concatenate([s[0] for s in self.shapes])
        base = np.cumsum([0] + [len(s[0]) for s in self.shapes[:-1]])
        faces = np.concatenate([s[1] + b for s, b in zip(self.shapes, base)])
        point_offsets = np.concatenate([s[2] for s in self.shapes])
        check_finite(self.path, vertices, lambda i: _line(self.data, int(point_offsets[i])))
        return Mesh(vertices, faces)
