"""The SAE + conditional GAN of Taherkhani et al. (3DFaceCAM), shape part: losses against naive
references, training via train_run on a tiny procedural store (SAE loss falls, identity
classification above chance, the GAN's fakes carry their conditions), save/reload, sampling,
intensity, action-unit conditioning, Gaussian identity conditions, errors."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import facefactor.models.sae_cgan  # noqa: F401  (registers "sae-cgan")
from facefactor.data import Store
from facefactor.models import load_model
from facefactor.models.base import Codes
from facefactor.models.sae_cgan import SaeCgan, SaeCganConfig
from facefactor.models.sae_cgan_losses import NO_CLASS, discriminator_loss, generator_loss, sae_loss

TINY = Path(__file__).resolve().parents[2] / "configs" / "sae-cgan-tiny.yaml"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def store_path(tmp_path_factory, one_torch_thread) -> Path:
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("sae_cgan") / "store"
    synthesize(SynthConfig(preset="bu", source="procedural", ids=6, resolution=24), path, progress=lambda m: None)
    return path


@pytest.fixture(scope="module")
def run_class(store_path, tmp_path_factory) -> Path:
    from facefactor.workflow import train_run

    return train_run("sae-cgan", store_path, tmp_path_factory.mktemp("sae_cgan") / "run", config_yaml=TINY)


@pytest.fixture(scope="module")
def run_au(store_path, tmp_path_factory) -> Path:
    from facefactor.workflow import train_run

    return train_run("sae-cgan", store_path, tmp_path_factory.mktemp("sae_cgan") / "run_au", config_yaml=TINY,
                     overrides=["condition=au", "z_id=gaussian", "gan_epochs=20"])


def _log(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _train_rows(store: Store, model: SaeCgan) -> np.ndarray:
    names = np.asarray(store.samples.identity).astype(str)
    return np.flatnonzero(np.isin(names, model.identity_names))


# -- losses against naive references ------------------------------------------------------------------
def test_sae_loss_matches_a_naive_sum():
    g = torch.Generator().manual_seed(1)
    recon, target = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    id_logits, exp_logits = torch.randn(4, 3, generator=g), torch.randn(4, 5, generator=g)
    id_class, exp_class = torch.tensor([0, 2, 1, 2]), torch.tensor([4, 0, 1, 3])
    total, logs = sae_loss(recon, target, id_logits, id_class, exp_logits, exp_class, (2.0, 0.5, 3.0))

    def ce(logits, y):
        return float(np.mean([-math.log(math.exp(logits[i][y[i]]) / sum(math.exp(v) for v in logits[i]))
                              for i in range(len(y))]))

    l1 = float(np.mean([abs(a - b) for a, b in zip(recon.ravel().tolist(), target.ravel().tolist())]))
    ref = 2.0 * l1 + 0.5 * ce(id_logits.tolist(), id_class.tolist()) + 3.0 * ce(exp_logits.tolist(), exp_class.tolist())
    assert float(total) == pytest.approx(ref, rel=1e-5)
    assert float(logs["l1"]) == pytest.approx(l1, rel=1e-5)
    # samples of no class (part-swapped composites) are left out of the identity term only
    unknown = torch.tensor([0, NO_CLASS, 1, NO_CLASS])
    _, logs = sae_loss(recon, target, id_logits, unknown, exp_logits, exp_class)
    assert float(logs["id_ce"]) == pytest.approx(ce([id_logits.tolist()[0], id_logits.tolist()[2]], [0, 1]), rel=1e-5)
    assert float(logs["l1"]) == pytest.approx(l1, rel=1e-5)
    _, logs = sae_loss(recon, target, id_logits, torch.full((4,), NO_CLASS), exp_logits, exp_class)
    assert float(logs["id_ce"]) == 0.0 and math.isfinite(float(logs["exp"]))
    # AU vectors: mean squared error
    au_pred, au = torch.randn(4, 2, generator=g), torch.rand(4, 2, generator=g)
    _, logs = sae_loss(recon, target, id_logits, id_class, au_pred, au)
    assert float(logs["exp"]) == pytest.approx(float(((au_pred - au) ** 2).mean()), rel=1e-6)


def test_gan_losses_match_naive_log_likelihoods():
    g = torch.Generator().manual_seed(2)

    def heads():
        return torch.randn(3, generator=g), torch.randn(3, 4, generator=g), torch.randn(3, 2, generator=g)

    real, fake = heads(), heads()
    idc, exc = torch.tensor([0, 3, 1]), torch.tensor([1, 0, 1])

    def nll_sig(x, label):
        return -math.log(1 / (1 + math.exp(-x))) if label else -math.log(1 - 1 / (1 + math.exp(-x)))

    def ce(logits, y):
        return -math.log(math.exp(logits[y]) / sum(math.exp(v) for v in logits))

    d_ref = 0.0
    g_ref = 0.0
    for i in range(3):
        d_ref += nll_sig(float(real[0][i]), 1) + nll_sig(float(fake[0][i]), 0)
        d_ref += 0.7 * (ce(real[1][i].tolist(), int(idc[i])) + ce(fake[1][i].tolist(), int(idc[i]))
                        + ce(real[2][i].tolist(), int(exc[i])) + ce(fake[2][i].tolist(), int(exc[i])))
        g_ref += nll_sig(float(fake[0][i]), 1) + 0.7 * (ce(fake[1][i].tolist(), int(idc[i]))
                                                         + ce(fake[2][i].tolist(), int(exc[i])))
    assert float(discriminator_loss(real, fake, idc, exc, 0.7)) == pytest.approx(d_ref / 3, rel=1e-5)
    assert float(generator_loss(fake, idc, exc, 0.7)) == pytest.approx(g_ref / 3, rel=1e-5)
    # AU targets: mean squared errors weighted by au_weight, the identity terms by class_weight
    au = torch.randn(3, 2, generator=g)
    d_ref, g_ref = 0.0, 0.0
    for i in range(3):
        se_r = sum((float(real[2][i][j]) - float(au[i][j])) ** 2 for j in range(2)) / 2
        se_f = sum((float(fake[2][i][j]) - float(au[i][j])) ** 2 for j in range(2)) / 2
        d_ref += nll_sig(float(real[0][i]), 1) + nll_sig(float(fake[0][i]), 0) + 2.5 * (se_r + se_f)
        d_ref += 0.7 * (ce(real[1][i].tolist(), int(idc[i])) + ce(fake[1][i].tolist(), int(idc[i])))
        g_ref += nll_sig(float(fake[0][i]), 1) + 0.7 * ce(fake[1][i].tolist(), int(idc[i])) + 2.5 * se_f
    assert float(discriminator_loss(real, fake, idc, au, 0.7, au_weight=2.5)) == pytest.approx(d_ref / 3, rel=1e-5)
    assert float(generator_loss(fake, idc, au, 0.7, au_weight=2.5)) == pytest.approx(g_ref / 3, rel=1e-5)


def test_config_rejects_bad_switches():
    with pytest.raises(ValueError, match="z_id"):
        SaeCganConfig(z_id="uniform").validate()
    with pytest.raises(ValueError, match="condition"):
        SaeCganConfig(condition="text").validate()
    with pytest.raises(ValueError, match="latent_exp"):
        SaeCganConfig(latent_exp=0).validate()


# -- training ------------------------------------------------------------------------------------------
def test_sae_loss_falls_and_identity_is_classified(run_class, store_path):
    rows = _log(run_class / "sae" / "log.csv")
    first, last = float(rows[0]["train/loss"]), float(rows[-1]["train/loss"])
    assert last < 0.5 * first
    assert float(rows[-1]["train/l1"]) < float(rows[0]["train/l1"])
    assert (run_class / "gan" / "log.csv").is_file()
    model = load_model(run_class)
    store = Store.open(store_path)
    idx = _train_rows(store, model)
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(np.asarray(store.vertices[idx])))
        id_logits, _ = model.classify(codes)
    truth = torch.tensor([model.identity_names.index(s) for s in np.asarray(store.samples.identity).astype(str)[idx]])
    acc = float((id_logits.argmax(1) == truth).float().mean())
    assert acc > 2.0 / len(model.identity_names)  # chance is 1 / classes
    # the mean reconstruction error is well below the spread of the faces around their mean
    verts = torch.as_tensor(np.asarray(store.vertices[idx]))
    with torch.no_grad():
        err = (model.reconstruct(verts) - verts).norm(dim=-1).mean()
    spread = (verts - model.mean_face).norm(dim=-1).mean()
    assert float(err) < 0.5 * float(spread)


def test_generated_codes_carry_their_conditions(run_class):
    # the SAE's own heads recognise the classes the generators were asked for
    model = load_model(run_class)
    g = torch.Generator().manual_seed(0)
    ids = torch.arange(len(model.identity_names)).repeat(20)
    exps = torch.randint(len(model.expression_names), ids.shape, generator=g)
    with torch.no_grad():
        id_logits, exp_logits = model.classify(model.generate_codes(ids, exps, n=len(ids), generator=g))
    # measured 1.0 and 0.73-0.77 for seeds 0-2; chance is 1/5 and 1/7
    assert float((id_logits.argmax(1) == ids).float().mean()) > 0.8
    assert float((exp_logits.argmax(1) == exps).float().mean()) > 0.45


def test_save_reload_identical(run_class, tmp_path):
    model = load_model(run_class)
    model.save(tmp_path / "again")
    other = load_model(tmp_path / "again")
    x = model.mean_face[None] + torch.randn(3, model.num_vertices, 3, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        a, b = model.encode(x), other.encode(x)
        assert torch.equal(a.identity, b.identity) and torch.equal(a.expression, b.expression)
        assert torch.equal(model.decode(a), other.decode(b))
        assert torch.equal(model.identity_mesh(a), other.identity_mesh(b))
        sa = model.sample(4, torch.Generator().manual_seed(5))
        sb = other.sample(4, torch.Generator().manual_seed(5))
        assert torch.equal(sa.identity, sb.identity) and torch.equal(sa.expression, sb.expression)
    assert other.identity_names == model.identity_names and other.expression_names == model.expression_names


def test_sample_shapes_and_meshes(run_class):
    model = load_model(run_class)
    with torch.no_grad():
        codes = model.sample(5, torch.Generator().manual_seed(0))
        assert codes.identity.shape == (5, 8) and codes.expression.shape == (5, 4)
        assert model.decode(codes).shape == (5, model.num_vertices, 3)
        assert model.sample(0).identity.shape == (0, 8)
        faces = model.generate(0, "HA", intensity=2.0, n=3, generator=torch.Generator().manual_seed(1))
    assert faces.shape == (3, model.num_vertices, 3) and torch.isfinite(faces).all()
    with pytest.raises(ValueError, match="count"):
        model.sample(-1)
    with pytest.raises(ValueError, match="unknown expression"):
        model.generate(0, "LAUGH")
    with pytest.raises(ValueError, match="condition=au"):
        model.condition_au(codes, {"AU12": 1.0})


def test_intensity_and_disentangled_meshes_against_references(run_class):
    model = load_model(run_class)
    codes = model.sample(3, torch.Generator().manual_seed(2))
    n = model.neutral_code
    with torch.no_grad():
        for x in (0.0, 0.5, 2.0):
            scaled = model.scale_expression(codes, x)
            for i in range(3):
                torch.testing.assert_close(scaled.expression[i], n + x * (codes.expression[i] - n))
        per_face = model.scale_expression(codes, torch.tensor([0.0, 1.0, 3.0]))
        torch.testing.assert_close(per_face.expression[0], n)
        torch.testing.assert_close(per_face.expression[1], codes.expression[1])
        zero = model.generate_codes(1, 2, intensity=0.0, n=2)
        torch.testing.assert_close(zero.expression, n.expand(2, -1))
        ident = model.identity_mesh(codes)
        ref = model.decode(Codes(identity=codes.identity, expression=n.expand(3, -1)))
        torch.testing.assert_close(ident, ref)
        expr = model.expression_mesh(codes)
        ref = model.decode(Codes(identity=model.mean_identity_code.expand(3, -1), expression=codes.expression))
        torch.testing.assert_close(expr, ref)
        other = model.sample(1, torch.Generator().manual_seed(9))
        mixed = model.mix_expressions(codes, other, (0.5, 2.0))
        assert torch.equal(mixed.identity, codes.identity)
        for i in range(3):
            torch.testing.assert_close(mixed.expression[i], n + 0.5 * (codes.expression[i] - n)
                                       + 2.0 * (other.expression[0] - n))
        # style transfer: G_exp sees another identity's condition, G_id keeps its own
        g = torch.Generator().manual_seed(6)
        plain = model.generate_codes(0, "HA", n=2, generator=torch.Generator().manual_seed(6))
        styled = model.generate_codes(0, "HA", n=2, generator=g, style_identity=1)
        same = model.generate_codes(0, "HA", n=2, generator=torch.Generator().manual_seed(6), style_identity=0)
        assert torch.equal(styled.identity, plain.identity) and not torch.equal(styled.expression, plain.expression)
        assert torch.equal(same.expression, plain.expression)
    assert model.config["neutral_from"] == "neutral"  # the bu preset has neutral scans


def test_neutral_code_is_the_mean_code_of_training_neutrals(run_class, store_path):
    model = load_model(run_class)
    store = Store.open(store_path)
    idx = _train_rows(store, model)
    idx = idx[np.asarray(store.samples.is_neutral)[idx]]
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(np.asarray(store.vertices[idx])))
    torch.testing.assert_close(model.neutral_code, codes.expression.mean(0), rtol=1e-5, atol=1e-5)


def test_action_unit_condition_and_gaussian_identities(run_au, store_path):
    model = load_model(run_au)
    assert model.condition == "au" and model.z_id == "gaussian"
    store = Store.open(store_path)
    cols = store.label_columns("au")
    assert model.au_columns == cols
    # Gaussian identity conditions: a fixed draw per class, not one-hot
    assert model.id_table.shape == (len(model.identity_names), 8)
    assert not torch.equal(model.id_table, torch.eye(*model.id_table.shape))
    v = model.au_vector({"AU12": 1.0, "AU6": 0.5})
    ref = torch.zeros(len(cols))
    for name, w in (("mouthSmile_L", 1.0), ("mouthSmile_R", 1.0), ("cheekSquint_L", 0.5), ("cheekSquint_R", 0.5)):
        ref[cols.index(name)] = w
    assert torch.equal(v, ref)
    with pytest.raises(ValueError, match="AU99"):
        model.au_vector({"AU99": 1.0})
    rows = _train_rows(store, model)[:4]
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(np.asarray(store.vertices[rows])))
        smile = model.condition_au(codes, {"AU12": 1.0})
        assert torch.equal(smile.identity, codes.identity) and smile.expression.shape == codes.expression.shape
        assert model.decode(smile).shape == (4, model.num_vertices, 3)
        faces = model.generate(0, {"AU27": 1.0}, n=2, generator=torch.Generator().manual_seed(0))
        assert faces.shape == (2, model.num_vertices, 3) and torch.isfinite(faces).all()
        # AU vector by tensor, and by class (its mean training AU vector)
        same = model.generate_codes(0, v, n=2, generator=torch.Generator().manual_seed(4))
        again = model.generate_codes(0, {"AU12": 1.0, "AU6": 0.5}, n=2, generator=torch.Generator().manual_seed(4))
        assert torch.equal(same.expression, again.expression)
        assert model.sample(3, torch.Generator().manual_seed(0)).expression.shape == (3, 4)
    labels = np.asarray(store.labels("au"))
    exp_names = np.asarray(store.samples.expression).astype(str)
    all_rows = _train_rows(store, model)
    k = model.expression_names.index("HA")
    np.testing.assert_allclose(model.au_class_mean[k].numpy(),
                               labels[all_rows[exp_names[all_rows] == "HA"]].mean(0), rtol=1e-5, atol=1e-6)


def test_au_standardisation_buffers_saved_and_legacy_load(run_au, store_path, tmp_path):
    from safetensors.torch import load_file, save_file

    model = load_model(run_au)
    store = Store.open(store_path)
    labels = np.asarray(store.labels("au"), dtype=np.float64)[_train_rows(store, model)]
    k = len(model.au_columns)
    mean = [sum(labels[:, j]) / len(labels) for j in range(k)]
    std = [math.sqrt(sum((x - mean[j]) ** 2 for x in labels[:, j]) / len(labels)) for j in range(k)]
    std = [s if s > 1e-6 else 1.0 for s in std]  # a column constant in training: std 1
    np.testing.assert_allclose(model.au_mean.numpy(), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(model.au_std.numpy(), std, rtol=1e-5, atol=1e-6)
    assert 1.0 in std and min(std) < 0.5  # the store has unused columns and sparse used ones
    # a model saved before the buffers existed loads unstandardised (mean 0, std 1), as it was trained
    import shutil

    old = tmp_path / "old"
    shutil.copytree(run_au, old, ignore=shutil.ignore_patterns("sae", "gan"))
    state = load_file(str(old / "model.safetensors"))
    save_file({n: t for n, t in state.items() if n not in ("au_mean", "au_std")}, str(old / "model.safetensors"))
    legacy = load_model(old)
    assert torch.equal(legacy.au_mean, torch.zeros(k)) and torch.equal(legacy.au_std, torch.ones(k))
    assert torch.equal(legacy.gen_exp.out.weight, model.gen_exp.out.weight)


def test_generator_follows_the_action_units(run_au, store_path):
    """With the true AU vectors of the training samples, the generated face moves from the one
    generated for zero AUs (the neutral's vector) by a clear part of how far the true face moves
    from its neutral: before the AU standardisation it moved by < 1% of it (0.007 of 1.17 mm)."""
    model = load_model(run_au)
    store = Store.open(store_path)
    ident = np.asarray(store.samples.identity).astype(str)
    neutral = np.asarray(store.samples.is_neutral, dtype=bool)
    rows = np.flatnonzero(np.isin(ident, model.identity_names) & ~neutral)
    neu_rows = np.array([int(store.neutral_index(i)) for i in ident[rows]])
    verts = np.asarray(store.vertices, dtype=np.float32)
    true = np.linalg.norm(verts[rows] - verts[neu_rows], axis=-1).mean()
    au = torch.as_tensor(np.asarray(store.labels("au"), dtype=np.float32)[rows])
    zero = torch.zeros_like(au)
    with torch.no_grad():
        c_id = model.id_table[torch.as_tensor([model.identity_names.index(i) for i in ident[rows]])]
        noise = torch.randn(len(rows), model.noise_dim, generator=torch.Generator().manual_seed(0))

        def gen(a):
            return model.decode(model.destandardize(model.generate_std(noise, c_id, a)))

        moved = float((gen(au) - gen(zero)).norm(dim=-1).mean())
        codes = model.encode(torch.as_tensor(verts[neu_rows]))
        moved_cond = float((model.decode(model.condition_au(codes, au))
                            - model.decode(model.condition_au(codes, zero))).norm(dim=-1).mean())
    assert moved > 0.1 * true, (moved, true)
    assert moved_cond > 0.1 * true, (moved_cond, true)


def test_build_errors():
    mean, faces = np.zeros((3, 3)), np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="'au' label"):
        SaeCgan.build(mean, faces, 1.0, ["a", "b"], ["NE"], SaeCganConfig(condition="au"))
    with pytest.raises(ValueError, match="mean face"):
        SaeCgan.build(np.zeros(3), faces, 1.0, ["a"], ["NE"])
    with pytest.raises(ValueError, match="offset_scale"):
        SaeCgan.build(mean, faces, 0.0, ["a"], ["NE"])
    model = SaeCgan.build(mean + np.arange(3)[:, None], faces, 1.0, ["a", "b"], ["NE", "HA"],
                          SaeCganConfig(latent_id=2, latent_exp=2, encoder_hidden=[4], decoder_hidden=[4]))
    with torch.no_grad():  # the zero output layer: an untrained model gives the mean face
        torch.testing.assert_close(model.reconstruct(torch.randn(2, 3, 3)), model.mean_face.expand(2, -1, -1))
    with pytest.raises(ValueError, match=r"\(B, 3, 3\)"):
        model.encode(torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match="expression codes of shape"):
        model.decode(Codes(identity=torch.zeros(1, 2), expression=torch.zeros(1, 3)))


def test_cli_sample_with_identity_and_expression(run_class, tmp_path, capsys):
    from facefactor.cli.main import main
    from facefactor.io import read_mesh
    from facefactor.models import load_model

    model = load_model(run_class)
    ident, expr = model.identity_names[1], model.expression_names[2]
    out = tmp_path / "gen"
    assert main(["sample", str(run_class), "-n", "2", "--identity", ident, "--expression", expr,
                 "--intensity", "0.5", "--out", str(out)]) == 0
    meshes = sorted(out.glob("sample_*.obj"))
    assert len(meshes) == 2
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        want = model.generate(ident, expr, 0.5, 2, g).double().numpy()
    np.testing.assert_allclose(read_mesh(meshes[0]).vertices, want[0], atol=1e-4)
    assert main(["sample", str(run_class), "-n", "1", "--expression", expr, "--out", str(tmp_path / "x")]) == 1
    assert "--expression needs --identity" in capsys.readouterr().err


def test_samples_stay_in_the_data_bounding_box(run_class, store_path) -> None:
    from facefactor.apps.sample import sample_faces
    from facefactor.data import Store
    from facefactor.metrics.generation import samples_outside_box

    model = load_model(run_class)
    lo, hi = Store.open(store_path).bounding_box()
    factors = (None, "identity", "expression") if model.supports("disentangle") else (None,)
    for factor in factors:
        assert not samples_outside_box(sample_faces(model, 32, factor=factor, seed=0), lo, hi).any(), factor


# -- residual=linear, val_by, part_swap ---------------------------------------------------------------


def test_residual_linear_starts_as_the_linear_model_and_early_stopping_keeps_the_best(store_path, run_class,
                                                                                      tmp_path, assert_starts_as_linear,
                                                                                      avd_of):
    import json
    import shutil

    from facefactor.config import resolve_config
    from facefactor.models.linear import LinearConfig, LinearModel
    from facefactor.models.residual import LinearPrior, offset_rms
    from facefactor.models.sae_cgan_train import _HOLDOUT_STREAM
    from facefactor.train import holdout

    store = Store.open(store_path)
    train, test = np.sort(store.split("default").train), np.asarray(store.split("default").test)
    identity = np.asarray(store.samples.identity)
    cfg = resolve_config(SaeCganConfig, TINY, ["residual=linear", "val_fraction=0.2", "val_by=identity",
                                                "epochs=4", "gan_epochs=2"])
    fit, val = holdout(train, 0.2, cfg.seed, _HOLDOUT_STREAM, "sae-cgan", groups=identity[train])
    assert set(identity[val]).isdisjoint(identity[fit]) and len(np.unique(identity[val])) == 1
    n_train = len(np.unique(identity[train]))
    # the untrained SAE reconstructs as the linear model of ALL the training faces (identity rank
    # n_train - 1), the held-out identity of the early stopping included
    lin = LinearModel.fit(store.vertices, store.faces, identity, store.samples.is_neutral,
                          LinearConfig(latent_id=min(cfg.latent_id, n_train - 1), latent_exp=cfg.latent_exp), train,
                          truncate_exp=True)
    mean = store.mean_face(fit)
    fresh = SaeCgan.build(mean, store.faces, offset_rms(store.vertices, fit, mean),
                          sorted(set(identity[fit].astype(str))), sorted(set(np.asarray(store.samples.expression)
                                                                                .astype(str)[fit])), cfg)
    prior = LinearPrior.fit(store.vertices, identity, store.samples.is_neutral, train, cfg.latent_id, cfg.latent_exp)
    fresh.set_prior(prior)
    # measured: at most 1.5e-5 mm apart, float32 rounding of one least-squares projection
    # computed in two orders (two ulps of a 94 mm coordinate); 1e-4 mm is seven times that,
    # far below what a wrong offset_scale or mean would make
    assert_starts_as_linear(fresh, lin, store, (fit, val, test))
    untrained = avd_of(fresh, store, val)
    model = SaeCgan.train_model(store, train, cfg, tmp_path / "run")
    for name, buf in prior.named_buffers():  # train_model's prior is that one
        torch.testing.assert_close(model.prior.get_buffer(name), buf, rtol=0, atol=1e-9)
    rows = _log(tmp_path / "run" / "sae" / "log.csv")
    # early stopping on the held-out identity, the untrained SAE (epoch 0) a candidate: the SAE the
    # cGAN learnt from is the best of them, never worse than the linear model there
    candidates = [untrained] + [float(r["val/v2v_mm"]) for r in rows]
    final = avd_of(model, store, val)
    assert final <= untrained + 1e-6 and final == pytest.approx(min(candidates), rel=1e-4)
    assert model.identity_names == sorted(set(identity[fit].astype(str)))  # held-out identities: no class
    # saved, reloaded (the prior is in the checkpoint) identical; a model.json of before the switch loads
    model.save(tmp_path / "saved")
    again = load_model(tmp_path / "saved")
    x = torch.as_tensor(np.asarray(store.vertices[test]), dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(again.decode(again.encode(x)), model.decode(model.encode(x)))
    plain = load_model(run_class)
    old = tmp_path / "old"
    shutil.copytree(run_class, old, ignore=shutil.ignore_patterns("sae", "gan"))
    doc = json.loads((old / "model.json").read_text())
    del doc["config"]["residual"]
    (old / "model.json").write_text(json.dumps(doc))
    legacy = load_model(old)
    assert legacy.residual == "none" and legacy.prior is None
    with torch.no_grad():
        assert torch.equal(legacy.decode(legacy.encode(x)), plain.decode(plain.encode(x)))
    with pytest.raises(ValueError, match="config residual: expected one of"):
        resolve_config(SaeCganConfig, TINY, ["residual=pca"])


def test_class_grad_heads_trains_the_heads_and_leaves_the_codes_to_the_reconstruction(store_path, tmp_path):
    # class_grad=heads (not in the paper): the class terms reach the heads only, so the encoders and
    # the decoder train exactly as with id_weight=exp_weight=0 while the heads still learn
    from facefactor.config import resolve_config

    with pytest.raises(ValueError, match="config class_grad: expected one of"):
        resolve_config(SaeCganConfig, TINY, ["class_grad=encoders"])
    store = Store.open(store_path)
    train = np.sort(store.split("default").train)
    base = ["residual=linear", "epochs=2", "gan_epochs=1"]
    # the networks' initial weights come from the global RNG at build time: the same for both
    torch.manual_seed(0)
    heads = SaeCgan.train_model(store, train, resolve_config(SaeCganConfig, TINY, base + ["class_grad=heads"]),
                                tmp_path / "heads")
    torch.manual_seed(0)
    plain = SaeCgan.train_model(store, train, resolve_config(SaeCganConfig, TINY, base + ["id_weight=0",
                                                                                          "exp_weight=0"]),
                                tmp_path / "plain")
    x = torch.as_tensor(np.asarray(store.vertices[train]), dtype=torch.float32)
    with torch.no_grad():
        same = heads.decode(heads.encode(x))
        assert torch.equal(same, plain.decode(plain.encode(x)))
        for name, p in heads.id_head.named_parameters():
            assert not torch.equal(p, dict(plain.id_head.named_parameters())[name])  # the heads learnt
    acc = [float(r["train/id_acc"]) for r in _log(tmp_path / "heads" / "sae" / "log.csv")]
    assert acc[-1] > acc[0], acc


# every face a composite (another identity's nose, eyes and mouth), or carried onto a new identity
# by deformation transfer: no training class, so no identity term
@pytest.mark.parametrize("override", ["part_swap=1.0", "new_ids=1.0"])
def test_faces_of_no_training_identity_are_left_out_of_the_identity_term(store_path, tmp_path, override):
    from facefactor.workflow import train_run

    run = train_run("sae-cgan", store_path, tmp_path / "run", config_yaml=TINY,
                    overrides=["epochs=2", "gan_epochs=1", override])
    rows = _log(run / "sae" / "log.csv")
    assert all(float(r["train/id_ce"]) == 0.0 and float(r["train/id_acc"]) == 0.0 for r in rows)
    assert all(math.isfinite(float(r["train/l1"])) and float(r["train/exp"]) > 0 for r in rows)


def test_part_swap_must_be_a_probability():
    with pytest.raises(ValueError, match="config part_swap: expected a probability"):
        SaeCganConfig(part_swap=2.0).validate()


def test_initial_weights_are_a_function_of_the_seed_alone(store_path, tmp_path):
    import torch

    from facefactor.config import resolve_config

    # two trainings in one process, the global stream moved in between: the same model
    store = Store.open(store_path)
    cfg = resolve_config(SaeCganConfig, TINY, ["epochs=1", "gan_epochs=1"])
    runs = []
    for k in range(2):
        torch.rand(17 + k)
        runs.append(SaeCgan.train_model(store, store.split("default").train, cfg, tmp_path / f"r{k}"))
    a, b = (r.state_dict() for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)
