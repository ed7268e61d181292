"""``facefactor fit``, ``facefactor register``, ``facefactor data register`` and the scan readers."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.cli.main import main
from facefactor.data import Store, StoreWriter
from facefactor.data.scans import make_raw_scan
from facefactor.io import MeshFormatError, read_mesh, write_mesh
from facefactor.io.scan import read_landmarks, read_scan
from facefactor.models.linear import LinearConfig, LinearModel

_spec = importlib.util.spec_from_file_location("_fit_kit", Path(__file__).parents[1] / "apps" / "test_fit.py")
kit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(kit)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("fitcli")
    verts, ident, neutral = kit.surface_family()
    faces = kit.surface_faces()
    with StoreWriter(root / "store", name="surf", faces=faces, num_vertices=verts.shape[1]) as w:
        w.add(verts, identity=list(ident), expression=[f"e{i % 3}" for i in range(len(ident))],
              is_neutral=list(neutral))
        w.set_landmarks(kit.LANDMARKS)
    model = LinearModel.fit(verts, faces, ident, neutral, LinearConfig(latent_id=6, latent_exp=2, solver="exact"))
    run = root / "run"
    model.save(run)
    (run / "config.json").write_text(json.dumps({"store": str(root / "store")}))
    with torch.no_grad():
        truth = model.double().decode(model.sample(1, generator=torch.Generator().manual_seed(2)))[0].numpy()
    scan = make_raw_scan(truth, faces, n_points=4000, landmarks=kit.LANDMARKS, seed=0)
    np.savetxt(root / "scan.xyz", scan.points)
    np.savetxt(root / "scan.lmk.txt", scan.landmarks)
    mesh_scan = make_raw_scan(truth, faces, resample="mesh", n_points=4000, holes=1, seed=1)
    write_mesh(root / "scan_mesh.ply", mesh_scan.points, mesh_scan.faces)
    return {"root": root, "run": run, "store": root / "store", "truth": truth}


def test_fit_cli_writes_the_outputs(setup: dict, capsys: pytest.CaptureFixture) -> None:
    root = setup["root"]
    out = root / "fit"
    code = main(["fit", str(setup["run"]), str(root / "scan.xyz"), "--landmarks", str(root / "scan.lmk.txt"),
                 "--out", str(out)])
    line = capsys.readouterr().out.strip()
    assert code == 0 and "\n" not in line and "mean residual" in line and " s " in line
    assert sorted(p.name for p in out.iterdir()) == ["codes.json", "fitted.obj", "residuals.npy", "summary.json"]
    fitted = read_mesh(out / "fitted.obj")
    assert np.linalg.norm(fitted.vertices - setup["truth"], axis=1).mean() < 0.2
    assert np.load(out / "residuals.npy").shape == (4000,)
    codes = json.loads((out / "codes.json").read_text())
    assert len(codes["codes"]["identity"]) == 6 and codes["similarity"]["scale"] == pytest.approx(1.0, abs=0.01)
    assert json.loads((out / "summary.json").read_text())["alignment"] == "landmarks"


def test_fit_cli_bad_scan_is_one_line(setup: dict, capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 3\n4 five 6\n")
    code = main(["fit", str(setup["run"]), str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.startswith("facefactor: error:") and "bad.xyz:2:" in err and "\n" not in err
    assert not (tmp_path / "o").exists()
    code = main(["fit", str(setup["run"]), str(tmp_path / "missing.npy"), "--out", str(tmp_path / "o")])
    assert code == 1 and "scan file not found" in capsys.readouterr().err


def test_register_cli(setup: dict, capsys: pytest.CaptureFixture) -> None:
    root = setup["root"]
    out = root / "reg.obj"
    code = main(["register", str(root / "scan_mesh.ply"), "--template", str(setup["store"]), "--out", str(out)])
    line = capsys.readouterr().out.strip()
    assert code == 0 and "matched" in line
    reg = read_mesh(out)
    assert reg.vertices.shape == setup["truth"].shape
    report = json.loads(out.with_name("reg.obj.json").read_text())
    assert report["matched"] + report["unmatched"] == len(reg.vertices)
    assert len(report["unmatched_vertices"]) == report["unmatched"]


def test_data_register_builds_a_store(setup: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    scans = tmp_path / "scans"
    (scans / "alice").mkdir(parents=True)
    (scans / "alice" / "a.xyz").write_text((setup["root"] / "scan.xyz").read_text())
    (scans / "alice" / "a.lmk.txt").write_text((setup["root"] / "scan.lmk.txt").read_text())
    code = main(["data", "register", str(scans), str(tmp_path / "out"), "--template", str(setup["store"]),
                 "--model", str(setup["run"])])
    assert code == 0
    st = Store.open(tmp_path / "out")
    assert len(st) == 1 and st.identities() == ["alice"] and st.labels("registration").shape == (1, 2)
    assert np.load(tmp_path / "out" / "matched.npy").shape == (1, st.num_vertices)
    np.testing.assert_array_equal(st.landmarks, kit.LANDMARKS)


def test_read_scan_formats(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(20, 3))
    np.save(tmp_path / "p.npy", np.column_stack([pts, np.ones(20)]))
    np.testing.assert_allclose(read_scan(tmp_path / "p.npy").points, pts)
    (tmp_path / "p.txt").write_text("# x y z nx ny nz\n" + "\n".join(f"{a},{b},{c},0,0,1" for a, b, c in pts))
    np.testing.assert_allclose(read_scan(tmp_path / "p.txt").points, pts)
    header = f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    (tmp_path / "c.ply").write_text(header + "\n".join(" ".join(map(str, p)) for p in pts) + "\n")
    sc = read_scan(tmp_path / "c.ply")
    assert sc.faces is None and np.allclose(sc.points, pts, atol=1e-5)
    with pytest.raises(ValueError, match="unknown scan format '.stl'"):
        read_scan(tmp_path / "x.stl")
    np.save(tmp_path / "bad.npy", np.zeros((5, 2)))
    with pytest.raises(MeshFormatError, match=r"bad.npy: expected a point array of shape \(P, 3\)"):
        read_scan(tmp_path / "bad.npy")
    (tmp_path / "l.txt").write_text("1 2 3\nnan nan nan\n")
    lm = read_landmarks(tmp_path / "l.txt")
    assert lm.shape == (2, 3) and np.isnan(lm[1]).all()
    with pytest.raises(ValueError, match="expected 3 landmarks"):
        read_landmarks(tmp_path / "l.txt", expected=3)
