"""``facefactor data import / info / export`` through the CLI dispatcher."""

from __future__ import annotations

import json

import numpy as np
import pytest

from facefactor.cli import data as cli_data
from facefactor.cli.main import main
from facefactor.data import Store

pytest.importorskip("facefactor.io")


def _same_store(a: Store, b: Store) -> None:
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    for field in ("identity", "expression", "intensity", "is_neutral"):
        np.testing.assert_array_equal(getattr(a.samples, field), getattr(b.samples, field))


def test_import_info_json(facewarehouse_dir, tmp_path, capsys, kit):
    out = tmp_path / "store"
    assert main(["data", "import", "facewarehouse", str(facewarehouse_dir), str(out), "--units", "cm"]) == 0
    assert "imported 12 meshes (V=225, F=392, 3 identities, 4 expressions)" in capsys.readouterr().out
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["num_samples"] == 12 and info["num_identities"] == 3 and info["num_expressions"] == 4
    assert info["num_vertices"] == 225 and info["num_faces"] == 392 and info["num_neutral"] == 3
    assert info["identities"] == ["Tester_1", "Tester_2", "Tester_10"]
    assert info["expression_counts"] == {"shape_0": 3, "shape_1": 3, "shape_2": 3, "shape_10": 3}
    s = Store.open(out)
    verts = np.asarray(s.vertices, dtype=np.float64)
    np.testing.assert_array_equal(info["bounding_box_mm"]["min"], verts.min(axis=(0, 1)))
    np.testing.assert_array_equal(info["bounding_box_mm"]["max"], verts.max(axis=(0, 1)))
    assert info["bounding_box_mm"]["size"][0] == pytest.approx(1200.0)  # Tester_10: 120 mm wide, given in cm
    assert info["splits"] == {} and info["labels"] == {} and info["units"] == "mm"
    assert info["provenance"]["importer"] == "facewarehouse"
    assert main(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "samples      12 (3 neutral)" in text and "bbox (mm)" in text and "Tester_10" in text


def test_coma_import_info_splits_and_export_round_trip(coma_dir, tmp_path, capsys):
    out = tmp_path / "store"
    assert main(["data", "import", "coma", str(coma_dir), str(out), "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["splits"]["coma_interpolation"] == {"train": 52, "test": 40}
    assert info["splits"]["coma_extrapolation_bareteeth"] == {"train": 46, "test": 46}
    assert main(["data", "export", str(out), str(tmp_path / "exp"), "--format", "ply", "--layout", "coma"]) == 0
    assert (tmp_path / "exp" / "FaceTalk_170725_00137_TA" / "bareteeth" / "bareteeth.000023.ply").exists()
    assert main(["data", "import", "coma", str(tmp_path / "exp"), str(tmp_path / "again"), "--quiet"]) == 0
    a, b = Store.open(out), Store.open(tmp_path / "again")
    _same_store(a, b)
    np.testing.assert_array_equal(a.split("coma_interpolation").test, b.split("coma_interpolation").test)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_export_facewarehouse_round_trip(facewarehouse_dir, tmp_path, fmt, capsys):
    out = tmp_path / "store"
    assert main(["data", "import", "facewarehouse", str(facewarehouse_dir), str(out), "--align", "--quiet"]) == 0
    exp = tmp_path / "exp"
    assert main(["data", "export", str(out), str(exp), "--format", fmt, "--layout", "facewarehouse"]) == 0
    assert "exported 12 meshes" in capsys.readouterr().out
    assert (exp / "Tester_10" / "Blendshape" / f"shape_10.{fmt}").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".exp")]  # no temporary left
    if fmt == "ply":  # the exported files keep the store's values exactly: re-import and compare
        assert main(["data", "import", "facewarehouse", str(exp), str(tmp_path / "again"), "--quiet"]) == 0
    else:  # via the manifest every export writes
        assert main(["data", "import", "manifest", str(exp / "manifest.csv"), str(tmp_path / "again"),
                     "--quiet"]) == 0
    _same_store(Store.open(out), Store.open(tmp_path / "again"))


def test_export_flat_indices_and_split(manifest_csv, tmp_path, capsys):
    out = tmp_path / "store"
    assert main(["data", "import", "manifest", str(manifest_csv), str(out), "--quiet"]) == 0
    assert main(["data", "export", str(out), str(tmp_path / "flat"), "--indices", "1", "3-4"]) == 0
    files = sorted(p.name for p in (tmp_path / "flat").iterdir())
    assert files == [".facefactor.json", "000001.obj", "000003.obj", "000004.obj", "manifest.csv"]
    owner = json.loads((tmp_path / "flat" / ".facefactor.json").read_text())
    assert owner["kind"] == "export" and owner["entries"] == files[1:]
    assert main(["data", "import", "manifest", str(tmp_path / "flat"), str(tmp_path / "sub"), "--quiet"]) == 0
    store, sub = Store.open(out), Store.open(tmp_path / "sub")
    np.testing.assert_array_equal(sub.vertices, store.vertices[[1, 3, 4]])
    np.testing.assert_array_equal(sub.samples.intensity, store.samples.intensity[[1, 3, 4]])
    np.testing.assert_array_equal(sub.samples.is_neutral, store.samples.is_neutral[[1, 3, 4]])
    capsys.readouterr()
    assert main(["data", "export", str(out), str(tmp_path / "flat"), "--indices", "0"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["data", "export", str(out), str(tmp_path / "flat"), "--indices", "9"]) == 1
    assert "sample index 9 is out of range for 6 samples" in capsys.readouterr().err
    assert main(["data", "export", str(out), str(tmp_path / "x"), "--split", "nope:test"]) == 1
    assert "has no split 'nope'" in capsys.readouterr().err


def test_cli_errors_are_one_line(facewarehouse_dir, tmp_path, capsys, kit):
    out = tmp_path / "store"
    assert main(["data", "import", "facewarehouse", str(facewarehouse_dir), str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["data", "import", "facewarehouse", str(facewarehouse_dir), str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("facefactor: error: ") and "already exists" in err and err.count("\n") == 1
    f = kit.grid_faces()
    kit.write_obj(facewarehouse_dir / "Tester_2" / "Blendshape" / "shape_1.obj", kit.grid_vertices(0, 0)[:200],
                  f[f.max(1) < 200])
    assert main(["data", "import", "facewarehouse", str(facewarehouse_dir), str(tmp_path / "s2"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "1 of 12 meshes differ in topology" in err and "Tester_2/Blendshape/shape_1.obj (V=200" in err
    assert err.count("\n") == 1 and not (tmp_path / "s2").exists()
    assert main(["data", "import", "facewarehouse", str(facewarehouse_dir), str(tmp_path / "s2"), "--quiet",
                 "--skip-mismatched"]) == 0
    captured = capsys.readouterr()
    assert "skipped 1 of 12 meshes" in captured.err and "imported 11 meshes" in captured.out
    assert main(["data", "info", str(tmp_path / "missing")]) == 1
    assert "no dataset store at" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["data", "import", "nosuchlayout", "a", "b"])
    assert exit_info.value.code == 2
    assert main(["data"]) == 2


def test_parse_indices_and_extension_hook():
    assert cli_data.parse_indices(["0,2", "5-7"]) == [0, 2, 5, 6, 7]
    with pytest.raises(ValueError, match="'x' is not an index"):
        cli_data.parse_indices(["x"])
    with pytest.raises(ValueError, match="range '7-5' is empty"):
        cli_data.parse_indices(["7-5"])
    seen = []

    def configure(p):
        p.add_argument("value")

    cli_data.add_data_command("echo-test", configure, lambda args: seen.append(args.value) or 0, help="test")
    try:
        assert main(["data", "echo-test", "hello"]) == 0
        assert seen == ["hello"]
        with pytest.raises(ValueError, match="already exists"):
            cli_data.add_data_command("info", configure, lambda a: 0)
    finally:
        cli_data._EXTRA_COMMANDS.clear()


def test_nan_vertices_in_a_damaged_store_are_located(manifest_csv, tmp_path, capsys):
    """The writer refuses non-finite vertices; a store damaged afterwards is reported where it is
    damaged (data info), and eval blames the store, not the prediction."""
    from facefactor.data.store_writer import StoreWriter

    out = tmp_path / "s"
    assert main(["data", "import", "manifest", str(manifest_csv), str(out)]) == 0
    store = Store.open(out)
    v = np.asarray(store.vertices[0], np.float64).copy()
    v[5, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite vertex coordinates"):
        with StoreWriter(tmp_path / "w", name="w", faces=store.faces, num_vertices=store.num_vertices) as w:
            w.add(v, "a", "neutral")
    assert not (tmp_path / "w").exists()
    lo, hi = store.bounding_box()
    mm = np.load(out / "vertices.npy", mmap_mode="r+")
    mm[2, 7, 0] = np.nan
    mm[4, 0, 2] = np.inf
    mm.flush()
    del mm
    capsys.readouterr()
    assert main(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert ("DAMAGED      2 sample(s) with non-finite vertices (NaN or inf): sample 2 (alice/frown) at vertex 7, "
            "sample 4 (bob/smile) at vertex 0") in text
    bbox = next(line for line in text.splitlines() if line.startswith("bbox"))
    assert "nan" not in bbox and bbox.endswith("(of the finite vertices)")
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["non_finite"]["num_samples"] == 2 and info["non_finite"]["samples"][0]["first_vertex"] == 7
    damaged = Store.open(out)
    lo2, hi2 = damaged.bounding_box()
    assert np.isfinite(lo2).all() and np.isfinite(hi2).all()
    with pytest.raises(ValueError, match=r"2 sample\(s\) have non-finite vertices \(NaN or inf\): sample 2 "
                                         r"\(alice/frown\) at vertex 7, sample 4 \(bob/smile\) at vertex 0"):
        damaged.check_finite()
    damaged.check_finite([0, 1, 3])  # the sound samples


def test_eval_of_a_damaged_store_blames_the_store(tmp_path, capsys):
    from facefactor.data.synth import SynthConfig, synthesize
    from facefactor.workflow import train_run

    store = synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), tmp_path / "s",
                       progress=lambda m: None)
    run = train_run("pca", store, tmp_path / "run", overrides=["latent=3"])
    mm = np.load(store / "vertices.npy", mmap_mode="r+")
    mm[len(mm) - 1, 3, 1] = np.nan
    mm.flush()
    del mm
    capsys.readouterr()
    assert main(["eval", str(run), str(store), "--part", "all", "--no-generation"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "1 sample(s) have non-finite vertices (NaN or inf): sample" in err
    assert "at vertex 3" in err and "pred" not in err
