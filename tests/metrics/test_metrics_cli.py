"""``facefactor metrics PRED GT`` on tiny mesh folders and stores."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facefactor.cli.main import main
from facefactor.data import StoreWriter
from facefactor.io import write_mesh


def _folders(tmp_path, make_grid, offsets, pred_suffix=".obj"):
    v, f = make_grid(4, 3)
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    for k, d in enumerate(offsets):
        write_mesh(gt / "sub" / f"m{k}.obj", v, f)
        write_mesh(pred / "sub" / f"m{k}{pred_suffix}", v + d, f)
    return pred, gt


def test_folders_of_obj(tmp_path, make_grid, capsys):
    pred, gt = _folders(tmp_path, make_grid, [[0.0, 0, 1], [0, 3, 4]], pred_suffix=".ply")
    out = tmp_path / "res" / "m.json"
    assert main(["metrics", str(pred), str(gt), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| E_avd (mm) | all | 3 | 3 | 2 | 2 |" in text
    doc = json.loads(out.read_text())
    assert doc["schema"] == "facefactor.metrics/1" and doc["corresponded"] and doc["kind"] == "folder"
    assert [s["name"] for s in doc["samples"]] == ["sub/m0", "sub/m1"]
    assert [s["E_avd"] for s in doc["samples"]] == pytest.approx([1.0, 5.0])
    assert doc["metrics"]["E_sed"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert "SCD" not in doc["metrics"]


def test_surface_flag_and_region_labels(tmp_path, make_grid, capsys):
    pred, gt = _folders(tmp_path, make_grid, [[0.0, 0, 0.5]])
    lab = np.zeros(12, dtype=np.int64)
    lab[6:] = 1
    np.save(tmp_path / "lab.npy", lab)
    out = tmp_path / "m.json"
    assert main(["metrics", str(pred), str(gt), "--surface", "--samples", "3000", "--tau", "0.4", "0.6",
                 "--region-labels", str(tmp_path / "lab.npy"), "--region-names", "low,high",
                 "--region-samples", "500", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["metrics"]) == {"E_avd", "E_sed", "SCD", "F@0.4mm", "F@0.6mm"}
    assert doc["metrics"]["SCD"]["mean"] == pytest.approx(1.0, abs=0.02)
    assert doc["metrics"]["F@0.4mm"]["mean"] == 0.0 and doc["metrics"]["F@0.6mm"]["mean"] == 1.0
    assert doc["regions"]["high"]["E_avd"]["mean"] == pytest.approx(0.5)
    assert "SCD" in doc["regions"]["low"]
    assert "| E_avd (mm) | high |" in capsys.readouterr().out


def test_different_topologies_use_surface_metrics(tmp_path, make_grid):
    v1, f1 = make_grid(3, 3, 1.0)
    v2, f2 = make_grid(5, 5, 0.5)
    write_mesh(tmp_path / "gt" / "a.obj", v2, f2)
    write_mesh(tmp_path / "pred" / "a.obj", v1, f1)
    out = tmp_path / "m.json"
    assert main(["metrics", str(tmp_path / "pred"), str(tmp_path / "gt"), "--samples", "2000",
                 "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert not doc["corresponded"] and set(doc["metrics"]) == {"SCD", "F@1mm", "F@5mm"}
    assert doc["metrics"]["F@5mm"]["mean"] == 1.0


def test_unmatched_and_mismatched_samples_are_named(tmp_path, make_grid, capsys):
    pred, gt = _folders(tmp_path, make_grid, [[0.0, 0, 1], [0, 0, 1]])
    (pred / "sub" / "m1.obj").unlink()
    assert main(["metrics", str(pred), str(gt)]) == 1
    err = capsys.readouterr().err
    assert "unmatched samples" in err and "sub/m1" in err
    v, f = make_grid(3, 3)
    write_mesh(pred / "sub" / "m1.obj", v, f)
    assert main(["metrics", str(pred), str(gt)]) == 1
    err = capsys.readouterr().err
    assert "vertex counts differ for 1 of 2 samples: sub/m1 (9 vs 12 vertices)" in err


def _store(path, verts, faces, regions=None):
    with StoreWriter(path, name="t", faces=faces, num_vertices=verts.shape[1]) as w:
        for k, v in enumerate(verts):
            w.add(v, identity=f"id{k // 2}", expression=f"e{k % 2}", is_neutral=k % 2 == 0)
        if regions is not None:
            w.set_regions(regions, ["rest", "nose"])
    return path


def test_stores_with_regions(tmp_path, make_grid):
    v, f = make_grid(4, 3)
    lab = (np.arange(12) >= 8).astype(np.int64)
    gt_v = np.stack([v, v + 1, v * 2, v])
    pred_v = gt_v.copy()
    pred_v[1, lab == 1] += [0, 0, 2.0]
    gt = _store(tmp_path / "gt", gt_v, f, lab)
    pred = _store(tmp_path / "pred", pred_v, f)
    out = tmp_path / "m.json"
    assert main(["metrics", str(pred), str(gt), "--regions", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["kind"] == "store" and doc["num_samples"] == 4
    assert [s["regions"]["nose"]["E_avd"] for s in doc["samples"]] == [0.0, 2.0, 0.0, 0.0]
    assert doc["regions"]["rest"]["E_avd"]["mean"] == 0.0
    assert doc["samples"][1]["E_avd"] == pytest.approx(2.0 * 4 / 12, rel=1e-6)


def test_store_errors(tmp_path, make_grid, capsys):
    v, f = make_grid(4, 3)
    gt = _store(tmp_path / "gt", np.stack([v, v]), f)
    pred = _store(tmp_path / "pred", np.stack([v, v, v, v]), f)
    assert main(["metrics", str(pred), str(gt)]) == 1
    assert "has 4 samples but" in capsys.readouterr().err
    assert main(["metrics", str(gt), str(gt), "--regions"]) == 1
    assert "has no region labels" in capsys.readouterr().err
    (tmp_path / "meshes").mkdir()
    write_mesh(tmp_path / "meshes" / "a.obj", v, f)
    assert main(["metrics", str(gt), str(tmp_path / "meshes")]) == 1
    assert "is a dataset store but" in capsys.readouterr().err
    assert main(["metrics", str(tmp_path / "nope"), str(gt)]) == 1
    assert "no such store or folder" in capsys.readouterr().err


def test_regions_need_corresponded_meshes(tmp_path, make_grid, capsys):
    v1, f1 = make_grid(3, 3)
    v2, f2 = make_grid(4, 4)
    write_mesh(tmp_path / "gt" / "a.obj", v2, f2)
    write_mesh(tmp_path / "pred" / "a.obj", v1, f1)
    np.save(tmp_path / "lab.npy", np.zeros(16, dtype=np.int64))
    assert main(["metrics", str(tmp_path / "pred"), str(tmp_path / "gt"), "--region-labels",
                 str(tmp_path / "lab.npy"), "--region-names", "all"]) == 1
    assert "--regions needs corresponded meshes" in capsys.readouterr().err
