"""Shared geometry fixtures: the narrow ICT face (skipped if the data is missing) and small meshes."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

_REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class ICTFace:
    """The narrow ICT face area: vertices 0..6705 and the first 13120 triangles (millimetres).

    Attributes:
        neutral: (V, 3) float64 generic neutral face, V = 6706.
        faces: (F, 3) int64, F = 13120.
        expression_modes: (53, V, 3) float64 offsets from ``neutral`` (weights in [0, 1]).
        expression_names: (53,) str.
        identity_modes: (100, V, 3) float64 offsets, scaled by their standard deviation.
    """

    neutral: np.ndarray
    faces: np.ndarray
    expression_modes: np.ndarray
    expression_names: np.ndarray
    identity_modes: np.ndarray

    def expressions(self, weight: float = 1.0) -> np.ndarray:
        """(53, V, 3) float64: the neutral plus each expression shape at ``weight``."""
        return self.neutral[None] + weight * self.expression_modes


def ict_path() -> Path:
    """Where the ICT face data is: ``$FACEFACTOR_ICT``, else ``<repo>/../shared/data/ict-face/``."""
    env = os.environ.get("FACEFACTOR_ICT")
    if env:
        return Path(env)
    return _REPO.parent / "shared" / "data" / "ict-face" / "ict_face.npz"


@pytest.fixture(scope="session")
def ict() -> ICTFace:
    """The narrow ICT face (skips the test when the data file is missing)."""
    path = ict_path()
    if not path.is_file():
        pytest.skip(f"ICT face data not found at {path} (set FACEFACTOR_ICT)")
    with np.load(path, allow_pickle=False) as d:
        nv = int(d["narrow_vertex_count"])
        nf = int(d["narrow_face_count"])
        return ICTFace(
            neutral=d["neutral"][:nv].astype(np.float64),
            faces=d["faces"][:nf].astype(np.int64),
            expression_modes=d["expression_modes"][:, :nv].astype(np.float64),
            expression_names=np.asarray(d["expression_names"]),
            identity_modes=d["identity_modes"][:, :nv].astype(np.float64),
        )


def make_grid(nx: int = 6, ny: int = 5, spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat ``nx`` x ``ny`` vertex grid in the z = 0 plane, each cell split into two triangles.

    Returns:
        ``(verts (nx*ny, 3) float64, faces (2*(nx-1)*(ny-1), 3) int64)``, counter-clockwise seen
        from +z; vertex ``i + nx * j`` sits at ``(i, j, 0) * spacing``.
    """
    xs, ys = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=1) * spacing
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = i + nx * j, i + 1 + nx * j, i + 1 + nx * (j + 1), i + nx * (j + 1)
            if (i + j) % 2 == 0:
                faces += [(a, b, c), (a, c, d)]
            else:
                faces += [(a, b, d), (b, c, d)]
    return verts, np.asarray(faces, dtype=np.int64)


def make_sphere(subdivisions: int = 2, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed icosphere (162 vertices at 2 subdivisions), outward-oriented."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@pytest.fixture
def grid_mesh() -> tuple[np.ndarray, np.ndarray]:
    """``(verts, faces)``: a flat 6 x 5 grid (30 vertices, 40 triangles) in z = 0, spacing 1."""
    return make_grid()


@pytest.fixture
def sphere_mesh() -> tuple[np.ndarray, np.ndarray]:
    """``(verts, faces)``: a unit icosphere with 162 vertices and 320 triangles."""
    return make_sphere()
