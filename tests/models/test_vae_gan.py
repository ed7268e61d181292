"""The PointNet VAE-GAN (Gu 2024, ch. 3): losses against references, data pairing, training via the
CLI on a tiny store (loss falls, discriminator accuracy logged), save/reload, the switches,
permutation invariance, raw point clouds, errors."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.config import resolve_config
from facefactor.data import Store, StoreWriter
from facefactor.models import load_model
from facefactor.models.vae_gan import VaeGan, VaeGanConfig, point_cloud_errors
from facefactor.models.vae_gan_train import PairDataset, VaeGanStep, _expression_targets
from facefactor.models.vae_gan_losses import (
    discriminator_accuracy,
    discriminator_loss,
    generator_adversarial_loss,
    kl_divergence,
    laplacian_loss,
    mean_face_expression_targets,
    neutral_code_loss,
    reconstruction_loss,
    smoothness_laplacian,
)
from facefactor.nn.pool import FixedSparseMatrix

TINY = Path(__file__).resolve().parents[2] / "configs" / "vae-gan-tiny.yaml"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# -- a tiny store: a bumped 8 x 8 grid, 6 identities x 5 expressions ---------------------------------
def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], 1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, c, b], [b, c, d]]
    return verts, np.array(faces)


def make_store(path: Path, n: int = 8, ids: int = 6, exprs: int = 5, seed: int = 0, neutrals: bool = True) -> Path:
    """Faces = a bump + identity offsets (4 smooth fields) + expression offsets (3 fields, scaled per
    person by U(0.8, 1.2)); expression 0 is the neutral. Identity 0 is the test split."""
    rng = np.random.default_rng(seed)
    base, faces = _grid(n)
    base *= 60.0
    base[:, 2] = 30.0 * np.exp(-(base[:, 0] ** 2 + base[:, 1] ** 2) / 2000.0)
    x, y = base[:, 0] / 60, base[:, 1] / 60
    zero = 0 * x
    id_basis = np.stack([np.stack([zero, zero, f], 1) for f in (x * x, y * y, x * y, np.cos(2 * x))])
    exp_basis = np.stack([np.stack([zero, zero, f], 1)
                          for f in (np.maximum(-y, 0) ** 2, np.sin(3 * x) * (y < 0), np.maximum(y, 0))])
    exp_w = rng.normal(size=(exprs - 1, 3)) * 6
    owner = []
    with StoreWriter(path, name="tiny", faces=faces, num_vertices=len(base)) as w:
        for i in range(ids):
            neutral = base + np.tensordot(rng.normal(size=4) * 8, id_basis, 1)
            for e in range(exprs):
                d = 0.0 if e == 0 else np.tensordot(exp_w[e - 1] * rng.uniform(0.8, 1.2), exp_basis, 1)
                w.add(neutral + d, identity=f"id{i}", expression=f"e{e}", is_neutral=neutrals and e == 0)
                owner.append(i)
        owner = np.array(owner)
        w.add_split("default", train=np.flatnonzero(owner >= 1), test=np.flatnonzero(owner < 1))
    return path


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    return make_store(tmp_path_factory.mktemp("vaegan") / "tiny")


def _log(path: Path) -> list[dict[str, float]]:
    with open(path) as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


@pytest.fixture(scope="module")
def trained(store_path, tmp_path_factory) -> tuple[Path, VaeGan]:
    """The tiny config trained through the CLI (D_ID pretraining + joint training)."""
    from facefactor.cli.main import main

    run = tmp_path_factory.mktemp("vaegan-run") / "run"
    assert main(["train", "vae-gan", str(store_path), "--out", str(run), "--config", str(TINY), "epochs=12"]) == 0
    return run, load_model(run)


# -- losses ------------------------------------------------------------------------------------------
def test_losses_match_references() -> None:
    torch.manual_seed(0)
    mu, logvar = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu, (0.5 * logvar).exp()), torch.distributions.Normal(0.0, 1.0)).sum(1).mean()
    torch.testing.assert_close(kl_divergence(mu, logvar), ref)
    assert kl_divergence(torch.zeros(2, 4), torch.zeros(2, 4)).item() == 0.0

    real, fake = torch.tensor([2.0, -1.0, 0.5]), torch.tensor([-3.0, 1.0])
    sig = torch.sigmoid
    ref = 0.5 * (-torch.log(sig(real)).mean() - torch.log(1 - sig(fake)).mean())
    torch.testing.assert_close(discriminator_loss(real, fake), ref)
    torch.testing.assert_close(generator_adversarial_loss(fake), -torch.log(sig(fake)).mean())
    acc = discriminator_accuracy(real, fake)
    assert acc["acc_real"].item() == pytest.approx(2 / 3) and acc["acc_fake"].item() == 0.5
    assert acc["acc"].item() == pytest.approx(0.5 * (2 / 3 + 0.5))

    a, b = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    c, d = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    total, full, exp = reconstruction_loss(a, b, c, d, alpha1=2.0, alpha2=3.0)
    torch.testing.assert_close(full, ((a - b) ** 2).mean())
    torch.testing.assert_close(exp, ((c - d) ** 2).mean())
    torch.testing.assert_close(total, 2 * full + 3 * exp)
    torch.testing.assert_close(neutral_code_loss(a[:, 0], b[:, 0]), (a[:, 0] - b[:, 0]).abs().mean())
    with pytest.raises(ValueError, match="of one shape"):
        reconstruction_loss(a, b[:, :3], c, d)


def test_laplacian_loss_matches_neighbour_loop() -> None:
    from facefactor.geometry.laplacian import adjacency_matrix

    verts, faces = _grid(4)
    lap = smoothness_laplacian(faces, 16)
    np.testing.assert_allclose(np.asarray(lap.sum(axis=1)).ravel(), 0.0, atol=1e-12)  # constants are smooth
    x = torch.randn(2, 16, 3, dtype=torch.float64)
    adj = adjacency_matrix(faces, 16).tolil()
    ref = 0.0
    for b in range(2):
        for v in range(16):
            nbrs = adj.rows[v]
            ref += float(((x[b, v] - x[b, nbrs].mean(0)) ** 2).sum())
    got = laplacian_loss(FixedSparseMatrix(lap), x)
    assert got.item() == pytest.approx(ref / 32, rel=1e-12)
    # a plane (affine function of the grid) has zero umbrella Laplacian in the interior only
    assert laplacian_loss(FixedSparseMatrix(lap), torch.zeros(1, 16, 3, dtype=torch.float64)).item() == 0.0


def test_mean_face_expression_targets_match_loop() -> None:
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(10, 5, 3)).astype(np.float32)
    idx = np.array([7, 1, 3, 4, 9, 0])
    keys = np.array(["b", "a", "b", "c", "a", "b"])
    table, group = mean_face_expression_targets(verts, idx, keys, chunk=4)
    mean = verts[idx].astype(np.float64).mean(0)
    for k, name in enumerate(["a", "b", "c"]):
        ref = verts[idx[keys == name]].astype(np.float64).mean(0) - mean
        np.testing.assert_allclose(table[k], ref, atol=1e-6)
    np.testing.assert_array_equal(group, [1, 0, 1, 2, 0, 1])


# -- data pairing --------------------------------------------------------------------------------------
def test_pair_dataset_targets_and_partners(store_path) -> None:
    store = Store.open(store_path)
    train = store.split("default").train
    identity = np.asarray(store.samples.identity)
    verts = np.asarray(store.vertices)
    cfg = VaeGanConfig(neutral_gt=True)
    ds = PairDataset(store.path, train, identity, _expression_targets(store, train, cfg))
    torch.manual_seed(0)
    for k in range(len(ds)):
        item = ds[k]
        i = item["index"]
        neutral = verts[store.neutral_index(identity[i])]
        np.testing.assert_array_equal(item["exp_target"].numpy(), verts[i] - neutral)
        same = [j for j in train if identity[j] == identity[i]]
        other = [j for j in train if identity[j] != identity[i]]
        assert any(np.array_equal(item["same"].numpy(), verts[j]) for j in same)
        assert any(np.array_equal(item["other"].numpy(), verts[j]) for j in other)
    # without neutral GT: the expression's mean face minus the global mean face
    cfg = VaeGanConfig(neutral_gt=False)
    ds = PairDataset(store.path, train, identity, _expression_targets(store, train, cfg), same=False, other=False)
    expr = np.asarray(store.samples.expression)
    item = ds[3]
    i = item["index"]
    ref = verts[train][expr[train] == expr[i]].astype(np.float64).mean(0) - verts[train].astype(np.float64).mean(0)
    np.testing.assert_allclose(item["exp_target"].numpy(), ref, atol=1e-5)
    assert set(item) == {"vertices", "exp_target", "index", "identity"}


def test_neutral_gt_needs_neutral_scans(tmp_path) -> None:
    path = make_store(tmp_path / "noneutral", ids=3, exprs=3, neutrals=False)
    store = Store.open(path)
    with pytest.raises(ValueError, match="has no neutral scan"):
        _expression_targets(store, store.split("default").train, VaeGanConfig(neutral_gt=True))


# -- training ------------------------------------------------------------------------------------------
def test_tiny_training_lowers_loss_and_logs_discriminator_accuracy(trained) -> None:
    run, _ = trained
    pre = _log(run / "pretrain_dis" / "log.csv")
    assert len(pre) == 2 and all(0.0 <= r["train/dis/acc"] <= 1.0 for r in pre)
    rows = _log(run / "log.csv")
    assert len(rows) == 12
    for key in ("train/dis/acc", "train/dis/acc_real", "train/dis/acc_fake", "train/dis/loss", "train/gen/adv",
                "train/gen/kl", "train/gen/neu", "time/samples_per_s"):
        assert all(math.isfinite(r[key]) for r in rows), key
    assert all(0.0 <= r["train/dis/acc"] <= 1.0 for r in rows)
    first = np.mean([r["train/gen/full"] for r in rows[:3]])
    last = np.mean([r["train/gen/full"] for r in rows[-3:]])
    assert last < 0.8 * first
    assert "train/gen/lap" not in rows[0]  # L_lap only without neutral ground truth (Gu §3.2.2)
    assert (run / "model.json").is_file() and (run / "checkpoints" / "last.safetensors").is_file()


def test_save_reload_identical(trained, store_path, tmp_path) -> None:
    run, model = trained
    x = torch.from_numpy(np.array(Store.open(store_path).vertices[:6]))
    model.save(tmp_path / "again")
    again = load_model(tmp_path / "again")
    for m in (model, again):
        assert isinstance(m, VaeGan) and not m.training
    a, b = model.encode(x), again.encode(x)
    assert torch.equal(a.identity, b.identity) and torch.equal(a.expression, b.expression)
    assert torch.equal(model.decode(a), again.decode(b))
    assert torch.equal(model.identity_mesh(a), again.identity_mesh(b))
    assert torch.equal(model.expression_mesh(a), again.expression_mesh(b))
    assert torch.equal(model.discriminate(x, x.flip(0)), again.discriminate(x, x.flip(0)))
    # the interface's shapes and the sum of eq. 3.1
    assert a.identity.shape == (6, 4) and a.expression.shape == (6, 4)
    torch.testing.assert_close(model.decode(a), model.identity_mesh(a) + model.deformation(a))
    torch.testing.assert_close(model.expression_mesh(a) - model.mean_face, model.deformation(a))
    s = model.sample(3, generator=torch.Generator().manual_seed(0))
    assert model.decode(s).shape == (3, 64, 3)


def test_permutation_invariant_encoding_and_raw_point_clouds(trained, store_path) -> None:
    _, model = trained
    x = torch.from_numpy(np.array(Store.open(store_path).vertices[5:9]))
    codes = model.encode(x)
    for seed in range(3):
        perm = torch.randperm(64, generator=torch.Generator().manual_seed(seed))
        permuted = model.encode_points(x[:, perm])
        assert torch.equal(permuted.identity, codes.identity)
        assert torch.equal(permuted.expression, codes.expression)
    single = model.encode_points(x[0, torch.arange(63, -1, -1)])  # (P, 3): one cloud, reversed
    assert torch.equal(single.identity, model.encode(x[:1]).identity)
    errs = point_cloud_errors(model, x.numpy(), num_points=200, seed=0)
    assert set(errs) == {"points", "vertices", "identity_gap"}
    for value in errs.values():
        assert value.shape == (4,) and np.isfinite(value).all() and (value >= 0).all()


def test_applications_on_the_shared_interface(trained, store_path) -> None:
    from facefactor.apps.interpolate import interpolate
    from facefactor.apps.neutralize import neutralize
    from facefactor.apps.transfer import transfer_expression
    from facefactor.metrics.recognition import rank1_identification

    _, model = trained
    store = Store.open(store_path)
    x = torch.from_numpy(np.array(store.vertices[[5, 11]]))  # id1 e0, id2 e1
    codes = model.encode(x)
    with torch.no_grad():
        assert torch.equal(neutralize(model, x), model.identity_mesh(codes))
        swapped = model.decode(codes.with_(expression=codes.expression.flip(0)))
        assert torch.equal(transfer_expression(model, x, x.flip(0)), swapped)
        path = interpolate(model, x[0], x[1], "identity", 3)
        torch.testing.assert_close(path[0], model.decode(codes[:1])[0])
        torch.testing.assert_close(path[-1], model.decode(codes.with_(identity=codes.identity.flip(0))[:1])[0])
    r = rank1_identification(codes.identity.detach().numpy(), ["a", "b"], codes.identity.detach().numpy(), ["a", "b"])
    assert r.accuracy == 1.0  # each code is its own nearest neighbour by cosine similarity


@pytest.mark.parametrize("overrides", [["neutral_gt=false"], ["id_dis=false"], ["neutral_gt=false", "id_dis=false"]])
def test_switches_train(store_path, tmp_path, overrides) -> None:
    from facefactor.workflow import train_run

    run = train_run("vae-gan", store_path, tmp_path / "run", config_yaml=TINY,
                    overrides=["epochs=1", "dis_pretrain_epochs=1", *overrides])
    model = load_model(run)
    id_dis = "id_dis=false" not in overrides
    assert (model.discriminator is not None) == id_dis
    assert (run / "pretrain_dis" / "log.csv").exists() == id_dis
    row = _log(run / "log.csv")[0]
    assert ("train/dis/acc" in row) == id_dis
    assert ("train/gen/lap" in row) == ("neutral_gt=false" in overrides)
    assert model.config["neutral_gt"] == ("neutral_gt=false" not in overrides)
    if not id_dis:
        with pytest.raises(ValueError, match="without the identity discriminator"):
            model.discriminate(model.mean_face[None], model.mean_face[None])


def _untrained_with_a_batch(store_path, n: int):
    """The tiny config without neutral ground truth, a seeded untrained model and a batch of ``n``
    same-identity pairs of the training faces: (store, cfg, model, batch)."""
    store = Store.open(store_path)
    train = store.split("default").train
    cfg = resolve_config(VaeGanConfig, TINY, ["neutral_gt=false"])
    torch.manual_seed(0)
    model = VaeGan.build(store.mean_face(train), store.faces, cfg)
    ds = PairDataset(store.path, train, np.asarray(store.samples.identity),
                     _expression_targets(store, train, cfg), same=True, other=False)
    return store, cfg, model, torch.utils.data.default_collate([ds[k] for k in range(n)])


def test_step_updates_each_network_with_its_optimizer(store_path) -> None:
    from facefactor.train.trainer import StepContext, StepInfo

    store, cfg, model, batch = _untrained_with_a_batch(store_path, 4)
    opts = {"gen": torch.optim.SGD(model.generator_parameters(), lr=0.0),
            "dis": torch.optim.SGD(model.discriminator.parameters(), lr=1e-2)}
    info = StepInfo(epoch=0, epochs=1, batch_index=0, num_batches=1, step=0, batch_size=4, global_batch_size=4)
    gen_before = [p.detach().clone() for p in model.generator_parameters()]
    dis_before = [p.detach().clone() for p in model.discriminator.parameters()]
    step = VaeGanStep(cfg.loss_weights(), FixedSparseMatrix(smoothness_laplacian(store.faces, 64)), id_dis=True)
    logs = step(StepContext(model, opts, info), batch)
    assert all(torch.equal(a, b) for a, b in zip(gen_before, model.generator_parameters()))  # lr 0
    assert any(not torch.equal(a, b) for a, b in zip(dis_before, model.discriminator.parameters()))
    assert {"loss", "dis/acc", "gen/adv", "gen/lap", "gen/neu", "gen/v2v_mm"} <= set(logs)
    weights = cfg.loss_weights()
    assert weights.lambda5 == cfg.lambda5 and resolve_config(VaeGanConfig, TINY).loss_weights().lambda5 == 0.0


def test_errors(trained) -> None:
    _, model = trained
    with pytest.raises(ValueError, match=r"shape \(B, 64, 3\)"):
        model.encode(torch.zeros(2, 63, 3))
    with pytest.raises(ValueError, match=r"shape \(B, P, 3\)"):
        model.encode_points(torch.zeros(2, 0, 3))
    with pytest.raises(TypeError, match="torch.Tensor"):
        model.encode_points(np.zeros((5, 3)))
    codes = model.encode(model.mean_face[None])
    with pytest.raises(ValueError, match=r"identity codes of shape \(B, 4\)"):
        model.decode(codes.with_(identity=torch.zeros(1, 5)))
    with pytest.raises(ValueError, match="codes have no expression"):
        model.decode(codes.with_(expression=None))
    with pytest.raises(ValueError, match="count n >= 0"):
        model.sample(-1)
    with pytest.raises(ValueError, match="batches of at least 2"):
        VaeGanConfig(batch_size=1).validate()
    with pytest.raises(ValueError, match="drop_last=true"):
        VaeGanConfig(drop_last=False).validate()
    with pytest.raises(ValueError, match="exp_target_key"):
        VaeGanConfig(exp_target_key="intensity").validate()
    with pytest.raises(ValueError, match="unknown config key 'lambda6'"):
        resolve_config(VaeGanConfig, TINY, ["lambda6=1"])


def test_samples_stay_in_the_data_bounding_box(trained, store_path) -> None:
    from facefactor.apps.sample import sample_faces
    from facefactor.data import Store
    from facefactor.metrics.generation import samples_outside_box

    _, model = trained
    lo, hi = Store.open(store_path).bounding_box()
    for factor in (None, "identity", "expression"):
        assert not samples_outside_box(sample_faces(model, 32, factor=factor, seed=0), lo, hi).any(), factor


# -- residual=linear, val_by, part_swap ---------------------------------------------------------------


def test_residual_linear_starts_as_the_linear_model_and_early_stopping_keeps_the_best(store_path, tmp_path,
                                                                                   assert_starts_as_linear, avd_of) -> None:
    from facefactor.models.linear import LinearConfig, LinearModel
    from facefactor.models.residual import LinearPrior, offset_rms
    from facefactor.models.vae_gan_train import _HOLDOUT_STREAM
    from facefactor.train import holdout

    store = Store.open(store_path)
    train, test = np.asarray(store.split("default").train), np.asarray(store.split("default").test)
    identity = np.asarray(store.samples.identity)
    cfg = resolve_config(VaeGanConfig, TINY, ["residual=linear", "val_fraction=0.2", "val_by=identity"])
    # val_by=identity: the training's hold-out is one whole identity of the five
    fit, val = holdout(train, 0.2, cfg.seed, _HOLDOUT_STREAM, "vae-gan", groups=identity[train])
    assert set(identity[val]).isdisjoint(identity[fit]) and len(val) == 5
    # the untrained model (posterior means) reconstructs as the linear model of ALL the training
    # faces (facefactor's linear model of the split, not of the four identities left after the
    # hold-out): 5 training neutrals give an identity rank of 4, the expressions a rank of 3
    lin = LinearModel.fit(store.vertices, store.faces, identity, store.samples.is_neutral,
                          LinearConfig(latent_id=4, latent_exp=4), train, truncate_exp=True)
    fresh = VaeGan.build(store.mean_face(train), store.faces, cfg)
    fresh.set_prior(LinearPrior.fit(store.vertices, identity, store.samples.is_neutral, train, 4, 4),
                    offset_rms(store.vertices, train, store.mean_face(train)))
    fresh.eval()
    # measured: at most 9e-6 mm apart, float32 rounding (coordinates up to 60 mm: an ulp is
    # 4e-6 mm) of one least-squares projection computed in two orders; 1e-4 mm is ten times
    # that and a thousandth of the smallest error a wrong unit or normalisation would make
    assert_starts_as_linear(fresh, lin, store, (fit, val, test))
    # the held-out identity is in-sample for that prior (its neutral and expressions lie in the
    # spans fitted): reconstructed to float rounding, where the prior of the four identities left
    # after the hold-out (rank 3, the old fit) misses it
    untrained = avd_of(fresh, store, val)
    old = VaeGan.build(store.mean_face(fit), store.faces, cfg)
    old.set_prior(LinearPrior.fit(store.vertices, identity, store.samples.is_neutral, fit, 4, 4),
                  offset_rms(store.vertices, fit, store.mean_face(fit)))
    assert untrained < 1e-3 and avd_of(old.eval(), store, val) > 0.1
    # training with early stopping on the held-out identity: the best epoch, the untrained one
    # (epoch 0) a candidate, so never worse than the prior there (conservative: a trained epoch is
    # kept only where it beats a prior that has seen these faces)
    model = VaeGan.train_model(store, train, cfg, tmp_path / "run")
    # train_model's prior is that one
    for key, value in fresh.prior.state_dict().items():
        torch.testing.assert_close(model.prior.state_dict()[key], value, rtol=0, atol=1e-9, msg=key)
    torch.testing.assert_close(model.mean_face, fresh.mean_face, rtol=0, atol=0)
    rows = _log(tmp_path / "run" / "log.csv")
    candidates = [untrained] + [r["val/v2v_mm"] for r in rows]
    final = avd_of(model, store, val)
    assert final <= untrained + 1e-6 and final == pytest.approx(min(candidates), rel=1e-4)
    # saved and reloaded (the prior is in the checkpoint), identical; raw clouds cannot have linear codes
    model.save(tmp_path / "saved")
    again = load_model(tmp_path / "saved")
    assert again.config["residual"] == "linear" and again.prior is not None
    x = torch.as_tensor(np.asarray(store.vertices[test]), dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(again.decode(again.encode(x)), model.decode(model.encode(x)))
    with pytest.raises(ValueError, match="registered vertices"):
        again.encode_points(x)
    with pytest.raises(ValueError, match="config residual: expected one of"):
        resolve_config(VaeGanConfig, TINY, ["residual=pca"])
    with pytest.raises(ValueError, match="config val_by"):
        resolve_config(VaeGanConfig, TINY, ["val_by=expression"])


def test_models_saved_before_the_residual_switch_load(trained, store_path, tmp_path) -> None:
    import json
    import shutil

    run, model = trained
    old = tmp_path / "old"
    shutil.copytree(run, old, ignore=shutil.ignore_patterns("pretrain_dis", "checkpoints"))
    doc = json.loads((old / "model.json").read_text())
    del doc["config"]["residual"]
    (old / "model.json").write_text(json.dumps(doc))
    legacy = load_model(old)
    assert legacy.residual == "none" and legacy.prior is None
    x = torch.from_numpy(np.array(Store.open(store_path).vertices[:4]))
    with torch.no_grad():
        assert torch.equal(legacy.decode(legacy.encode(x)), model.decode(model.encode(x)))


@pytest.fixture(scope="module")
def parts_store(tmp_path_factory, one_torch_thread) -> Path:
    """A procedural store with part labels (4 identities, every expression, neutrals)."""
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("vaegan-parts") / "store"
    synthesize(SynthConfig(preset="bu", source="procedural", ids=4, resolution=24), path, progress=lambda m: None)
    return path


def test_part_swap_composites_get_the_labels_of_a_new_identity(parts_store, store_path, tmp_path) -> None:
    from facefactor.data.swap import PartSwapAugment
    from facefactor.models.vae_gan_train import PairSwapCollate
    from facefactor.workflow import train_run

    store = Store.open(parts_store)
    train = np.asarray(store.split("default").train)
    identity, verts = np.asarray(store.samples.identity), np.asarray(store.vertices, dtype=np.float64)
    exp_ids, id_ids = np.asarray(store.expression_ids), np.asarray(store.identity_ids)
    targets = _expression_targets(store, train, VaeGanConfig(neutral_gt=True))
    ds = PairDataset(store.path, train, identity, targets, same=True, other=False)
    torch.manual_seed(0)
    picks = np.random.default_rng(0).choice(len(ds), size=6, replace=False)
    batch = PairSwapCollate(store, train, targets, prob=1.0, seed=4)([ds[int(k)] for k in picks])
    ref = PartSwapAugment.from_store(store, train, prob=1.0, seed=4)  # the same draws
    index, same = batch["index"].numpy(), batch["same_index"].numpy()
    donors = ref.draw(6, indices=index, expressions=exp_ids[index], identities=id_ids[index])
    np.testing.assert_array_equal(batch["part_donor"].numpy(), donors)
    assert (donors >= 0).all() and (batch["identity"] == -1).all()
    for r, (i, j, d) in enumerate(zip(index, same, donors)):
        d_id = ref.pool_identities[d]
        assert d_id != id_ids[i] and ref.pool_expressions[d] == exp_ids[i]  # another person, same expression
        composite = ref.composite(verts[i], ref.pool[d])
        np.testing.assert_allclose(batch["vertices"][r].numpy(), composite, atol=1e-4)
        # D_ID's real partner: the donor identity's face of the partner's expression on the partner
        partner = ref.pool[np.flatnonzero((ref.pool_identities == d_id) & (ref.pool_expressions == exp_ids[j]))[0]]
        np.testing.assert_allclose(batch["same"][r].numpy(), ref.composite(verts[j], partner), atol=1e-4)
        # the expression target: the composite minus the composite identity's neutral
        n_i = verts[store.neutral_index(identity[i])]
        n_d = verts[store.neutral_index(str(identity[train][id_ids[train] == d_id][0]))]
        np.testing.assert_allclose(batch["exp_target"][r].numpy(), composite - ref.composite(n_i, n_d), atol=1e-4)
    # it trains, and a store without part labels is refused
    run = train_run("vae-gan", parts_store, tmp_path / "run", config_yaml=TINY,
                    overrides=["epochs=1", "dis_pretrain_epochs=1", "part_swap=0.2"])
    assert math.isfinite(_log(run / "log.csv")[0]["train/gen/full"])
    with pytest.raises(ValueError, match=r"part_swap=0.5 needs part labels \(regions.npy\)"):
        train_run("vae-gan", store_path, tmp_path / "no", config_yaml=TINY,
                  overrides=["epochs=1", "dis_pretrain_epochs=1", "part_swap=0.5"])


# -- budgets: shorter epochs, the cpu profile's config, the adversarial term's graph -----------------
def test_epoch_sample_draws_uniformly_with_the_seeded_generator() -> None:
    from facefactor.models.vae_gan_train import EpochSample

    data = list(range(5))
    sample = EpochSample(data, 3)
    assert len(sample) == 3
    torch.manual_seed(7)
    first = [sample[k] for k in range(3)]
    torch.manual_seed(7)
    assert [sample[k] for k in range(3)] == first  # the Trainer's seeded stream decides the draws
    counts = np.bincount([EpochSample(data, 1)[0] for _ in range(5000)], minlength=5)
    # uniform: each item 1000 +- 4 sd (sd = sqrt(5000 * 0.2 * 0.8) ~ 28)
    assert counts.sum() == 5000 and np.all(np.abs(counts - 1000) < 4 * 28.3), counts
    with pytest.raises(IndexError, match="item 3 of 3"):
        sample[3]
    with pytest.raises(ValueError, match="EpochSample: expected n >= 1"):
        EpochSample(data, 0)


def test_faces_per_epoch_sets_the_steps_of_each_stage(store_path, tmp_path) -> None:
    from facefactor.workflow import train_run

    # 25 training faces: full epochs of batch 8 (drop_last) have 3 steps; 16 faces per epoch make 2
    run = train_run("vae-gan", store_path, tmp_path / "run", config_yaml=TINY,
                    overrides=["epochs=2", "dis_pretrain_epochs=2", "faces_per_epoch=16",
                               "dis_pretrain_faces_per_epoch=8"])
    assert [r["step"] for r in _log(run / "log.csv")] == [2, 4]
    assert [r["step"] for r in _log(run / "pretrain_dis" / "log.csv")] == [1, 2]
    with pytest.raises(ValueError, match="config faces_per_epoch: 4 faces make no batch of batch_size=8"):
        resolve_config(VaeGanConfig, TINY, ["faces_per_epoch=4"])
    with pytest.raises(ValueError, match="config dis_pretrain_faces_per_epoch: expected >= 0"):
        resolve_config(VaeGanConfig, TINY, ["dis_pretrain_faces_per_epoch=-1"])


def test_cpu_config_is_the_thesis_model_on_a_budget() -> None:
    cpu = resolve_config(VaeGanConfig, TINY.parent / "vae-gan-cpu.yaml")
    gu = VaeGanConfig()
    for name in ("latent_id", "latent_exp", "encoder_point_channels", "encoder_head_channels", "decoder_hidden",
                 "dis_point_channels", "dis_head_channels", "norm", "lambda1", "lambda2", "lambda3", "lambda4",
                 "lambda5", "neutral_gt", "id_dis"):
        assert getattr(cpu, name) == getattr(gu, name), name
    # the budget docs/benchmarks.md states: 3 x 320 faces of joint training, 640 of D_ID pretraining
    assert (cpu.epochs * cpu.faces_per_epoch, cpu.batch_size) == (960, 16)
    assert (cpu.dis_pretrain_epochs * cpu.dis_pretrain_faces_per_epoch, cpu.dis_pretrain_batch_size) == (640, 32)
    assert (cpu.optimizer.name, cpu.optimizer.lr, cpu.optimizer.schedule) == ("adam", 1e-3, "constant")


def test_adversarial_term_without_discriminator_weights_gives_the_same_update(store_path, monkeypatch) -> None:
    import contextlib
    import copy

    import facefactor.models.vae_gan_train as vgt
    from facefactor.train.trainer import StepContext, StepInfo

    store, cfg, model, batch = _untrained_with_a_batch(store_path, 6)
    info = StepInfo(epoch=0, epochs=1, batch_index=0, num_batches=1, step=0, batch_size=6, global_batch_size=6)
    step = VaeGanStep(cfg.loss_weights(), FixedSparseMatrix(smoothness_laplacian(store.faces, 64)), id_dis=True)

    def after_one_step(frozen: bool) -> list[torch.Tensor]:
        monkeypatch.setattr(vgt, "_frozen", vgt._frozen if frozen else (lambda module: contextlib.nullcontext()))
        m = copy.deepcopy(model)
        opts = {"gen": torch.optim.SGD(m.generator_parameters(), lr=0.1),
                "dis": torch.optim.SGD(m.discriminator.parameters(), lr=0.1)}
        torch.manual_seed(1)  # the posterior samples
        step(StepContext(m, opts, info), batch)
        assert all(p.requires_grad for p in m.discriminator.parameters())  # restored
        return [p.detach().clone() for p in m.parameters()]

    # D_ID's weight gradients of the generator's backward were discarded (its optimizer zeroes them)
    for a, b in zip(after_one_step(True), after_one_step(False)):
        assert torch.equal(a, b)
