"""Stanford PLY: read ASCII and binary (little- or big-endian) meshes, write them.

Reading takes the ``vertex`` element's ``x``, ``y``, ``z`` (any numeric type; other vertex
properties such as normals or colours are skipped) and the ``face`` element's list property
``vertex_indices`` (or ``vertex_index``) with any integer count and index types; other face
properties and other elements are skipped. Polygons are fan-triangulated: ``(p0, pi, pi+1)`` for
``i = 1..k-2``. This covers the files CoMA ships (binary little-endian, float x y z, uchar/int
index lists).

Binary bodies are read with one ``np.frombuffer`` per element (lists of one length, the usual
case, as a fixed-size record; mixed lengths by a per-row loop). ASCII bodies are parsed per
element with one ``np.fromstring`` call.
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from ._common import (bad_token, check_face_range, check_finite, check_write_input, fan_triangulate,
                      parse_numbers, read_capped, show_token, token_counts)
from .mesh import DEFAULT_MAX_BYTES, Mesh, MeshFormatError

__all__ = ["read_ply", "write_ply"]

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_FACE_LISTS = ("vertex_indices", "vertex_index")
_MAX_HEADER = 1 << 20


@dataclass
class _Property:
    name: str
    type: str  # numpy type code of the value (list items for a list)
    count_type: str | None = None  # numpy type code of a list's count; None for a scalar


@dataclass
class _Element:
    name: str
    count: int
    line: int
    props: list[_Property] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(p.count_type is not None for p in self.props)


def read_ply(path: str | os.PathLike, *, max_bytes: int | None = DEFAULT_MAX_BYTES) -> Mesh:
    """Read a PLY file (ASCII or binary, either byte order): vertices in file order, triangles.

    Args:
        path: the .ply file.
        max_bytes: size cap in bytes (None: none); see ``facefactor.io.read_mesh``.

    Returns:
        Mesh with vertices (V, 3) float64 and faces (F, 3) int64.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        MeshFormatError: naming the file (and the line, for the header and ASCII bodies) for a
            missing or malformed header, a body shorter or longer than the header's counts say,
            non-numeric or non-finite values, faces with fewer than 3 vertices, indices out of
            range, no vertices or no faces, or a file over the size cap.
    """
    data = read_capped(path, max_bytes)
    fmt, elements, body, body_line = _parse_header(data, path)
    if fmt is None:
        vertices, indices, counts, row_line = _read_ascii(path, data[body:], elements, body_line)
    else:
        vertices, indices, counts = _read_binary(path, data, body, elements, fmt)
        row_line = None
    short = counts < 3
    if short.any():
        r = int(np.flatnonzero(short)[0])
        raise MeshFormatError(path, f"face {r} has {counts[r]} vertices; a face needs at least 3",
                              None if row_line is None else row_line("face", r))
    faces, polygon = fan_triangulate(indices, counts)
    check_finite(path, vertices, lambda i: None if row_line is None else row_line("vertex", i))
    check_face_range(path, faces, len(vertices),
                      lambda t: None if row_line is None
                      else row_line("face", int(polygon[t])))
    return Mesh(vertices, faces)


def _parse_header(data: bytes, path) -> tuple[str | None, list[_Element], int, int]:
    """Parse the header.

    Returns:
        (byte order '<' / '>' or None for ASCII, elements, byte offset of the body, 1-based line
        number of the body's first line).
    """
    if not re.match(rb"ply[ \t]*\r?\n", data):
        raise MeshFormatError(path, f"not a PLY file: expected 'ply' on the first line, got "
                                    f"{show_token(data[:16])}", 1)
    end = re.search(rb"(?m)^end_header[ \t]*(\r?\n|$)", data[:_MAX_HEADER])
    if end is None:
        raise MeshFormatError(path, "truncated or garbled header: no 'end_header' line")
    try:
        header = data[:end.start()].decode("ascii")
    except UnicodeDecodeError as exc:
        raise MeshFormatError(path, "binary garbage in the header (non-ASCII bytes)",
                              data.count(b"\n", 0, exc.start) + 1) from None
    lines = header.split("\n")
    fmt: str | None | bool = False
    elements: list[_Element] = []
    for number, raw in enumerate(lines[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _FORMATS or words[2] != "1.0":
                raise MeshFormatError(path, f"bad format line {raw.strip()!r} (expected 'format "
                                            f"ascii|binary_little_endian|binary_big_endian 1.0')",
                                      number)
            fmt = _FORMATS[words[1]]
        elif words[0] == "element":
            if len(words) != 3 or not re.fullmatch(r"\d+", words[2]):
                raise MeshFormatError(path, f"bad element line {raw.strip()!r} (expected "
                                            f"'element NAME COUNT')", number)
            if any(e.name == words[1] for e in elements):
                raise MeshFormatError(path, f"element {words[1]!r} declared twice", number)
            elements.append(_Element(words[1], int(words[2]), number))
        elif words[0] == "property":
            if not elements:
                raise MeshFormatError(path, "property before any element", number)
            props = elements[-1].props
            if len(words) == 3 and words[1] in _TYPES:
                prop = _Property(words[2], _TYPES[words[1]])
            elif (len(words) == 5 and words[1] == "list" and words[2] in _TYPES
                  and words[3] in _TYPES):
                if _TYPES[words[2]][0] not in "iu":
                    raise MeshFormatError(path, f"list count type must be an integer type, got "
                                                f"{words[2]!r}", number)
                prop = _Property(words[4], _TYPES[words[3]], _TYPES[words[2]])
            else:
                raise MeshFormatError(path, f"bad property line {raw.strip()!r} (expected "
                                            f"'property TYPE NAME' or 'property list COUNT_TYPE "
                                            f"TYPE NAME')", number)
            if any(p.name == prop.name for p in props):
                raise MeshFormatError(path, f"property {prop.name!r} declared twice", number)
            props.append(prop)
        else:
            raise MeshFormatError(path, f"unknown header line {raw.strip()[:60]!r}", number)
    if fmt is False:
        raise MeshFormatError(path, "header has no 'format' line")

    by_name = {e.name: e for e in elements}
    vertex = by_name.get("vertex")
    if vertex is None or vertex.count == 0:
        raise MeshFormatError(path, "empty mesh: no vertices (no 'vertex' element or count 0)")
    names = {p.name: p for p in vertex.props}
    for axis in "xyz":
        if axis not in names or names[axis].count_type is not None:
            raise MeshFormatError(path, f"vertex element has no scalar property {axis!r}",
                                  vertex.line)
    face = by_name.get("face")
    if face is None or face.count == 0:
        raise MeshFormatError(path, f"empty mesh: {vertex.count} vertices but no faces (no "
                                    f"'face' element or count 0)")
    lists = [p for p in face.props if p.name in _FACE_LISTS and p.count_type is not None]
    if not lists:
        raise MeshFormatError(path, "face element has no list property 'vertex_indices' or "
                                    "'vertex_index'", face.line)
    if lists[0].type[0] not in "iu":
        raise MeshFormatError(path, f"face indices must be of an integer type, got "
                                    f"{lists[0].type!r}", face.line)
    return fmt, elements, end.end(), len(lines) + 1


def _face_list(element: _Element) -> _Property:
    return next(p for p in element.props if p.name in _FACE_LISTS and p.count_type is not None)


# ------------------------------------------------------------------------------------ binary


def _read_binary(path, data: bytes, offset: int, elements: list[_Element], order: str):
    """Read a binary body: (vertices (V, 3) float64, face indices flat, face vertex counts)."""
    vertices = indices = counts = None
    for element in elements:
        if not element.has_lists:
            dtype = np.dtype([(p.name, order + p.type) for p in element.props])
            size = dtype.itemsize * element.count
            if offset + size > len(data):
                raise MeshFormatError(
                    path, f"truncated file: element {element.name!r} needs {size} bytes from "
                          f"offset {offset}, the file has {len(data) - offset} (are the header's "
                          f"counts right?)")
            if element.name == "vertex":
                rec = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
                vertices = np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
            offset += size
        elif element.name == "vertex":
            raise MeshFormatError(path, "vertex elements with list properties are not supported")
        elif element.name == "face":
            indices, counts, offset = _read_binary_lists(path, data, offset, element, order,
                                                         _face_list(element))
        else:
            _, _, offset = _read_binary_lists(path, data, offset, element, order, None)
    rest = data[offset:]
    if rest.strip():
        raise MeshFormatError(path, f"{len(rest)} bytes after the last element: the header's "
                                    f"counts do not match the data")
    return vertices, indices, counts


def _read_binary_lists(path, data: bytes, offset: int, element: _Element, order: str,
                       target: _Property | None):
    """Read an element with list properties.

    Returns (flat values of ``target`` as int64 (or None), per-row lengths of ``target``,
    offset after the element). Fast path: every list as long as in the first row, read as one
    fixed-size record array; otherwise a per-row loop.
    """
    n = element.count
    if n == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64), offset

    def truncated(at: int, row: int):
        return MeshFormatError(path, f"truncated file: element {element.name!r} row {row} runs "
                                     f"past the end of the data (byte offset {at}; are the "
                                     f"header's counts right?)")

    # lengths of the first row's lists
    pos, first = offset, {}
    for p in element.props:
        if p.count_type is None:
            pos += np.dtype(p.type).itemsize
            continue
        csize = np.dtype(p.count_type).itemsize
        if pos + csize > len(data):
            raise truncated(pos, 0)
        c = int(np.frombuffer(data, order + p.count_type, 1, pos)[0])
        first[p.name] = c
        pos += csize + max(c, 0) * np.dtype(p.type).itemsize
    fields = []
    for p in element.props:
        if p.count_type is None:
            fields.append((p.name, order + p.type))
        else:
            fields.append((" count " + p.name, order + p.count_type))
            if first[p.name] > 0:
                fields.append((p.name, order + p.type, (first[p.name],)))
    dtype = np.dtype(fields)
    if min(first.values()) >= 0 and offset + dtype.itemsize * n <= len(data):
        rec = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
        if all((rec[" count " + name] == c).all() for name, c in first.items()):
            if target is None:
                return None, None, offset + dtype.itemsize * n
            c = first[target.name]
            flat = (rec[target.name].astype(np.int64).reshape(-1) if c > 0
                    else np.empty(0, np.int64))
            return flat, np.full(n, c, dtype=np.int64), offset + dtype.itemsize * n

    # general case: lists of varying length, row by row
    unpack = {t: struct.Struct(order + c) for t, c in _STRUCT.items()}
    values, lengths = [], np.empty(n, dtype=np.int64)
    pos = offset
    for row in range(n):
        for p in element.props:
            if p.count_type is None:
                size = unpack[p.type].size
                if pos + size > len(data):
                    raise truncated(pos, row)
                pos += size
                continue
            cs = unpack[p.count_type]
            if pos + cs.size > len(data):
                raise truncated(pos, row)
            c = cs.unpack_from(data, pos)[0]
            pos += cs.size
            if c < 0:
                raise MeshFormatError(path, f"element {element.name!r} row {row}: negative list "
                                            f"length {c}")
            size = c * unpack[p.type].size
            if pos + size > len(data):
                raise truncated(pos, row)
            if p is target:
                values.append(np.frombuffer(data, order + p.type, c, pos))
                lengths[row] = c
            pos += size
    if target is None:
        return None, None, pos
    flat = (np.concatenate(values).astype(np.int64) if values else np.empty(0, np.int64))
    return flat, lengths, pos


# ------------------------------------------------------------------------------------- ascii


def _read_ascii(path, body: bytes, elements: list[_Element], body_line: int):
    """Read an ASCII body: (vertices, face indices flat, face vertex counts, row -> line)."""
    if b"\0" in body:
        raise MeshFormatError(path, "binary data (a NUL byte) in an ASCII PLY body",
                              body_line + body.count(b"\n", 0, body.find(b"\0")))
    lines = body.split(b"\n")
    first_line = {}  # element name -> 1-based file line of its first row
    pos = 0
    vertices = indices = counts = None
    for element in elements:
        rows = lines[pos:pos + element.count]
        line0 = body_line + pos
        first_line.setdefault(element.name, line0)
        if len(rows) < element.count or (rows and not rows[-1].strip()
                                         and pos + element.count == len(lines)):
            got = sum(1 for r in rows if r.strip())
            raise MeshFormatError(path, f"truncated file: expected {element.count} "
                                        f"{element.name!r} rows, found {got}",
                                  line0 + got)
        if element.name == "vertex" and vertices is None:
            values = _ascii_table(path, rows, element, line0)
            cols = [next(i for i, p in enumerate(element.props) if p.name == a) for a in "xyz"]
            vertices = np.ascontiguousarray(values[:, cols])
        elif element.name == "face" and indices is None:
            indices, counts = _ascii_face(path, rows, element, line0)
        pos += element.count
    for k, extra in enumerate(lines[pos:]):
        if extra.strip():
            raise MeshFormatError(path, f"unexpected data after the last element: "
                                        f"{show_token(extra.strip())} (are the header's counts "
                                        f"right?)", body_line + pos + k)

    def row_line(name: str, row: int) -> int:
        return first_line[name] + row

    return vertices, indices, counts, row_line


def _ascii_table(path, rows: list[bytes], element: _Element, line0: int) -> np.ndarray:
    """Parse rows of scalar properties into an (N, P) float64 table."""
    block = b"\n".join(rows)
    nprops = len(element.props)
    counts, token_starts = token_counts(block, len(rows))
    values = parse_numbers(block, np.float64, len(token_starts))
    if values is None:
        _raise_bad_number(path, rows, line0, np.float64)
    wrong = counts != nprops
    if wrong.any():
        r = int(np.flatnonzero(wrong)[0])
        raise MeshFormatError(path, f"{element.name} row {r}: expected {nprops} values, got "
                                    f"{counts[r]} (are the header's counts right?)", line0 + r)
    return values.reshape(len(rows), nprops)


def _raise_bad_number(path, rows, line0, dtype):
    for r, row in enumerate(rows):
        tokens = row.split()
        bad = bad_token(tokens, dtype)
        if bad is not None:
            raise MeshFormatError(path, f"non-numeric value {show_token(tokens[bad])}", line0 + r)
    raise MeshFormatError(path, "unreadable values")  # pragma: no cover


def _ascii_face(path, rows: list[bytes], element: _Element, line0: int):
    """Parse face rows: (flat int64 indices, per-face vertex counts)."""
    target = _face_list(element)
    if len(element.props) == 1:  # fast path: 'k i0 ... ik-1' per row
        block = b"\n".join(rows)
        tokens, token_starts = token_counts(block, len(rows))
        values = parse_numbers(block, np.float64, len(token_starts))
        if values is None:
            _raise_bad_number(path, rows, line0, np.float64)
        empty = tokens == 0
        if empty.any():
            r = int(np.flatnonzero(empty)[0])
            raise MeshFormatError(path, f"face row {r} is empty", line0 + r)
        start = np.cumsum(tokens) - tokens
        declared = values[start]
        wrong = declared != tokens - 1
        if wrong.any():
            r = int(np.flatnonzero(wrong)[0])
            raise MeshFormatError(path, f"face row {r} says {values[start[r]]:g} vertices but "
                                        f"lists {tokens[r] - 1} (are the header's counts "
                                        f"right?)", line0 + r)
        keep = np.ones(values.size, dtype=bool)
        keep[start] = False
        flat = values[keep]
        counts = tokens - 1
    else:  # general: walk the properties of each row
        parts, counts = [], np.empty(len(rows), dtype=np.int64)
        for r, row in enumerate(rows):
            tokens = row.split()
            bad = bad_token(tokens, np.float64)
            if bad is not None:
                raise MeshFormatError(path, f"non-numeric value {show_token(tokens[bad])}", line0 + r)
            k = 0
            for p in element.props:
                if p.count_type is None:
                    k += 1
                    continue
                c = float(tokens[k]) if k < len(tokens) else -1.0
                if c < 0 or c != int(c) or k + 1 + int(c) > len(tokens):
                    raise MeshFormatError(path, f"face row {r}: bad list for {p.name!r}",
                                          line0 + r)
                if p is target:
                    parts.append([float(t) for t in tokens[k + 1:k + 1 + int(c)]])
                    counts[r] = int(c)
                k += 1 + int(c)
            if k != len(tokens):
                raise MeshFormatError(path, f"face row {r}: expected {k} values, got "
                                            f"{len(tokens)}", line0 + r)
        flat = np.array([v for part in parts for v in part], dtype=np.float64)
    integral = flat == np.round(flat)
    if not integral.all():
        t = int(np.flatnonzero(~integral)[0])
        r = int(np.searchsorted(np.cumsum(counts), t, side="right"))
        raise MeshFormatError(path, f"face index {flat[t]:g} is not an integer", line0 + r)
    return flat.astype(np.int64), counts


# ------------------------------------------------------------------------------------ writer


def write_ply(path: str | os.PathLike, vertices, faces, *, binary: bool = True) -> Path:
    """Write a triangle mesh as PLY, atomically.

    Vertices are written as ``double`` (exact for float64 and float32 input), faces as
    ``list uchar int vertex_indices``. Binary output is little-endian; ASCII output writes
    coordinates with ``%.17g``, so float64 values read back exactly.

    Args:
        path: the output .ply file; its directory is created if missing.
        vertices: (V, 3) float array.
        faces: (F, 3) int array of 0-based vertex indices.
        binary: binary little-endian (default) or ASCII.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: if the arrays are malformed, not finite, out of range or empty, or there are
            2**31 vertices or more.
        TypeError: if ``faces`` is not integer.
    """
    vertices, faces = check_write_input(vertices, faces)
    if len(vertices) >= 2**31:
        raise ValueError(f"PLY 'int' indices hold fewer than 2**31 vertices, got {len(vertices)}")
    header = (
        "ply\n"
        f"format {'binary_little_endian' if binary else 'ascii'} 1.0\n"
        "comment written by facefactor\n"
        f"element vertex {len(vertices)}\n"
        "property double x\nproperty double y\nproperty double z\n"
        f"element face {len(faces)}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n").encode("ascii")
    if binary:
        rec = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rec["n"] = 3
        rec["i"] = faces
        body = vertices.astype("<f8").tobytes() + rec.tobytes()
    else:
        body = (("%.17g %.17g %.17g\n" * len(vertices)) % tuple(vertices.ravel().tolist())
                + ("3 %d %d %d\n" * len(faces)) % tuple(faces.ravel().tolist())).encode("ascii")
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(header + body)
    return path
