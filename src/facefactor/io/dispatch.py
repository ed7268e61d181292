"""Reading and writing a mesh file, the format chosen by the file suffix (case-insensitive)."""

from __future__ import annotations

import os
from pathlib import Path

from . import obj, off, ply, wrl
from .mesh import DEFAULT_MAX_BYTES, Mesh

__all__ = ["READ_SUFFIXES", "WRITE_SUFFIXES", "read_mesh", "write_mesh"]

#: Suffixes ``read_mesh`` understands (compared case-insensitively).
READ_SUFFIXES = (".obj", ".ply", ".off", ".wrl")

#: Suffixes ``write_mesh`` understands (compared case-insensitively).
WRITE_SUFFIXES = (".obj", ".ply")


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
    readers = {".obj": obj.read_obj, ".ply": ply.read_ply, ".off": off.read_off,
               ".wrl": wrl.read_wrl}
    suffix = _suffix(path)
    if suffix not in readers:
        raise ValueError(f"{path}: unknown mesh suffix {suffix!r}; expected one of "
                         f"{', '.join(READ_SUFFIXES)}")
    return readers[suffix](path, max_bytes=max_bytes)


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
