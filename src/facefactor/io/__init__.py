"""Mesh files: read OBJ, PLY, OFF and VRML 2.0 (.wrl); write OBJ and PLY.

``read_mesh`` / ``write_mesh`` dispatch on the file suffix (case-insensitive). Every reader keeps
the vertices in file order (never merged, deduplicated or reordered) and fan-triangulates
polygons as ``(p0, pi, pi+1)`` for ``i = 1..k-2``. Malformed input raises ``MeshFormatError``
(a ``ValueError``) whose message starts with ``path:line:`` where a line applies.
"""

from .dispatch import READ_SUFFIXES, WRITE_SUFFIXES, read_mesh, write_mesh
from .mesh import DEFAULT_MAX_BYTES, MAX_BYTES_ENV, Mesh, MeshFormatError, resolve_max_bytes
from .obj import OBJ_FLOAT_FORMAT, read_obj, write_obj
from .off import read_off
from .ply import read_ply, write_ply
from .wrl import read_wrl

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_BYTES_ENV",
    "OBJ_FLOAT_FORMAT",
    "READ_SUFFIXES",
    "WRITE_SUFFIXES",
    "Mesh",
    "MeshFormatError",
    "read_mesh",
    "read_obj",
    "read_off",
    "read_ply",
    "read_wrl",
    "resolve_max_bytes",
    "write_mesh",
    "write_obj",
    "write_ply",
]
