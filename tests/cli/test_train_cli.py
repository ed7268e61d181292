"""``facefactor train METHOD STORE --out RUN`` end to end on a tiny synthetic store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.cli.main import main
from facefactor.models import load_model
from facefactor.workflow import prepare_run_dir, train_run

N_ID, N_EXP, NX, NY = 8, 5, 8, 6
SMALL = {"pca": ["latent=6"], "linear": ["latent_id=4", "latent_exp=3"],
         "bilinear": ["latent_id=4", "latent_exp=3"]}


def _grid_faces(nx: int, ny: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    return np.concatenate([np.stack([a, a + ny, a + 1], 1), np.stack([a + 1, a + ny, a + ny + 1], 1)])


def _write_store(path: Path, with_neutrals: bool = True, splits: bool = True,
                 skip: tuple[int, int] | None = None) -> Path:
    """Identities = smooth random shapes; expressions = offsets scaled per identity (bilinear-ish)."""
    from facefactor.data import StoreWriter

    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.linspace(-1, 1, NX), np.linspace(-1, 1, NY), indexing="ij")
    u, v = u.ravel(), v.ravel()
    base = np.stack([50 * u, 60 * v, 25 * np.exp(-(u ** 2 + v ** 2))], 1)
    basis = np.stack([np.ones_like(u), u, v, u * v, u ** 2, v ** 2], 1)  # smooth fields
    with StoreWriter(path, name="tiny", faces=_grid_faces(NX, NY), num_vertices=NX * NY) as w:
        exp_fields = rng.normal(size=(N_EXP, basis.shape[1], 3)) * 4.0
        exp_fields[0] = 0.0
        for i in range(N_ID):
            shape = base + basis @ (rng.normal(size=(basis.shape[1], 3)) * 3.0)
            gain = rng.uniform(0.7, 1.3)
            for e in range(N_EXP):
                if (i, e) == skip:
                    continue
                verts = shape + gain * (basis @ exp_fields[e])
                name = "neutral" if e == 0 else f"exp{e}"
                w.add(verts, identity=f"id{i}", expression=name, is_neutral=(e == 0) and with_neutrals)
        if splits:
            train = np.arange(6 * N_EXP)
            w.add_split("default", train=train, test=np.arange(6 * N_EXP, N_ID * N_EXP))
            w.add_split("other", train=train[:15], test=train[15:])  # 3 identities each
    return path


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return _write_store(tmp_path_factory.mktemp("stores") / "tiny")


@pytest.mark.parametrize("method", ["pca", "linear", "bilinear"])
def test_train_end_to_end(method: str, store: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    code = main(["train", method, str(store), "--out", str(run), "--seed", "3", *SMALL[method]])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert f"trained {method} on 30 samples (split 'default' train)" in out.out
    for name in ("config.json", "model.json", "model.safetensors", "train_summary.json"):
        assert (run / name).is_file()
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["method"] == method and cfg["split"] == "default" and cfg["part"] == "train"
    assert cfg["store"] == str(store.resolve()) and cfg["facefactor_version"] and "git_revision" in cfg
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["n_train_samples"] == 30 and summary["train_time_s"] >= 0
    model = load_model(run)
    assert model.name == method and model.num_vertices == NX * NY

    from facefactor.data import Store

    s = Store.open(store)
    test = torch.from_numpy(np.asarray(s.vertices[s.split("default").test]))
    err = (model.reconstruct(test) - test).norm(dim=-1).mean()
    mean_face = torch.from_numpy(np.asarray(s.vertices[s.split("default").train]).mean(axis=0))
    err_mean = (mean_face - test).norm(dim=-1).mean()
    assert float(err) < 0.5 * float(err_mean)  # the model explains most of the unseen faces
    if method == "pca":
        assert cfg["seed"] == 3 and cfg["config"]["seed"] == 3 and cfg["config"]["latent"] == 6
    else:
        codes = model.encode(test)
        assert model.identity_mesh(codes).shape == test.shape


def test_same_seed_same_model(store: Path, tmp_path: Path) -> None:
    runs = [train_run("pca", store, tmp_path / f"r{k}", overrides=["latent=4", "solver=randomized"], seed=5)
            for k in range(2)]
    a, b = (load_model(r) for r in runs)
    assert torch.equal(a.basis, b.basis)


def test_yaml_config_split_and_part(store: Path, tmp_path: Path) -> None:
    yaml_path = tmp_path / "linear.yaml"
    yaml_path.write_text("latent_id: 2\nlatent_exp: 2\northogonal: true\n")
    run = train_run("linear", store, tmp_path / "run", config_yaml=yaml_path,
                    overrides=["latent_exp=3"], split="other")
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["config"]["latent_id"] == 2 and cfg["config"]["latent_exp"] == 3
    assert cfg["config"]["orthogonal"] is True and cfg["split"] == "other"
    assert json.loads((run / "train_summary.json").read_text())["n_train_samples"] == 15
    model = load_model(run)
    assert float((model.basis_id.T @ model.basis_exp).abs().max()) < 1e-5
    run = train_run("bilinear", store, tmp_path / "all", overrides=SMALL["bilinear"], part="all")
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["n_train_samples"] == N_ID * N_EXP and summary["split"] is None
    assert load_model(run).config["identities"] == [f"id{i}" for i in range(N_ID)]


def test_existing_run_needs_overwrite(store: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    args = ["train", "pca", str(store), "--out", str(run), "latent=3"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds a trained model" in err and "--overwrite" in err
    (run / "stale.txt").write_text("old")
    assert main(args[:-1] + ["--overwrite", "latent=4"]) == 0
    assert load_model(run).config["latent"] == 4 and not (run / "stale.txt").exists()


def test_bad_config_key_is_one_line_error(store: Path, tmp_path: Path, capsys) -> None:
    code = main(["train", "linear", str(store), "--out", str(tmp_path / "run"), "latnet_id=3"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1
    assert err.startswith("facefactor: error: unknown config key 'latnet_id'")
    assert not (tmp_path / "run").exists()
    assert main(["train", "linear", str(store), "--out", str(tmp_path / "run"), "latent_id"]) == 1
    assert "not of the form key=value" in capsys.readouterr().err
    assert main(["train", "nosuch", str(store), "--out", str(tmp_path / "run")]) == 1
    assert "unknown model 'nosuch'" in capsys.readouterr().err
    assert main(["train", "pca", str(store), "--out", str(tmp_path / "run"), "--split", "nope"]) == 1
    assert "no split 'nope'" in capsys.readouterr().err
    assert main(["train", "pca", str(store), "--out", str(tmp_path / "run"), "latent=500"]) == 1
    assert "lower the latent size" in capsys.readouterr().err


def test_linear_without_neutrals_is_one_line_error(tmp_path: Path, capsys) -> None:
    store = _write_store(tmp_path / "noneutral", with_neutrals=False)
    code = main(["train", "linear", str(store), "--out", str(tmp_path / "run"), *SMALL["linear"]])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "no neutral sample" in err


def test_prepare_run_dir_never_touches_foreign_directories(tmp_path: Path) -> None:
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="not a facefactor run directory"):
        prepare_run_dir(foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep"
    assert prepare_run_dir(tmp_path / "new" / "run").is_dir()


def test_store_resolve_default_and_errors(store: Path) -> None:
    from facefactor.data import Store

    s = Store.open(store)
    name, idx = s.resolve()
    assert name == "default" and idx.tolist() == list(range(30))
    with pytest.raises(ValueError, match="no val samples"):
        s.resolve("default", "val")
    with pytest.raises(ValueError, match="unknown split part"):
        s.resolve("default", "dev")


def test_store_without_splits_and_incomplete_grid(tmp_path: Path, capsys) -> None:
    store = _write_store(tmp_path / "nosplit", splits=False, skip=(2, 3))
    assert main(["train", "bilinear", str(store), "--out", str(tmp_path / "a"), *SMALL["bilinear"]]) == 1
    assert "has no splits; give --part all" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="incomplete identity x expression grid"):
        run = train_run("bilinear", store, tmp_path / "b", overrides=SMALL["bilinear"], part="all")
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["n_train_samples"] == N_ID * N_EXP - 1
    assert len(summary["warnings"]) == 1 and "exp3" in summary["warnings"][0]
    assert load_model(run).config["expressions"] == ["exp1", "exp2", "exp4", "neutral"]
