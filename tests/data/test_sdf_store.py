"""The SDF sample store: layout, reproducibility across workers, atomic writes, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facefactor.cli.main import main
from facefactor.data import SDFConfig, SDFStore, Store, write_sdf_store
from facefactor.geometry.sdf import close_holes, sample_sdf

pytest.importorskip("igl")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("sdf") / "proc"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=2, resolution=24), path)
    return Store.open(path)


CFG = dict(surface=200, near=150, uniform=100, seed=7)


def test_layout_and_values(store, tmp_path):
    out = write_sdf_store(store, tmp_path / "s.sdf", SDFConfig(**CFG), indices=[3, 0, 5])
    d = SDFStore.open(out)
    assert len(d) == 3 and d.indices.tolist() == [3, 0, 5]
    assert d.surface_points.shape == (3, 200, 3) and d.surface_points.dtype == np.float32
    assert d.near_sdf.shape == (3, 150) and d.uniform_points.shape == (3, 100, 3)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["format"] == "facefactor.sdf/1" and meta["counts"] == {"surface": 200, "near": 150,
                                                                        "uniform": 100}
    # every vertex of every mesh lies inside the shared ball
    c, r = np.asarray(meta["ball"]["center"]), meta["ball"]["radius"]
    assert np.linalg.norm(np.asarray(store.vertices) - c, axis=-1).max() < r
    # row 1 is sample 0, drawn with default_rng([seed, 0])
    want = sample_sdf(np.asarray(store.vertices[0], dtype=np.float64), store.faces,
                      surface=200, near=150, uniform=100, center=c, radius=r,
                      seed=np.random.default_rng([7, 0]))
    np.testing.assert_allclose(d.near_sdf[1], want.near_sdf, atol=1e-4)
    np.testing.assert_allclose(d.uniform_points[1], want.uniform_points, atol=1e-4)
    assert not list(tmp_path.glob(".s.sdf.partial-*"))


def test_workers_give_the_same_arrays(store, tmp_path):
    one = SDFStore.open(write_sdf_store(store, tmp_path / "a", SDFConfig(**CFG), indices=range(4)))
    two = SDFStore.open(write_sdf_store(store, tmp_path / "b", SDFConfig(**CFG), indices=range(4),
                                        workers=2))
    for k in ("surface_points", "surface_normals", "near_points", "near_sdf", "uniform_points",
              "uniform_sdf"):
        np.testing.assert_array_equal(getattr(one, k), getattr(two, k))


def test_errors(store, tmp_path):
    write_sdf_store(store, tmp_path / "x", SDFConfig(**CFG), indices=[0])
    with pytest.raises(FileExistsError, match="already exists"):
        write_sdf_store(store, tmp_path / "x", SDFConfig(**CFG), indices=[0])
    with pytest.raises(ValueError, match="--near"):
        write_sdf_store(store, tmp_path / "y", SDFConfig(near=-1))
    with pytest.raises(ValueError, match="out of range"):
        write_sdf_store(store, tmp_path / "y", SDFConfig(**CFG), indices=[10_000])
    assert not (tmp_path / "y").exists()
    with pytest.raises(FileNotFoundError, match="no meta.json"):
        SDFStore.open(tmp_path)


def test_cli(store, tmp_path, capsys):
    out = tmp_path / "c.sdf"
    argv = ["data", "sdf", str(store.path), str(out), "--surface", "100", "--near", "50",
            "--uniform", "20", "--max", "3", "--quiet"]
    assert main(argv) == 0
    assert "3 meshes" in capsys.readouterr().out
    assert SDFStore.open(out).near_points.shape == (3, 50, 3)
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("facefactor: error:") and "already exists" in err and "\n" not in err
    assert main(["data", "sdf", str(tmp_path / "missing"), str(tmp_path / "m.sdf")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("facefactor: error:") and "\n" not in err
    with pytest.raises(SystemExit):
        main(["data", "sdf", str(store.path), str(tmp_path / "n"), "--sign", "parity"])


def test_closed_faces_of_the_store_are_closed(store):
    from facefactor.geometry import boundary_edges

    cv, cf = close_holes(np.asarray(store.vertices[0], dtype=np.float64), store.faces)
    assert boundary_edges(cf).shape[1] == 0
