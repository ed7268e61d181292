"""The triangle mesh type, the mesh-file error and the file-size cap every reader applies.

``read_mesh`` / ``write_mesh`` (dispatch on the suffix) live in ``dispatch.py``. Every reader returns vertices in file order: nothing is merged, deduplicated or reordered, since
dense correspondence between registered meshes depends on the order. Polygons are split into
triangles by one fixed fan rule: a polygon ``(p0, p1, ..., pk-1)`` becomes the triangles
``(p0, p1, p2), (p0, p2, p3), ..., (p0, pk-2, pk-1)``, i.e. ``(0, i, i+1)`` for ``i = 1..k-2``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_BYTES_ENV",
    "Mesh",
    "MeshFormatError",
    "resolve_max_bytes",
]

#: Default cap on the size of a mesh file a reader accepts (512 MiB).
DEFAULT_MAX_BYTES: int = 512 * 1024 * 1024

#: Environment variable that replaces ``DEFAULT_MAX_BYTES`` when set (a byte count; ``0`` or
#: ``none`` means no cap).
MAX_BYTES_ENV = "FACEFACTOR_MAX_MESH_BYTES"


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
