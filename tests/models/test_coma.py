"""CoMA: architecture, training through the shared trainer and the CLI, save/load, resume."""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import signal
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import pytest
import torch

import facefactor.models.coma  # noqa: F401  (registers "coma" if the package does not yet)
from facefactor.cli.main import main
from facefactor.config import resolve_config
from facefactor.models import CapabilityError, Codes, load_model
from facefactor.models.coma import Coma, ComaConfig
from facefactor.models.coma_losses import coma_loss
from facefactor.models.coma_train import normalization_stats

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "coma-tiny.yaml"
N_ID, N_EXP = 8, 5


def _sphere() -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices
    return np.asarray(mesh.vertices, dtype=np.float64) * 50.0, np.asarray(mesh.faces, dtype=np.int64)


def _write_store(path: Path) -> Path:
    """Identities: ellipsoids; expressions: smooth bumps along the normal, scaled per identity."""
    from facefactor.data import StoreWriter

    verts, faces = _sphere()
    normal = verts / np.linalg.norm(verts, axis=1, keepdims=True)
    rng = np.random.default_rng(0)
    centres = normal[rng.choice(len(verts), size=N_EXP, replace=False)]
    with StoreWriter(path, name="spheres", faces=faces, num_vertices=len(verts)) as w:
        for i in range(N_ID):
            shape = verts * rng.uniform(0.8, 1.2, size=3)
            gain = rng.uniform(0.5, 1.5)
            for e in range(N_EXP):
                bump = np.zeros(len(verts)) if e == 0 else 8.0 * gain * np.exp(-np.sum((normal - centres[e]) ** 2, 1) / 0.3)
                w.add(shape + bump[..., None] * normal, identity=f"id{i}", expression=f"e{e}", is_neutral=e == 0)
        w.add_split("default", train=np.arange(6 * N_EXP), test=np.arange(6 * N_EXP, N_ID * N_EXP))
    return path


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return _write_store(tmp_path_factory.mktemp("coma") / "spheres")


def _tiny(**overrides) -> ComaConfig:
    return resolve_config(ComaConfig, TINY, [f"{k}={v}" for k, v in overrides.items()])


def _epoch_losses(run: Path) -> list[float]:
    with open(run / "log.csv", newline="") as fh:
        return [float(r["train/loss"]) for r in csv.DictReader(fh)]


def test_architecture_matches_the_paper() -> None:
    verts, faces = _sphere()
    model = Coma.build(verts, faces, ComaConfig(factors=[4, 4, 2, 2]))
    sizes = model.config["level_vertices"]
    assert sizes[0] == 642 and all(abs(sizes[k + 1] - sizes[k] / f) <= 2 for k, f in enumerate([4, 4, 2, 2]))
    assert [(c.in_channels, c.out_channels, c.K) for c in model.enc_convs] == [(3, 16, 6), (16, 16, 6),
                                                                                 (16, 16, 6), (16, 32, 6)]
    assert [(c.in_channels, c.out_channels) for c in model.dec_convs] == [(32, 32), (32, 16), (16, 16), (16, 16)]
    assert [c.num_vertices for c in model.dec_convs] == sizes[3::-1]
    assert (model.out_conv.in_channels, model.out_conv.out_channels) == (16, 3)
    assert model.enc_fc.in_features == sizes[4] * 32 and model.enc_fc.out_features == 75
    x = torch.from_numpy(verts).float().expand(3, -1, -1) + torch.randn(3, 642, 3)
    codes = model.encode(x)
    assert codes.latent.shape == (3, 75) and codes.identity is None
    assert model.decode(codes).shape == (3, 642, 3)
    assert torch.equal(model(x), model.decode(codes))


def test_normalisation_and_loss() -> None:
    verts, faces = _sphere()
    rng = np.random.default_rng(1)
    data = verts[None] + rng.normal(size=(10, 642, 3))
    mean, std = normalization_stats(data, np.arange(3, 10), chunk=3)
    np.testing.assert_allclose(mean, data[3:].mean(0), atol=1e-12)
    np.testing.assert_allclose(std, data[3:].std(0), atol=1e-12)
    model = Coma.build(mean, faces, _tiny(), mean=mean, std=std)
    x = torch.from_numpy(data).float()
    torch.testing.assert_close(model.denormalize(model.normalize(x)), x)
    loss, logs = coma_loss(model, x)
    pred = model(x)
    expected = ((pred - x) / model.std).abs().mean()
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(logs["v2v_mm"], (pred - x).norm(dim=-1).mean(), rtol=1e-5, atol=1e-5)
    v2v, _ = coma_loss(model, x, "v2v")  # the mean vertex distance in mm itself
    torch.testing.assert_close(v2v, (pred - x).norm(dim=-1).mean(), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="config loss: expected one of"):
        _tiny(loss="huber")
    # a vertex that never moves gets a floor, not a zero, standard deviation
    floored = Coma.build(mean, faces, _tiny(), mean=mean, std=np.where(np.arange(642)[:, None] == 0, 0.0, std))
    assert float(floored.std[0].min()) == pytest.approx(0.01 * float(std.mean()) * 641 / 642, rel=1e-2)


def test_capabilities_and_bad_input() -> None:
    verts, faces = _sphere()
    model = Coma.build(verts, faces, _tiny())
    assert model.capabilities == frozenset({"reconstruct"})
    with pytest.raises(CapabilityError, match="does not disentangle"):
        model.identity_mesh(Codes(latent=torch.zeros(1, 8)))
    with pytest.raises(ValueError, match=r"expected vertices of shape \(B, 642, 3\)"):
        model.encode(torch.zeros(2, 641, 3))
    with pytest.raises(ValueError, match=r"latent codes of shape \(B, 8\)"):
        model.decode(Codes(latent=torch.zeros(2, 9)))
    with pytest.raises(ValueError, match="factors"):
        ComaConfig(factors=[4, 4]).validate()
    with pytest.raises(ValueError, match="activation"):
        _tiny(activation="tanh")


def test_train_lowers_loss_saves_and_reloads_identically(store: Path, tmp_path: Path, monkeypatch) -> None:
    from facefactor.data import Store

    st = Store.open(store)
    run = tmp_path / "run"
    run.mkdir()
    model = Coma.train_model(st, st.split("default").train, _tiny(epochs=8, val_fraction=0.2), run)
    losses = _epoch_losses(run)
    assert len(losses) == 8 and losses[-1] < 0.65 * losses[0], losses
    with open(run / "log.csv", newline="") as fh:
        assert all(r["val/loss"] for r in csv.DictReader(fh))  # validated every epoch
    model.save(tmp_path / "saved")

    import facefactor.geometry.decimation as decimation

    def no_decimation(*args, **kwargs):
        raise AssertionError("load_model must not decimate again")

    monkeypatch.setattr(decimation, "mesh_hierarchy", no_decimation)
    loaded = load_model(tmp_path / "saved")
    assert isinstance(loaded, Coma)
    x = torch.from_numpy(np.asarray(st.vertices[st.split("default").test])).float()
    with torch.no_grad():
        assert torch.equal(loaded.reconstruct(x), model.reconstruct(x))
        assert torch.equal(loaded.encode(x).latent, model.encode(x).latent)


def test_spiral_backbone_trains_saves_and_reloads_identically(store: Path, tmp_path: Path) -> None:
    from facefactor.data import Store
    from facefactor.nn import SpiralConv

    st = Store.open(store)
    cfg = _tiny(epochs=8, backbone="spiral", spiral_length=7)
    model = Coma.train_model(st, st.split("default").train, cfg, tmp_path / "run")
    convs = [*model.enc_convs, *model.dec_convs, model.out_conv]
    assert all(isinstance(c, SpiralConv) and c.length == 7 for c in convs)
    assert [c.num_vertices for c in model.enc_convs] == model.config["level_vertices"][:3]
    losses = _epoch_losses(tmp_path / "run")
    assert len(losses) == 8 and losses[-1] < 0.65 * losses[0], losses
    model.save(tmp_path / "saved")
    loaded = load_model(tmp_path / "saved")
    assert loaded.config["backbone"] == "spiral"
    x = torch.from_numpy(np.asarray(st.vertices[st.split("default").test])).float()
    with torch.no_grad():
        assert torch.equal(loaded.reconstruct(x), model.reconstruct(x))
    with pytest.raises(ValueError, match="config backbone: expected one of"):
        _tiny(backbone="graph")


def test_spiral_recipe_config_is_spiralnet_plus_plus_layer_for_layer() -> None:
    # configs/coma-spiral.yaml: SpiralNet++'s reconstruction network and recipe (Gong et al. 2019)
    cfg = resolve_config(ComaConfig, REPO / "configs" / "coma-spiral.yaml", [])
    assert (cfg.backbone, cfg.channels, cfg.spiral_length, cfg.spiral_dilation, cfg.latent) == (
        "spiral", [32, 32, 32, 64], 9, 1, 75)
    assert (cfg.batch_size, cfg.loss, cfg.residual) == (32, "l1", "none")
    opt = cfg.optimizer
    assert (opt.name, opt.lr, opt.weight_decay, opt.schedule, opt.gamma) == ("adam", 1e-3, 0.0, "exponential", 0.99)
    verts, faces = _sphere()
    model = Coma.build(verts, faces, cfg)
    v4 = model.config["level_vertices"][4]

    def conv(c_in: int, c_out: int) -> int:  # one linear layer over 9 gathered vertices, with bias
        return (9 * c_in + 1) * c_out

    # their encoder 3-32-32-32-64, decoder 64-64-32-32-32, output 32-3, and the two dense layers
    expected = (conv(3, 32) + 2 * conv(32, 32) + conv(32, 64) + conv(64, 64) + conv(64, 32) + 2 * conv(32, 32)
                + conv(32, 3) + (v4 * 64 + 1) * 75 + (75 + 1) * v4 * 64)
    assert sum(p.numel() for p in model.parameters()) == expected


def test_linear_residual_starts_as_pca_and_learns_what_it_misses(store: Path, tmp_path: Path) -> None:
    from facefactor.data import Store
    from facefactor.models.pca import PCAConfig, PCAModel

    st = Store.open(store)
    train = st.split("default").train
    x = torch.from_numpy(np.asarray(st.vertices[train])).float()
    # latent 4 < the spheres' rank 7: PCA-4 misses three directions of variation (two bumps' gains
    # and scales) that the networks can learn
    cfg = _tiny(epochs=20, residual="linear", latent=4)
    # the untrained model is PCA-L of the fitted meshes, exactly
    from facefactor.models.coma_train import normalization_stats
    from facefactor.models.pca import RowSource, principal_components
    from facefactor.train import holdout

    groups = st.samples.identity[train]
    fit, val = holdout(np.asarray(train), 0.25, 0, 0xC0FA, "coma", groups=groups)
    assert set(st.samples.identity[val]).isdisjoint(st.samples.identity[fit]) and len(val) == 2 * N_EXP
    # PCA of ALL the training meshes (the networks learn on `fit` and stop on `val`)
    mean, std = normalization_stats(st.vertices, train)
    fresh = Coma.build(mean, st.faces, cfg, mean=mean, std=std)
    pca = principal_components(RowSource(st.vertices, train), 4)
    fresh.set_linear_basis(pca.basis, np.sqrt(pca.sq_singular / (pca.n - 1)))
    ref = PCAModel.fit(np.asarray(st.vertices[train]), st.faces, PCAConfig(latent=4))
    with torch.no_grad():
        torch.testing.assert_close(fresh.reconstruct(x), ref.reconstruct(x).float(), rtol=0, atol=2e-3)
    pca_err = float((ref.reconstruct(x).float() - x).norm(dim=-1).mean())
    # training lowers the error below PCA's on the fitted faces; the model saves and reloads
    trained = Coma.train_model(st, train, cfg, tmp_path / "run")
    # train_model's prior is that PCA, not one of the identities left after the hold-out
    torch.testing.assert_close(trained.lin_basis, fresh.lin_basis, rtol=0, atol=1e-9)
    torch.testing.assert_close(trained.mean, fresh.mean, rtol=0, atol=1e-9)
    with torch.no_grad():
        err = float((trained.reconstruct(x) - x).norm(dim=-1).mean())
    assert err < 0.93 * pca_err, (err, pca_err)
    trained.save(tmp_path / "saved")
    loaded = load_model(tmp_path / "saved")
    with torch.no_grad():
        assert torch.equal(loaded.reconstruct(x), trained.reconstruct(x))
    with pytest.raises(ValueError, match="config residual: expected one of"):
        _tiny(residual="pca")


def test_mlp_residual_head_starts_as_pca_trains_and_reloads(store: Path, tmp_path: Path) -> None:
    # residual_head=mlp (not in the paper): the decoder's output plus an MLP of the latent, its
    # last layer zero, so the untrained model is still exactly PCA-L
    from facefactor.data import Store
    from facefactor.models.pca import PCAConfig, PCAModel, RowSource, principal_components

    with pytest.raises(ValueError, match="config residual_head: expected one of"):
        _tiny(residual="linear", residual_head="spiral")
    with pytest.raises(ValueError, match="config residual_head: 'mlp' is a head of residual=linear"):
        _tiny(residual_head="mlp")
    with pytest.raises(ValueError, match="config head_hidden: expected >= 1"):
        _tiny(residual="linear", residual_head="mlp", head_hidden=0)
    st = Store.open(store)
    train = np.asarray(st.split("default").train)
    x = torch.from_numpy(np.asarray(st.vertices[train])).float()
    cfg = _tiny(residual="linear", latent=4, residual_head="mlp", head_hidden=32)
    mean, std = normalization_stats(st.vertices, train)
    fresh = Coma.build(mean, st.faces, cfg, mean=mean, std=std)
    assert [m.out_features for m in fresh.head if isinstance(m, torch.nn.Linear)] == [32, 32, 3 * 642]
    pca = principal_components(RowSource(st.vertices, train), 4)
    fresh.set_linear_basis(pca.basis, np.sqrt(pca.sq_singular / (pca.n - 1)))
    ref = PCAModel.fit(np.asarray(st.vertices[train]), st.faces, PCAConfig(latent=4))
    with torch.no_grad():
        torch.testing.assert_close(fresh.reconstruct(x), ref.reconstruct(x).float(), rtol=0, atol=2e-3)
    # the head gets a gradient at the start (its last layer's), so it learns from the first step
    loss, _ = coma_loss(fresh, x[:8])
    loss.backward()
    assert float(fresh.head[-1].weight.grad.abs().sum()) > 0
    trained = Coma.train_model(st, train, _tiny(epochs=12, residual="linear", latent=4, residual_head="mlp",
                                                head_hidden=32), tmp_path / "run")
    assert float(trained.head[-1].weight.detach().abs().sum()) > 0
    with torch.no_grad():
        err = float((trained.reconstruct(x) - x).norm(dim=-1).mean())
    pca_err = float((ref.reconstruct(x).float() - x).norm(dim=-1).mean())
    assert err < 0.95 * pca_err, (err, pca_err)
    trained.save(tmp_path / "saved")
    loaded = load_model(tmp_path / "saved")
    assert loaded.config["residual_head"] == "mlp" and loaded.config["head_hidden"] == 32
    with torch.no_grad():
        assert torch.equal(loaded.reconstruct(x), trained.reconstruct(x))


def test_linear_residual_refuses_adam_with_coupled_weight_decay(store: Path) -> None:
    # Adam normalises the L2 term like a gradient: layers upstream of the zero-started last layer,
    # which get no data gradient yet, shrink by ~lr per step; decoupled decay (adamw) keeps them.
    from facefactor.data import Store
    from facefactor.models.coma_losses import coma_loss
    from facefactor.models.coma_train import normalization_stats
    from facefactor.models.pca import RowSource, principal_components

    with pytest.raises(ValueError, match="config optimizer: residual=linear with optimizer.name=adam and weight_decay"):
        _tiny(residual="linear", **{"optimizer.name": "adam", "optimizer.weight_decay": 5e-4})
    _tiny(residual="linear", **{"optimizer.name": "adamw", "optimizer.weight_decay": 5e-4}).validate()
    st = Store.open(store)
    train = np.asarray(st.split("default").train)
    x = torch.from_numpy(np.asarray(st.vertices[train[:16]])).float()
    mean, std = normalization_stats(st.vertices, train)
    pca = principal_components(RowSource(st.vertices, train), 4)
    kept = {}
    for name, cls in (("adam", torch.optim.Adam), ("adamw", torch.optim.AdamW)):
        torch.manual_seed(0)
        model = Coma.build(mean, st.faces, _tiny(residual="linear", latent=4), mean=mean, std=std)
        model.set_linear_basis(pca.basis, np.sqrt(pca.sq_singular / (pca.n - 1)))
        start = float(model.dec_fc.weight.abs().mean())
        opt = cls(model.parameters(), lr=1e-2, weight_decay=5e-4)
        for _ in range(100):
            loss, _ = coma_loss(model, x)
            opt.zero_grad()
            loss.backward()
            opt.step()
        kept[name] = float(model.dec_fc.weight.abs().mean()) / start
    assert kept["adam"] < 0.1 and kept["adamw"] > 0.9, kept


def test_part_swap_augmentation_is_seeded_and_needs_part_labels(store: Path, tmp_path: Path) -> None:
    from facefactor.data import Store
    from facefactor.data.synth import SynthConfig, synthesize

    with pytest.raises(ValueError, match=r"part_swap=0.5 needs part labels \(regions.npy\)"):
        st = Store.open(store)
        Coma.train_model(st, st.split("default").train, _tiny(epochs=1, part_swap=0.5), tmp_path / "no")
    synthesize(SynthConfig(preset="fw", source="procedural", ids=4, resolution=24), tmp_path / "proc")
    proc = Store.open(tmp_path / "proc")
    train = proc.split("default").train
    cfg = dict(epochs=2, factors="[2,2,2]")
    plain = Coma.train_model(proc, train, _tiny(**cfg), tmp_path / "plain")
    swapped = [Coma.train_model(proc, train, _tiny(part_swap=1.0, **cfg), tmp_path / f"swap{i}") for i in (0, 1)]
    state = [m.state_dict() for m in (plain, *swapped)]
    # the swaps are seeded (CoMA's Laplacian scaling, from eigsh's random start, varies by ~1e-15
    # between runs, so equal up to that), and they change what is learnt
    gap = lambda a, b: max(float((a[k].double() - b[k].double()).abs().max()) for k in a)  # noqa: E731
    assert gap(state[1], state[2]) < 1e-9 and gap(state[0], state[1]) > 1e-2, (gap(state[1], state[2]),
                                                                              gap(state[0], state[1]))
    with pytest.raises(ValueError, match="config part_swap: expected a probability"):
        _tiny(part_swap=1.5)


def _cli_train(store: Path, run: Path, *extra: str) -> int:
    return main(["train", "coma", str(store), "--out", str(run), "--config", str(TINY), *extra])


def test_cli_end_to_end(store: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "cli"
    assert _cli_train(store, run, "epochs=3", "latent=6") == 0
    assert "trained coma on 30 samples" in capsys.readouterr().out
    doc = json.loads((run / "model.json").read_text())
    assert doc["method"] == "coma" and doc["config"]["latent"] == 6
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["capabilities"] == ["reconstruct"] and summary["config"]["epochs"] == 3
    assert (run / "checkpoints" / "last.safetensors").is_file() and len(_epoch_losses(run)) == 3
    model = load_model(run)
    assert model.reconstruct(torch.zeros(1, 642, 3)).shape == (1, 642, 3)


def _cli_child(args: list[str]) -> None:
    """``facefactor train ...`` in a forked process (it inherits the imports: no start-up)."""
    code = 1
    try:
        code = main(args)
    except BaseException:  # report, then leave without running pytest's exit handlers
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def test_cli_resumes_after_sigkill(store: Path, tmp_path: Path) -> None:
    """SIGKILL ``facefactor train coma`` right after its first checkpoint; ``resume=true`` reaches
    the same weights and logs as an uninterrupted run."""
    epochs = 6
    run = tmp_path / "killed"
    # on the CPU: a forked child cannot use CUDA that its parent initialised
    args = ["train", "coma", str(store), "--out", str(run), "--config", str(TINY), f"epochs={epochs}", "device=cpu"]
    last = run / "checkpoints" / "last.json"
    proc = multiprocessing.get_context("fork").Process(target=_cli_child, args=(args,))
    proc.start()
    try:
        deadline = time.monotonic() + 60
        while not last.exists():
            if not proc.is_alive() or time.monotonic() > deadline:
                raise AssertionError(f"no checkpoint appeared (exit code {proc.exitcode})")
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(timeout=30)
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
    assert proc.exitcode == -signal.SIGKILL
    saved = json.loads(last.read_text())["state"]["epoch"]
    assert 1 <= saved < epochs and not (run / "model.json").exists()

    with pytest.raises(FileExistsError, match="resume"):
        main(["--debug", *args])  # an interrupted run is not silently restarted
    assert main([*args, "resume=true"]) == 0
    reference = tmp_path / "reference"
    assert _cli_train(store, reference, f"epochs={epochs}", "device=cpu") == 0
    resumed, full = load_model(run), load_model(reference)
    for (name, a), (_, b) in zip(resumed.state_dict().items(), full.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
    assert len(_epoch_losses(run)) == epochs
    np.testing.assert_allclose(_epoch_losses(run), _epoch_losses(reference), rtol=1e-5)


def test_new_identity_augmentation_is_seeded_and_changes_what_is_learnt(store: Path, tmp_path: Path) -> None:
    from facefactor.data import Store

    st = Store.open(store)
    train = st.split("default").train
    cfg = dict(epochs=2, factors="[2,2,2]")
    plain = Coma.train_model(st, train, _tiny(**cfg), tmp_path / "plain")
    new = [Coma.train_model(st, train, _tiny(new_ids=1.0, new_ids_kind="interpolate", **cfg), tmp_path / f"new{i}")
           for i in (0, 1)]
    state = [m.state_dict() for m in (plain, *new)]
    gap = lambda a, b: max(float((a[k].double() - b[k].double()).abs().max()) for k in a)  # noqa: E731
    assert gap(state[1], state[2]) < 1e-9 and gap(state[0], state[1]) > 1e-2, (gap(state[1], state[2]),
                                                                              gap(state[0], state[1]))
