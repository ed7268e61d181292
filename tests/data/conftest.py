"""Tiny real-format fixtures of every dataset layout, written with the test's own mesh writers.

Every fixture mesh is a curved 15 x 15 grid (225 vertices, 392 triangles) with a per-identity
shape and a per-expression deformation, so the expected vertex values of each file are known
exactly (``expected`` below); the writers print float64 with ``repr`` (exact round trip).
"""

from __future__ import annotations

from pathlib import Path


import numpy as np
import pytest

GRID = 15


def grid_faces(n: int = GRID) -> np.ndarray:
    """(2 (n-1)^2, 3) int64 triangles of an n x n vertex grid."""
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    return np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)]).astype(np.int64)


def grid_vertices(identity: int, expression: int, n: int = GRID) -> np.ndarray:
    """(n*n, 3) float64: a curved patch ~100 mm wide, shaped by identity, deformed by expression."""
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    u, v = u.ravel(), v.ravel()
    z = 20.0 * np.exp(-(u ** 2 + v ** 2)) * (1 + 0.1 * identity) + 3.0 * expression * np.sin(2 * u) * (v > 0)
    return np.stack([50.0 * u * (1 + 0.02 * identity), 60.0 * v + 0.5 * expression * u, z], 1)


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# test fixture"] + [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply_binary(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Binary little-endian PLY as CoMA ships it: float32 xyz, uchar-counted int32 face lists."""
    path.parent.mkdir(parents=True, exist_ok=True)
    header = ("ply\nformat binary_little_endian 1.0\ncomment test fixture\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    face_rec = np.zeros(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["idx"] = faces
    path.write_bytes(header + vertices.astype("<f4").tobytes() + face_rec.tobytes())
    return path


def write_wrl(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """VRML 2.0 IndexedFaceSet text, as BU-3DFE's registered meshes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    points = ",\n".join(f"{x!r} {y!r} {z!r}" for x, y, z in vertices.tolist())
    index = ",\n".join(f"{a}, {b}, {c}, -1" for a, b, c in faces.tolist())
    path.write_text("#VRML V2.0 utf8\n\nTransform {\n  children [\n    Shape {\n      geometry IndexedFaceSet {\n"
                    f"        coord Coordinate {{\n          point [\n{points}\n          ]\n        }}\n"
                    f"        coordIndex [\n{index}\n        ]\n      }}\n    }}\n  ]\n}}\n")
    return path


def float32(values: np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).astype(np.float32)


@pytest.fixture
def coma_dir(tmp_path: Path) -> Path:
    """CoMA: 2 identities x 2 expressions x 23 frames numbered 1..23 without zero padding
    (so that lexical order would put 10 before 2)."""
    root = tmp_path / "coma"
    f = grid_faces()
    for i, ident in enumerate(["FaceTalk_170725_00137_TA", "FaceTalk_170728_03272_TA"]):
        for e, expr in enumerate(["bareteeth", "cheeks_in"]):
            for frame in range(1, 24):
                verts = grid_vertices(i, e) + 0.01 * frame
                write_ply_binary(root / ident / expr / f"{expr}.{frame}.ply", verts, f)
    return root


def coma_expected(identity: int, expression: int, frame: int) -> np.ndarray:
    return float32((grid_vertices(identity, expression) + 0.01 * frame).astype(np.float32))


@pytest.fixture
def facewarehouse_dir(tmp_path: Path) -> Path:
    """FaceWarehouse: Tester_1, Tester_2, Tester_10, shapes 0, 1, 2, 10 each."""
    root = tmp_path / "fw"
    f = grid_faces()
    for k in (1, 2, 10):
        for j in (0, 1, 2, 10):
            write_obj(root / f"Tester_{k}" / "Blendshape" / f"shape_{j}.obj", grid_vertices(k, j), f)
        (root / f"Tester_{k}" / "TrainingPose").mkdir()
    (root / "README.txt").write_text("not a mesh\n")
    return root


@pytest.fixture
def facescape_dir(tmp_path: Path) -> Path:
    """FaceScape: subjects 1, 2, 10 with 1_neutral, 2_smile, 10_mouth_stretch (+ a .mtl to ignore)."""
    root = tmp_path / "facescape"
    f = grid_faces()
    for s in (1, 2, 10):
        for j, expr in ((1, "neutral"), (2, "smile"), (10, "mouth_stretch")):
            write_obj(root / str(s) / "models_reg" / f"{j}_{expr}.obj", grid_vertices(s, j), f)
        (root / str(s) / "models_reg" / "1_neutral.mtl").write_text("newmtl x\n")
    return root


BU3DFE_FILES = [("F0001", "NE", 0), ("F0001", "HA", 1), ("F0001", "HA", 4), ("F0001", "SU", 2),
                ("M0002", "NE", 0), ("M0002", "AN", 3), ("M0002", "HA", 1)]


@pytest.fixture
def bu3dfe_dir(tmp_path: Path) -> Path:
    """BU-3DFE: F0001 and M0002 in subject folders, a few expressions, and one RAW scan to ignore."""
    root = tmp_path / "bu3dfe"
    f = grid_faces()
    for subject, code, level in BU3DFE_FILES:
        s = int(subject[1:])
        e = ("NE", "AN", "DI", "FE", "HA", "SA", "SU").index(code) * 10 + level
        write_wrl(root / subject / f"{subject}_{code}{level:02d}WH_F3D.wrl", grid_vertices(s, e), f)
    write_wrl(root / "F0001" / "F0001_NE00WH_RAW.wrl", grid_vertices(0, 0)[:50], f[:10])
    return root


@pytest.fixture
def manifest_csv(tmp_path: Path) -> Path:
    """A manifest in tmp/man/manifest.csv listing meshes in sub-folders (OBJ and PLY mixed)."""
    root = tmp_path / "man"
    f = grid_faces()
    rows = ["path,identity,expression,intensity"]
    for i, ident in enumerate(["alice", "bob"]):
        for e, expr in enumerate(["neutral", "smile", "frown"]):
            rel = f"meshes/{ident}/{expr}.obj" if e != 2 else f"meshes/{ident}/{expr}.ply"
            writer = write_obj if rel.endswith(".obj") else write_ply_binary
            writer(root / rel, grid_vertices(i, e), f)
            rows.append(f"{rel},{ident},{expr},{0.0 if e == 0 else 0.5 * e}")
    (root / "manifest.csv").write_text("\n".join(rows) + "\n")
    return root / "manifest.csv"


class _Kit:
    """The helpers above, handed to tests by the ``kit`` fixture (no cross-conftest imports)."""

    GRID = GRID
    BU3DFE_FILES = BU3DFE_FILES
    grid_faces = staticmethod(grid_faces)
    grid_vertices = staticmethod(grid_vertices)
    write_obj = staticmethod(write_obj)
    write_ply_binary = staticmethod(write_ply_binary)
    write_wrl = staticmethod(write_wrl)
    coma_expected = staticmethod(coma_expected)
    float32 = staticmethod(float32)


@pytest.fixture
def kit() -> type[_Kit]:
    return _Kit
