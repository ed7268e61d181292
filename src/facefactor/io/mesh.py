"""The triangle mesh type, the mesh-file error, and reading/writing dispatched on the file suffix.

Every reader returns vertices in file order: nothing is merged, deduplicated or reordered, since
dense correspondence between registered meshes depends on the order. Polygons are split into
triangles by one fixed fan rule: a polygon ``(p0, p1, ..., pk-1)`` becomes the triangles
``(p0, p1, p2), (p0, p2, p3), ..., (p0, pk-2, pk-1)``, i.e. ``(0, i, i+1)`` for ``i = 1..k-2``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_BYTES_ENV",
    "Mesh",
    "MeshFormatError",
    "READ_SUFFIXES",
    "WRITE_SUFFIXES",
    "read_mesh",
    "resolve_max_bytes",
    "write_mesh",
]

#: Default cap on the size of a mesh file a reader accepts (512 MiB).
DEFAULT_MAX_BYTES: int = 512 * 1024 * 1024

#: Environment variable that replaces ``DEFAULT_MAX_BYTES`` when set (a byte count; ``0`` or
#: ``none`` means no cap).
MAX_BYTES_ENV = "FACEFACTOR_MAX_MESH_BYTES"

#: Suffixes ``read_mesh`` understands (compared case-insensitively).
READ_SUFFIXES = (".obj", ".ply", ".off", ".wrl")

#: Suffixes ``write_mesh`` understands (compared case-insensitively).
WRITE_SUFFIXES = (".obj", ".ply")


class MeshFormatError(ValueError):
    """A mesh file that cannot be read as what its suffix says.

    The message begins with ``"<path>:<line>: "`` where a line of the file applies, else with
    ``"<path>: "``, followed by what was expected and what came.

    Attributes:
        path: the file.
        line: 1-based line number, or None where no line applies (binary data, whole-file checks).
        reason: the message without the location prefix.
    """

    def __init__(self, path: str | os.PathLike, reason: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.reason = reason
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # keep pickling (multiprocessing workers) working
        return (type(self), (self.path, self.reason, self.line))


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with vertices in file order.

    Attributes:
        vertices: (V, 3) float64 positions (millimetres once imported into a store).
        faces: (F, 3) int64 vertex indices, 0-based, each in ``[0, V)``.

    Raises:
        ValueError: if the shapes are not (V, 3) / (F, 3), the vertices are not finite, or a face
            index is out of range.
        TypeError: if ``faces`` is not of an integer dtype.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices)
        faces = np.asarray(self.faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"expected vertices of shape (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"expected faces of shape (F, 3), got {faces.shape}")
        if faces.size and not np.issubdtype(faces.dtype, np.integer):
            raise TypeError(f"expected integer faces, got dtype {faces.dtype}")
        vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        if not np.isfinite(vertices).all():
            bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
            raise ValueError(f"vertex {bad} is not finite: {vertices[bad].tolist()}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            bad = int(np.flatnonzero(((faces < 0) | (faces >= len(vertices))).any(axis=1))[0])
            raise ValueError(
                f"face {bad} = {faces[bad].tolist()} has an index outside [0, {len(vertices)})")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    @property
    def n_vertices(self) -> int:
        """Number of vertices V."""
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        """Number of triangles F."""
        return int(self.faces.shape[0])

    def __repr__(self) -> str:
        return f"Mesh(V={self.n_vertices}, F={self.n_faces})"


def resolve_max_bytes(max_bytes: int | None = DEFAULT_MAX_BYTES) -> int | None:
    """The size cap in effect: ``max_bytes``, with the default replaced by the environment.

    Args:
        max_bytes: a byte count, or None for no cap. The value ``DEFAULT_MAX_BYTES`` stands for
            "the default" and is replaced by ``$FACEFACTOR_MAX_MESH_BYTES`` when that is set.

    Returns:
        The cap in bytes, or None for no cap.

    Raises:
        ValueError: if the environment variable is not a non-negative integer or ``none``, or
            ``max_bytes`` is negative.
    """
    if max_bytes is None:
        return None
    if max_bytes == DEFAULT_MAX_BYTES:
        env = os.environ.get(MAX_BYTES_ENV)
        if env is not None and env.strip():
            text = env.strip().lower()
            if text == "none":
                return None
            try:
                value = int(text)
            except ValueError:
                raise ValueError(
                    f"{MAX_BYTES_ENV} must be a byte count (a non-negative integer) or 'none', "
                    f"got {env!r}") from None
            if value < 0:
                raise ValueError(f"{MAX_BYTES_ENV} must be non-negative, got {env!r}")
            return None if value == 0 else value
    if max_bytes < 0:
        raise ValueError(f"max_bytes must be non-negative or None, got {max_bytes}")
    return int(max_bytes)


def _read_bytes(path: str | os.PathLike, max_bytes: int | None) -> bytes:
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


def _check_finite(path, vertices: np.ndarray, line_of: Callable[[int], int | None]) -> None:
    """Raise MeshFormatError naming the first non-finite vertex (and its line)."""
    finite = np.isfinite(vertices)
    if not finite.all():
        bad = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise MeshFormatError(path, f"vertex {bad} has a non-finite coordinate "
                                    f"{vertices[bad].tolist()}", line_of(bad))


def _check_nonempty(path, n_vertices: int, n_faces: int) -> None:
    if n_vertices == 0:
        raise MeshFormatError(path, "empty mesh: no vertices")
    if n_faces == 0:
        raise MeshFormatError(path, f"empty mesh: {n_vertices} vertices but no faces")


def _check_face_range(path, faces: np.ndarray, n_vertices: int,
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


def _fan(indices: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _suffix(path: str | os.PathLike) -> str:
    return Path(path).suffix.lower()


def read_mesh(path: str | os.PathLike, *, max_bytes: int | None = DEFAULT_MAX_BYTES) -> Mesh:
    """Read a triangle mesh, choosing the reader by suffix (.obj .ply .off .wrl, any case).

    Args:
        path: the mesh file.
        max_bytes: refuse files larger than this many bytes (None: no cap). The default is
            ``DEFAULT_MAX_BYTES`` (512 MiB), replaced by ``$FACEFACTOR_MAX_MESH_BYTES`` if set.

    Returns:
        The mesh, vertices in file order, polygons fan-triangulated.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the suffix is not one of READ_SUFFIXES.
        MeshFormatError: if the file is malformed, empty or over the size cap.
    """
    from . import obj, off, ply, wrl

    readers = {".obj": obj.read_obj, ".ply": ply.read_ply, ".off": off.read_off,
               ".wrl": wrl.read_wrl}
    suffix = _suffix(path)
    if suffix not in readers:
        raise ValueError(f"{path}: unknown mesh suffix {suffix!r}; expected one of "
                         f"{', '.join(READ_SUFFIXES)}")
    return readers[suffix](path, max_bytes=max_bytes)


def _check_write_input(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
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


def write_mesh(path: str | os.PathLike, vertices, faces=None) -> Path:
    """Write a triangle mesh atomically, choosing the writer by suffix (.obj or .ply, any case).

    OBJ is written with ``%.17g`` (float64 round-trips exactly); PLY as binary little-endian with
    double coordinates (exact). Use ``write_ply(..., binary=False)`` for ASCII PLY.

    Args:
        path: the output file; its directory is created if missing.
        vertices: (V, 3) float array, or a Mesh (then ``faces`` is omitted).
        faces: (F, 3) int array of 0-based vertex indices.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: if the suffix is not .obj/.ply, or the arrays are malformed.
    """
    from . import obj, ply

    if isinstance(vertices, Mesh):
        if faces is not None:
            raise TypeError("pass either a Mesh or (vertices, faces), not both")
        vertices, faces = vertices.vertices, vertices.faces
    elif faces is None:
        raise TypeError("write_mesh needs faces (or a Mesh as its second argument)")
    writers = {".obj": obj.write_obj, ".ply": ply.write_ply}
    suffix = _suffix(path)
    if suffix not in writers:
        raise ValueError(f"{path}: cannot write suffix {suffix!r}; expected one of "
                         f"{', '.join(WRITE_SUFFIXES)}")
    return writers[suffix](path, vertices, faces)


# ---------------------------------------------------------------------------------------------
# Vectorised text parsing shared by the text readers.


def _ws_mask(arr: np.ndarray) -> np.ndarray:
    """(N,) bool: bytes that separate tokens (space and all control characters)."""
    return arr <= 32


def _token_start_mask(ws: np.ndarray) -> np.ndarray:
    """(N,) bool: the first byte of each token, given the separator mask ``ws``."""
    start = ~ws
    start[1:] &= ws[:-1]
    return start


def _token_counts(block: bytes, n_lines: int) -> tuple[np.ndarray, np.ndarray]:
    """Tokens per line of ``block`` (lines split by ``\\n``, tokens by whitespace).

    Args:
        block: text of ``n_lines`` lines joined by ``\\n``.
        n_lines: number of lines (``block.count(b"\\n") + 1``, or fewer if it ends with one).

    Returns:
        counts: (n_lines,) int64 tokens on each line.
        token_starts: (T,) int64 byte offset of each token in ``block``.
    """
    arr = np.frombuffer(block, dtype=np.uint8)
    token_starts = np.flatnonzero(_token_start_mask(_ws_mask(arr)))
    newlines = np.flatnonzero(arr == 10)
    line_of = np.searchsorted(newlines, token_starts)
    counts = np.bincount(line_of, minlength=n_lines)[:n_lines]
    return counts.astype(np.int64, copy=False), token_starts


def _fromstring(block: bytes, dtype, n_tokens: int) -> np.ndarray | None:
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


def _bad_token(tokens: list[bytes], dtype) -> int | None:
    """Index of the first token that ``np.fromstring`` does not read as one ``dtype`` number."""
    for i, tok in enumerate(tokens):
        if _fromstring(tok, dtype, 1) is None:
            return i
    return None


def _show(token: bytes, limit: int = 40) -> str:
    """A token for an error message: decoded, quoted, shortened."""
    text = token.decode("utf-8", errors="backslashreplace")
    if len(text) > limit:
        text = text[:limit] + "..."
    return repr(text)
