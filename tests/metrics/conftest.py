"""Small meshes with known geometry for the metric tests."""

from __future__ import annotations

import numpy as np
import pytest


def grid(nx: int = 6, ny: int = 5, spacing: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat nx x ny vertex grid in z = 0, each cell split into two triangles."""
    xs, ys = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=1) * spacing
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = i + nx * j, i + 1 + nx * j, i + 1 + nx * (j + 1), i + nx * (j + 1)
            faces += [(a, b, c), (a, c, d)]
    return verts, np.asarray(faces, dtype=np.int64)


def sphere(subdivisions: int = 2, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@pytest.fixture
def grid_mesh() -> tuple[np.ndarray, np.ndarray]:
    return grid()


@pytest.fixture
def sphere_mesh() -> tuple[np.ndarray, np.ndarray]:
    return sphere()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def make_grid():
    """The :func:`grid` factory."""
    return grid


@pytest.fixture
def make_sphere():
    """The :func:`sphere` factory."""
    return sphere
