"""The application commands end to end: a toy run, and runs of the pca, linear and bilinear baselines."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.cli.main import main
from facefactor.data import Store
from facefactor.io import read_mesh, write_mesh
from facefactor.models import load_model

SMALL = {"pca": ["latent=5"], "linear": ["latent_id=3", "latent_exp=2"],
         "bilinear": ["latent_id=3", "latent_exp=2"]}


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _verts(path: Path) -> torch.Tensor:
    return torch.from_numpy(read_mesh(path).vertices)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, kit) -> dict[str, Path]:
    """The toy store and a run of each baseline trained on all of it."""
    from facefactor.workflow import train_run

    root = tmp_path_factory.mktemp("apps_cli")
    store = kit.write_toy_store(root / "store", kit.make_toy())
    out = {"store": store}
    for method, overrides in SMALL.items():
        out[method] = train_run(method, store, root / method, overrides=overrides, part="all")
    return out


def test_toy_run_every_command(toy, toy_run: Path, toy_store: Path, tmp_path: Path, capsys, kit) -> None:
    a, b = f"{toy_store}#4", f"{toy_store}#8"  # id1/e1, id2/e2
    ca, cb = (toy.encode(_verts_store(toy_store, i)) for i in (4, 8))

    code, out, err = _run(capsys, "transfer", toy_run, "--identity", a, "--expression", b, "--out", tmp_path / "t.obj")
    assert code == 0, err
    assert out.strip() == f"wrote {tmp_path / 't.obj'}: identity of {a}, expression of {b}"
    got = toy.encode(_verts(tmp_path / "t.obj")[None])
    torch.testing.assert_close(got.identity, ca.identity, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.expression, cb.expression, rtol=0, atol=1e-5)
    assert np.array_equal(read_mesh(tmp_path / "t.obj").faces, kit.grid_faces())

    assert _run(capsys, "neutralize", toy_run, a, "--out", tmp_path / "n.ply")[0] == 0
    torch.testing.assert_close(_verts(tmp_path / "n.ply")[None], toy.identity_mesh(ca), rtol=0, atol=1e-9)

    code, out, err = _run(capsys, "interpolate", toy_run, a, b, "--factor", "expression", "--steps", "3",
                          "--out", tmp_path / "interp")
    assert code == 0, err
    names = sorted(p.name for p in (tmp_path / "interp").iterdir())
    assert names == ["manifest.json", "step_000.obj", "step_001.obj", "step_002.obj"]
    manifest = json.loads((tmp_path / "interp" / "manifest.json").read_text())
    assert manifest["t"] == [0.0, 0.5, 1.0] and manifest["factor"] == "expression"
    torch.testing.assert_close(_verts(tmp_path / "interp" / "step_000.obj")[None], toy.decode(ca), rtol=0, atol=1e-9)
    mid = toy.encode(_verts(tmp_path / "interp" / "step_001.obj")[None])
    torch.testing.assert_close(mid.expression, 0.5 * (ca.expression + cb.expression), rtol=0, atol=1e-6)
    code, _, err = _run(capsys, "interpolate", toy_run, a, b, "--factor", "identity", "--out", tmp_path / "interp")
    assert code == 1 and "already exists" in err
    assert _run(capsys, "interpolate", toy_run, a, b, "--factor", "identity", "--out", tmp_path / "interp",
                "--overwrite", "--format", "ply")[0] == 0
    assert len(list((tmp_path / "interp").glob("step_*.ply"))) == 5

    code, out, err = _run(capsys, "sample", toy_run, "-n", "4", "--factor", "identity", "--seed", "7",
                          "--out", tmp_path / "samples")
    assert code == 0, err
    assert "wrote 4 sampled identities (neutral faces)" in out
    faces = torch.stack([_verts(tmp_path / "samples" / f"sample_00{k}.obj") for k in range(4)])
    torch.testing.assert_close(faces, toy.identity_mesh(toy.sample(4, torch.Generator().manual_seed(7))),
                               rtol=0, atol=1e-9)

    code, out, err = _run(capsys, "recognize", toy_run, "--gallery", toy_store, "--probe", toy_store,
                          "--json", tmp_path / "rec.json")
    assert code == 0, err
    assert "rank-1 accuracy 100.0% (8/8 probes, 4 gallery identities)" in out
    doc = json.loads((tmp_path / "rec.json").read_text())
    assert doc["rank1_accuracy"] == 1.0 and len(doc["probes"]) == 8 and doc["model"] == "_toy_linear"

    code, out, err = _run(capsys, "edit", toy_run, a, "--factor", "identity", "--direction", "pc2",
                          "--amount", "-2", "--stats", toy_store, "--out", tmp_path / "e.obj")
    assert code == 0, err
    assert "identity pc2 -2 std" in out
    from facefactor.apps import source_code_statistics

    stats = source_code_statistics(toy, toy_store, "identity")
    moved = toy.encode(_verts(tmp_path / "e.obj")[None]).identity - ca.identity
    torch.testing.assert_close(moved[0], torch.from_numpy(-2 * stats.std[1] * stats.directions[1]), rtol=0, atol=1e-6)


def _verts_store(store: Path, i: int) -> torch.Tensor:
    return torch.from_numpy(np.asarray(Store.open(store).vertices[i], dtype=np.float64))[None]


def test_cli_errors_are_one_line(toy_run: Path, toy_store: Path, tmp_path: Path, capsys, kit) -> None:
    write_mesh(tmp_path / "big.obj", np.random.default_rng(0).normal(size=(24, 3)), kit.grid_faces(6, 4))
    code, out, err = _run(capsys, "neutralize", toy_run, tmp_path / "big.obj", "--out", tmp_path / "n.obj")
    assert code == 1 and err.count("\n") == 1
    assert "big.obj: 24 vertices, but model '_toy_linear' has 20 vertices" in err
    code, _, err = _run(capsys, "sample", toy_run, "-n", "2", "--au", "AU12=1", "--out", tmp_path / "s")
    assert code == 1 and "has no action-unit control" in err and not (tmp_path / "s").exists()
    code, _, err = _run(capsys, "transfer", toy_run, "--identity", f"{toy_store}#0", "--expression",
                        f"{toy_store}#1", "--out", tmp_path / "t.stl")
    assert code == 1 and "cannot write suffix '.stl'" in err
    code, _, err = _run(capsys, "edit", toy_run, f"{toy_store}#0", "--factor", "identity", "--direction", "pc1",
                        "--amount", "1", "--out", tmp_path / "e.obj")
    assert code == 1 and "no training record" in err
    with pytest.raises(SystemExit) as exc:
        main(["sample", str(toy_run), "-n", "0", "--out", str(tmp_path / "s")])
    assert exc.value.code == 2 and "expected a positive integer, got 0" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["linear", "bilinear"])
def test_disentangling_baselines(method: str, runs: dict[str, Path], tmp_path: Path, capsys) -> None:
    run, store = runs[method], runs["store"]
    model = load_model(run)
    a, b = f"{store}#4", f"{store}#8"
    commands = {
        "t.obj": ["transfer", run, "--identity", a, "--expression", b, "--intensity", "1"],
        "n.obj": ["neutralize", run, a],
        "i": ["interpolate", run, a, b, "--factor", "identity", "--steps", "3"],
        "s": ["sample", run, "-n", "3", "--factor", "expression", "--intensity", "0.5"],
        "e.obj": ["edit", run, a, "--factor", "expression", "--direction", "pc1", "--amount", "1.5"],
    }
    for out, argv in commands.items():
        code, _, err = _run(capsys, *argv, "--out", tmp_path / out)
        assert code == 0, f"{argv[0]}: {err}"
    for mesh in ["t.obj", "n.obj", "e.obj", "i/step_002.obj", "s/sample_002.obj"]:
        m = read_mesh(tmp_path / mesh)
        assert m.n_vertices == model.num_vertices and np.array_equal(m.faces, model.faces.numpy())
    code, out, err = _run(capsys, "recognize", run, "--gallery", store, "--probe", store)
    assert code == 0, err
    ca, cb = (model.encode(_verts_store(store, i).float()) for i in (4, 8))
    got = model.encode(_verts(tmp_path / "t.obj")[None].float())
    torch.testing.assert_close(_verts(tmp_path / "n.obj")[None].float(), model.identity_mesh(ca), rtol=0, atol=1e-4)
    torch.testing.assert_close(_verts(tmp_path / "i" / "step_000.obj")[None].float(), model.decode(ca),
                               rtol=0, atol=1e-4)
    if method == "linear":  # exact on faces the model spans
        assert "rank-1 accuracy 100.0% (8/8 probes" in out
        torch.testing.assert_close(got.identity, ca.identity, rtol=0, atol=1e-3)
        torch.testing.assert_close(got.expression, cb.expression, rtol=0, atol=1e-3)
        stats_src = json.loads((run / "config.json").read_text())["store"]
        assert stats_src == str(store.resolve())
    else:
        assert "rank-1 accuracy" in out


def test_pca_says_plainly_what_it_cannot_do(runs: dict[str, Path], tmp_path: Path, capsys) -> None:
    run, store = runs["pca"], runs["store"]
    a, b = f"{store}#4", f"{store}#8"
    refused = [
        ["transfer", run, "--identity", a, "--expression", b, "--out", tmp_path / "t.obj"],
        ["neutralize", run, a, "--out", tmp_path / "n.obj"],
        ["recognize", run, "--gallery", store, "--probe", store],
        ["sample", run, "-n", "2", "--factor", "identity", "--out", tmp_path / "s1"],
        ["interpolate", run, a, b, "--factor", "expression", "--out", tmp_path / "i1"],
        ["edit", run, a, "--factor", "identity", "--direction", "pc1", "--amount", "1", "--out", tmp_path / "e1.obj"],
    ]
    for argv in refused:
        code, out, err = _run(capsys, *argv)
        assert code == 1 and err.count("\n") == 1 and "model 'pca'" in err, (argv[0], err)
        assert "does not disentangle identity from expression" in err, err
    code, _, err = _run(capsys, "sample", run, "-n", "2", "--intensity", "2", "--out", tmp_path / "s2")
    assert code == 1 and "has no expression code" in err
    assert list(tmp_path.iterdir()) == []
    for argv in (["interpolate", run, a, b, "--factor", "latent", "--out", tmp_path / "i"],
                 ["sample", run, "-n", "2", "--out", tmp_path / "s"],
                 ["edit", run, a, "--factor", "latent", "--direction", "pc1", "--amount", "1", "--out", tmp_path / "e.obj"]):
        code, _, err = _run(capsys, *argv)
        assert code == 0, err
    model = load_model(run)
    ca = model.encode(_verts_store(store, 4).float())
    torch.testing.assert_close(_verts(tmp_path / "i" / "step_000.obj")[None].float(), model.decode(ca), rtol=0, atol=1e-4)
