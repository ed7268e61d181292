"""Shared fixtures for the mesh I/O tests: small meshes and a file writer."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest


@pytest.fixture
def write_file(tmp_path: Path) -> Callable[[str, bytes | str], Path]:
    """Write ``content`` (str or bytes) to ``tmp_path / name`` and return the path."""

    def write(name: str, content: bytes | str) -> Path:
        path = tmp_path / name
        path.write_bytes(content.encode() if isinstance(content, str) else content)
        return path

    return write


@pytest.fixture
def grid_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A 6x5 grid of vertices (30) in random-looking float64 positions with 40 triangles.

    Returns:
        vertices (30, 3) float64 and faces (40, 3) int64.
    """
    rng = np.random.default_rng(7)
    nx, ny = 6, 5
    x, y = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(nx * ny)], axis=1)
    vertices += rng.normal(scale=0.1, size=vertices.shape)  # not exactly representable in text
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            faces += [(a, a + 1, a + nx + 1), (a, a + nx + 1, a + nx)]
    return vertices, np.array(faces, dtype=np.int64)


@pytest.fixture
def dup_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Two triangles sharing an edge, written with the shared vertices duplicated (6 vertices).

    trimesh's default processing merges the duplicates (to 4 vertices); readers must not.
    """
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                         [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.int64)
    return vertices, faces
