"""Tests for facefactor.io.mesh: the Mesh type, dispatch, the size cap, atomic writes, fans."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from facefactor.io import (
    DEFAULT_MAX_BYTES,
    MAX_BYTES_ENV,
    Mesh,
    MeshFormatError,
    read_mesh,
    resolve_max_bytes,
    write_mesh,
)
from facefactor.io._common import fan_triangulate

TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
TRI_OFF = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
TRI_PLY = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
           "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
           "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
TRI_WRL = ("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0, "
           "1 0 0, 0 1 0 ] } coordIndex [ 0, 1, 2, -1 ] } }\n")


def test_mesh_coerces_dtypes_and_validates():
    mesh = Mesh(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32))
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert (mesh.n_vertices, mesh.n_faces) == (3, 1)
    assert repr(mesh) == "Mesh(V=3, F=1)"
    with pytest.raises(ValueError, match=r"expected vertices of shape \(V, 3\), got \(3, 2\)"):
        Mesh(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match=r"expected faces of shape \(F, 3\), got \(1, 4\)"):
        Mesh(np.zeros((4, 3)), np.array([[0, 1, 2, 3]]))
    with pytest.raises(TypeError, match="expected integer faces, got dtype float64"):
        Mesh(np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]]))
    with pytest.raises(ValueError, match=r"vertex 1 is not finite"):
        Mesh(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match=r"face 0 = \[0, 1, 3\] has an index outside \[0, 3\)"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match=r"outside \[0, 3\)"):
        Mesh(np.zeros((3, 3)), np.array([[0, -1, 2]]))


def test_mesh_is_frozen():
    mesh = Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(AttributeError):
        mesh.vertices = np.ones((3, 3))


@pytest.mark.parametrize("name,content", [("a.obj", TRI_OBJ), ("b.OFF", TRI_OFF),
                                          ("c.Ply", TRI_PLY), ("d.WRL", TRI_WRL)])
def test_read_mesh_dispatches_on_suffix_case_insensitively(write_file, name, content):
    mesh = read_mesh(write_file(name, content))
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2]])


def test_read_mesh_unknown_suffix(write_file):
    path = write_file("a.stl", TRI_OBJ)
    with pytest.raises(ValueError, match=r"a\.stl: unknown mesh suffix '\.stl'; expected one of "
                                         r"\.obj, \.ply, \.off, \.wrl"):
        read_mesh(path)


@pytest.mark.parametrize("name", ["missing.obj", "missing.ply", "missing.off", "missing.wrl"])
def test_missing_file(tmp_path, name):
    with pytest.raises(FileNotFoundError, match=f"mesh file not found: .*{name}"):
        read_mesh(tmp_path / name)


def test_directory_is_not_a_mesh(tmp_path):
    (tmp_path / "d.obj").mkdir()
    with pytest.raises(IsADirectoryError, match="expected a mesh file, got a directory"):
        read_mesh(tmp_path / "d.obj")


def test_size_cap(write_file, monkeypatch):
    monkeypatch.delenv(MAX_BYTES_ENV, raising=False)
    path = write_file("a.obj", TRI_OBJ)
    size = len(TRI_OBJ)
    assert read_mesh(path, max_bytes=size).n_vertices == 3  # exactly at the cap is fine
    with pytest.raises(MeshFormatError, match=rf"^{path}: file is {size} bytes, over the cap of "
                                              rf"{size - 1} bytes"):
        read_mesh(path, max_bytes=size - 1)
    assert read_mesh(path, max_bytes=None).n_vertices == 3
    # the environment replaces the default cap, not an explicit one
    monkeypatch.setenv(MAX_BYTES_ENV, "10")
    with pytest.raises(MeshFormatError, match=f"over the cap of 10 bytes .*{MAX_BYTES_ENV}"):
        read_mesh(path)
    assert read_mesh(path, max_bytes=1000).n_vertices == 3
    monkeypatch.setenv(MAX_BYTES_ENV, "none")
    assert resolve_max_bytes() is None
    monkeypatch.setenv(MAX_BYTES_ENV, "0")
    assert resolve_max_bytes() is None
    monkeypatch.setenv(MAX_BYTES_ENV, "lots")
    with pytest.raises(ValueError, match=f"{MAX_BYTES_ENV} must be a byte count"):
        read_mesh(path)
    monkeypatch.delenv(MAX_BYTES_ENV)
    assert resolve_max_bytes() == DEFAULT_MAX_BYTES == 512 * 1024 * 1024
    with pytest.raises(ValueError, match="max_bytes must be non-negative"):
        resolve_max_bytes(-1)


@pytest.mark.parametrize("reader", ["read_obj", "read_ply", "read_off", "read_wrl"])
def test_every_reader_applies_the_cap(write_file, reader):
    import facefactor.io as fio

    content = {"read_obj": TRI_OBJ, "read_ply": TRI_PLY, "read_off": TRI_OFF,
               "read_wrl": TRI_WRL}[reader]
    path = write_file("m." + reader[5:], content)
    with pytest.raises(MeshFormatError, match="over the cap of 8 bytes"):
        getattr(fio, reader)(path, max_bytes=8)


def test_mesh_format_error_message_and_pickle():
    err = MeshFormatError("a/b.obj", "bad thing", 12)
    assert str(err) == "a/b.obj:12: bad thing" and isinstance(err, ValueError)
    assert (err.path, err.line, err.reason) == ("a/b.obj", 12, "bad thing")
    assert str(MeshFormatError(Path("x.ply"), "no faces")) == "x.ply: no faces"
    again = pickle.loads(pickle.dumps(err))
    assert str(again) == str(err) and again.line == 12


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".OBJ"])
def test_write_mesh_round_trip(tmp_path, grid_mesh, suffix):
    vertices, faces = grid_mesh
    path = write_mesh(tmp_path / "sub" / f"m{suffix}", vertices, faces)
    mesh = read_mesh(path)
    np.testing.assert_array_equal(mesh.vertices, vertices)  # exact, in order
    np.testing.assert_array_equal(mesh.faces, faces)
    again = write_mesh(tmp_path / f"n{suffix}", mesh)  # a Mesh works too
    np.testing.assert_array_equal(read_mesh(again).vertices, vertices)


def test_write_mesh_bad_input(tmp_path, grid_mesh):
    vertices, faces = grid_mesh
    with pytest.raises(ValueError, match=r"cannot write suffix '\.off'"):
        write_mesh(tmp_path / "m.off", vertices, faces)
    with pytest.raises(ValueError, match="has an index outside"):
        write_mesh(tmp_path / "m.obj", vertices, faces + 1)
    with pytest.raises(ValueError, match="refusing to write an empty mesh"):
        write_mesh(tmp_path / "m.ply", vertices, np.zeros((0, 3), np.int64))
    with pytest.raises(TypeError, match="needs faces"):
        write_mesh(tmp_path / "m.ply", vertices)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_write_is_atomic(tmp_path, grid_mesh, monkeypatch, suffix):
    vertices, faces = grid_mesh
    path = write_mesh(tmp_path / f"m{suffix}", vertices, faces)
    before = path.read_bytes()

    def broken(self, data):  # write half, then fail
        Path.write_text(self, "partial")
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_bytes", broken)
    with pytest.raises(OSError, match="disk full"):
        write_mesh(path, vertices[::-1].copy(), faces)
    monkeypatch.undo()
    assert path.read_bytes() == before  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left


def _naive_fan(polygons):
    return [(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)]


def test_fan_matches_naive_loop():
    rng = np.random.default_rng(0)
    polygons = [list(rng.integers(0, 100, size=k)) for k in rng.integers(3, 9, size=50)]
    flat = np.concatenate(polygons).astype(np.int64)
    counts = np.array([len(p) for p in polygons])
    faces, polygon = fan_triangulate(flat, counts)
    np.testing.assert_array_equal(faces, _naive_fan(polygons))
    np.testing.assert_array_equal(
        polygon, [k for k, p in enumerate(polygons) for _ in range(len(p) - 2)])
    tri, which = fan_triangulate(np.arange(6), np.array([3, 3]))
    np.testing.assert_array_equal(tri, [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(which, [0, 1])
