"""Face arguments (mesh files, STORE#index), topology checks, face sets of stores and folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from facefactor.apps.inputs import (
    TopologyMismatchError,
    face_set,
    folder_identity,
    load_face,
    load_faces,
    parse_face_spec,
)
from facefactor.data import Store
from facefactor.io import write_mesh


def test_mesh_file_and_store_sample(tmp_path: Path, toy, toy_store: Path, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    store = Store.open(toy_store)
    write_mesh(tmp_path / "a.obj", store.vertices[4], grid_faces())
    got = load_face(tmp_path / "a.obj", toy)
    np.testing.assert_array_equal(got, np.asarray(store.vertices[4], dtype=np.float64))
    np.testing.assert_array_equal(load_face(f"{toy_store}#4", toy), got)
    np.testing.assert_array_equal(load_face(f"{toy_store}#-1", toy), store.vertices[len(store) - 1])
    both = load_faces([f"{toy_store}#0", tmp_path / "a.obj"], toy)
    assert both.shape == (2, V, 3) and both.dtype == np.float64


def test_a_file_whose_name_has_a_hash_is_a_file(tmp_path: Path, toy, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    path = tmp_path / "face#2.obj"
    verts = np.random.default_rng(0).normal(size=(V, 3))
    write_mesh(path, verts, grid_faces())
    assert parse_face_spec(path) == (path, None)
    np.testing.assert_allclose(load_face(path, toy), verts)


def test_vertex_count_mismatch_names_both_counts(tmp_path: Path, toy, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    faces = grid_faces(6, 4)  # 24 vertices, the model has 20
    write_mesh(tmp_path / "big.ply", np.zeros((24, 3)) + np.arange(24)[:, None], faces)
    with pytest.raises(TopologyMismatchError, match=r"big\.ply: 24 vertices, but model '_toy_linear' has 20 vertices"):
        load_face(tmp_path / "big.ply", toy)


def test_same_vertex_count_other_faces_is_a_mismatch(tmp_path: Path, toy, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    faces = grid_faces()[:, [0, 2, 1]]  # same vertices, flipped triangles
    write_mesh(tmp_path / "flip.obj", np.random.default_rng(1).normal(size=(V, 3)), faces)
    with pytest.raises(TopologyMismatchError, match=r"flip\.obj: 20 vertices as model '_toy_linear', but different faces"):
        load_face(tmp_path / "flip.obj", toy)
    write_mesh(tmp_path / "fewer.obj", np.random.default_rng(1).normal(size=(V, 3)), grid_faces()[:-2])
    with pytest.raises(TopologyMismatchError, match=r"22 faces where the model has 24"):
        load_face(tmp_path / "fewer.obj", toy)


def test_store_of_another_topology(tmp_path: Path, toy, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    from facefactor.data import StoreWriter

    with StoreWriter(tmp_path / "other", name="o", faces=grid_faces(6, 4), num_vertices=24) as w:
        w.add(np.zeros((24, 3)), identity="a", expression="n", is_neutral=True)
    with pytest.raises(TopologyMismatchError, match=r"other#0: 24 vertices, but model '_toy_linear' has 20"):
        load_face(f"{tmp_path / 'other'}#0", toy)
    with pytest.raises(TopologyMismatchError, match="24 vertices"):
        face_set(tmp_path / "other", toy)


def test_bad_face_arguments(tmp_path: Path, toy, toy_store: Path, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    with pytest.raises(FileNotFoundError, match="no such mesh file"):
        load_face(tmp_path / "missing.obj", toy)
    with pytest.raises(FileNotFoundError, match="no dataset store at"):
        load_face(f"{tmp_path / 'nostore'}#1", toy)
    with pytest.raises(ValueError, match="integer index"):
        load_face(f"{toy_store}#first", toy)
    with pytest.raises(ValueError, match="sample index 12 is out of range for the 12 samples"):
        load_face(f"{toy_store}#12", toy)
    with pytest.raises(ValueError, match="is a directory"):
        load_face(tmp_path, toy)
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not a dataset store"):
        load_face(f"{tmp_path / 'plain'}#0", toy)
    (tmp_path / "bad.obj").write_text("v 1 2\n")
    with pytest.raises(ValueError, match=r"bad\.obj"):
        load_face(tmp_path / "bad.obj", toy)


def test_folder_identity_rules(kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    assert folder_identity(Path("id03/smile.obj")) == "id03"
    assert folder_identity(Path("id03/session1/smile.obj")) == "id03"
    assert folder_identity(Path("id03_smile_2.obj")) == "id03"
    assert folder_identity(Path("id03.obj")) == "id03"


def test_face_set_of_a_folder_with_labels(tmp_path: Path, toy, kit) -> None:
    V, grid_faces = kit.V, kit.grid_faces
    faces = grid_faces()
    verts = np.random.default_rng(2).normal(size=(V, 3))
    for rel in ("b/x.obj", "a/y.ply", "c_1.obj", "z.obj"):
        write_mesh(tmp_path / "set" / rel, verts, faces)
    (tmp_path / "set" / "notes.txt").write_text("not a mesh")
    (tmp_path / "set" / "labels.csv").write_text("path,identity\nz.obj,special\n")
    fs = face_set(tmp_path / "set", toy)
    assert list(fs.names) == ["a/y.ply", "b/x.obj", "c_1.obj", "z.obj"]
    assert list(fs.identity) == ["a", "b", "c", "special"]
    assert fs.encode(toy).identity.shape == (4, 3)
    (tmp_path / "set" / "labels.csv").write_text("path,identity\nnone.obj,x\n")
    with pytest.raises(ValueError, match="lists 'none.obj', which is not a mesh file"):
        face_set(tmp_path / "set", toy)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no mesh files"):
        face_set(tmp_path / "empty", toy)
