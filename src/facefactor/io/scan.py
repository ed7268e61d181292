"""Raw scans: a triangle mesh in any topology or a point cloud, and 3D landmark files.

``read_scan`` dispatches on the suffix:

- ``.obj .off .wrl``: a mesh, through :func:`facefactor.io.read_mesh`;
- ``.ply``: a mesh; a PLY with vertices and no faces is read as a point cloud (by trimesh);
- ``.xyz .txt .pts``: a point cloud, one point per line as whitespace- or comma-separated
  numbers, the first three being x y z (further columns, such as normals or colours, are
  ignored); blank lines and lines starting with ``#`` are skipped;
- ``.npy``: a point cloud, a float array (P, 3) or (P, C >= 3) of which the first three columns
  are used (``allow_pickle`` is off).

``read_landmarks`` reads L points the same way as a ``.xyz``/``.txt`` file, keeping NaN rows
("nan nan nan") as missing landmarks.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .dispatch import read_mesh
from .mesh import MeshFormatError

__all__ = ["Scan", "read_scan", "read_landmarks", "SCAN_SUFFIXES", "POINT_SUFFIXES"]

#: Point-cloud suffixes; meshes use facefactor.io.READ_SUFFIXES.
POINT_SUFFIXES = (".xyz", ".txt", ".pts", ".npy")
SCAN_SUFFIXES = (".obj", ".ply", ".off", ".wrl") + POINT_SUFFIXES


@dataclass(frozen=True, eq=False)
class Scan:
    """A raw scan.

    Attributes:
        points: (P, 3) float64 points, or the mesh's vertices, in the scan's own units.
        faces: (F, 3) int64 triangles, or None for a point cloud.
        path: where it was read from ("" if made in memory).
    """

    points: np.ndarray
    faces: np.ndarray | None = None
    path: str = ""

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None


def _text_points(path: Path, what: str, allow_nan: bool) -> np.ndarray:
    rows = []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.replace(",", " ").split()
            if len(parts) < 3:
                raise MeshFormatError(path, f"expected at least 3 numbers (x y z) per {what}, got "
                                            f"{len(parts)}: {text[:40]!r}", lineno)
            try:
                xyz = [float(p) for p in parts[:3]]
            except ValueError:
                raise MeshFormatError(path, f"expected numbers x y z, got {text[:40]!r}", lineno) from None
            row = np.asarray(xyz)
            if not np.all(np.isfinite(row)) and not (allow_nan and np.all(np.isnan(row))):
                raise MeshFormatError(path, f"non-finite coordinate in {text[:40]!r}", lineno)
            rows.append(row)
    if not rows:
        raise MeshFormatError(path, f"no {what}s in the file")
    return np.stack(rows)


def _npy_points(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise MeshFormatError(path, f"not a numeric .npy array ({err})") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] < 3 or arr.shape[0] == 0:
        raise MeshFormatError(path, f"expected a point array of shape (P, 3) or (P, C>=3), got "
                                    f"{getattr(arr, 'shape', type(arr).__name__)}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise MeshFormatError(path, f"expected a float array, got dtype {arr.dtype}")
    pts = np.asarray(arr[:, :3], dtype=np.float64)
    if not np.all(np.isfinite(pts)):
        bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise MeshFormatError(path, f"point {bad} has a non-finite coordinate {pts[bad].tolist()}")
    return pts


def _ply_points(path: Path) -> np.ndarray:
    import trimesh

    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as err:  # trimesh raises many kinds for malformed files
        raise MeshFormatError(path, f"not a readable PLY point cloud ({err})") from None
    pts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0 or pts.shape[1] != 3:
        raise MeshFormatError(path, "no vertices in the PLY file")
    if not np.all(np.isfinite(pts)):
        raise MeshFormatError(path, "a vertex has a non-finite coordinate")
    return pts


def read_scan(path: str | os.PathLike) -> Scan:
    """Read a scan: a mesh of any topology or a point cloud (see the module docstring).

    Raises:
        FileNotFoundError: no such file.
        MeshFormatError: malformed content, naming the file (and line).
        ValueError: an unknown suffix.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise ValueError(f"{p}: unknown scan format {suffix or '(no suffix)'!r}; expected one of "
                         f"{', '.join(SCAN_SUFFIXES)}")
    if not p.exists():
        raise FileNotFoundError(f"scan file not found: {p}")
    if p.is_dir():
        raise IsADirectoryError(f"expected a scan file, got a directory: {p}")
    if suffix in (".xyz", ".txt", ".pts"):
        return Scan(_text_points(p, "point", allow_nan=False), None, str(p))
    if suffix == ".npy":
        return Scan(_npy_points(p), None, str(p))
    try:
        mesh = read_mesh(p)
    except MeshFormatError as err:
        if suffix == ".ply" and "no faces" in err.reason:
            return Scan(_ply_points(p), None, str(p))
        raise
    return Scan(mesh.vertices, mesh.faces, str(p))


def read_landmarks(path: str | os.PathLike, expected: int | None = None) -> np.ndarray:
    """Read 3D landmarks, one ``x y z`` per line (``nan nan nan`` for a missing one).

    Args:
        path: the text file.
        expected: the number of landmarks required, or None.

    Returns:
        (L, 3) float64, NaN rows for missing landmarks.

    Raises:
        FileNotFoundError, MeshFormatError, ValueError: the count is not ``expected``.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"landmark file not found: {p}")
    if p.suffix.lower() == ".npy":
        arr = np.load(p, allow_pickle=False)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise MeshFormatError(p, f"expected landmarks of shape (L, 3), got {arr.shape}")
        lm = np.asarray(arr, dtype=np.float64)
    else:
        lm = _text_points(p, "landmark", allow_nan=True)
    if expected is not None and lm.shape[0] != expected:
        raise ValueError(f"{p}: expected {expected} landmarks (the store's landmark definition), got "
                         f"{lm.shape[0]}")
    return lm
