"""DR-VAE's recipe switches: residual=linear, the validation hold-out (val_fraction / val_by) with
per-phase early stopping, and part_swap."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from facefactor.models import load_model
from facefactor.models.dr_vae import DRVAE
from facefactor.models.dr_vae_train import PartSwapFeatures, prepare_training_data
from facefactor.models.linear import LinearConfig, LinearModel
from facefactor.train import holdout
from .test_dr_vae import _tiny, store  # noqa: F401  (the module's store fixture)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

_UNTRAINED = dict(epochs_id=0, epochs_exp=0, epochs_fusion=0, epochs_joint=0)


def _fused(model, x):
    """The model's (normalised) face features of faces x, posterior means."""
    f = model.features(x)
    o_id, o_exp = model.branch("id", f, x), model.branch("exp", f, x)
    return model.fuse_outputs(o_id, o_exp)


def _euclidean_linear(store, rows, latent_id, latent_exp):
    """facefactor's Euclidean linear id + exp model fitted on the vertices of ``rows``."""
    return LinearModel.train_model(store, rows, LinearConfig(latent_id=latent_id, latent_exp=latent_exp), None)


def test_untrained_linear_residual_is_the_euclidean_linear_model(store, tmp_path,  # noqa: F811
                                                                 assert_starts_as_linear) -> None:
    split = store.split("default")
    train, test = np.asarray(split.train), np.asarray(split.test)
    # a validation hold-out of whole identities: the prior is still fitted on every training identity
    over = dict(residual="linear", val_fraction=0.25, val_by="identity", dr_gao_weight=1.0)
    model = DRVAE.train_model(store, train, _tiny(**over, **_UNTRAINED), tmp_path / "run").eval()
    n_ids = len(np.unique(store.samples.identity[train]))
    lin = _euclidean_linear(store, train, n_ids - 1, 3)  # latent_id 4 = the rank of 5 identities
    fit, val = holdout(train, 0.25, 0, 0xD7AE, "dr-vae", groups=store.samples.identity[train])
    # faces, identity meshes and expression meshes of training, held-out and test identities
    assert_starts_as_linear(model, lin, store, [fit, val, test], atol=1e-4)
    x = torch.from_numpy(np.asarray(store.vertices[np.r_[val, test]], dtype=np.float32))
    with torch.no_grad():
        codes, want = model.encode(x), lin.encode(x)
        for part in ("identity_mesh", "expression_mesh"):
            torch.testing.assert_close(getattr(model, part)(codes), getattr(lin, part)(want).float(), rtol=0, atol=1e-4)
        # the DR round trip of a linear face is not exact at this weight of Gao's regulariser
        # (what zero residual would lose without the bypass of the inverse): measured 0.09 mm
        face = model.linear_mesh("face", codes.identity, codes.expression)
        trip = model.vertices_from_features(model._mesh_features(face).double(), face.mean(dim=1))
        assert float((trip - face).norm(dim=-1).mean()) > 1e-2
        # a fit on the fitting identities alone would differ on the held-out ones
        part = _euclidean_linear(store, fit, len(np.unique(store.samples.identity[fit])) - 1, 3)
        v = torch.from_numpy(np.asarray(store.vertices[val], dtype=np.float32))
        assert float((model.reconstruct(v) - part.reconstruct(v).float()).norm(dim=-1).max()) > 1e-2
    # the paper's model is not the linear one (its networks start at random)
    paper = DRVAE.train_model(store, train, _tiny(**_UNTRAINED), tmp_path / "paper").eval()
    with torch.no_grad():
        assert float((paper.reconstruct(x) - lin.reconstruct(x).float()).norm(dim=-1).max()) > 1e-1
    # the prior is part of the checkpoint: a reload (from model.json + safetensors) is the same model
    model.save(tmp_path / "saved")
    loaded = load_model(tmp_path / "saved")
    assert loaded.config["residual"] == "linear" and loaded.linear_prior is not None
    with torch.no_grad():
        assert torch.equal(loaded.reconstruct(x), model.reconstruct(x))
    with pytest.raises(ValueError, match="config residual: expected one of \\['none', 'linear'\\]"):
        _tiny(residual="pca")
    # the same for the "w/o DR" ablation (features are coordinates: no DR inverse to bypass)
    euc = DRVAE.train_model(store, train, _tiny(**over, **_UNTRAINED, representation="euclidean"), tmp_path / "e")
    assert_starts_as_linear(euc.eval(), lin, store, [val, test], atol=1e-4)
    # a checkpoint of the former DR-space prior is refused by name
    old = dict(loaded.config)
    old.pop("residual_space")
    with pytest.raises(ValueError, match="residual=linear with a linear model of DR features"):
        DRVAE(old)


def test_linear_features_are_exact_with_the_mean_face_jacobian_as_gradient(store, tmp_path) -> None:  # noqa: F811
    from facefactor.geometry.dr import dr_features_torch

    train = np.asarray(store.split("default").train)
    model = DRVAE.train_model(store, train, _tiny(residual="linear", **_UNTRAINED), tmp_path / "run").eval()
    x = torch.from_numpy(np.asarray(store.vertices[train[:6]], dtype=np.float64))
    zi, ze = (c.double() for c in model.linear_codes(x))

    def exact(kind, a, b):  # the differentiable DR of the linear mesh, normalised
        return model.normalize(dr_features_torch(model.solver, model.linear_mesh(kind, a, b)))

    for kind in ("face", "id", "exp"):  # the values: the compiled kernel's, to float32 rounding
        torch.testing.assert_close(model._linear_features(kind, zi, ze).double(), exact(kind, zi, ze),
                                   rtol=0, atol=1e-5)
    # the gradient at the mean face (zero codes) is the true one (central differences: O(step^2))
    z0 = torch.zeros(1, model.latent_id, dtype=torch.float64, requires_grad=True)
    e0 = torch.zeros(1, model.latent_exp, dtype=torch.float64)
    w = torch.randn(1, model.num_vertices, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    got = torch.autograd.grad((model._linear_features("face", z0, e0).double() * w).sum(), z0)[0]
    want = torch.autograd.grad((exact("face", z0, e0) * w).sum(), z0)[0]
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-4 * float(want.abs().max()))
    assert float(want.abs().max()) > 1e-2  # a real gradient
    # mean_feature: the linear model's mean face's features (eq. 5's target for this model)
    torch.testing.assert_close(model.mean_feature.double(), exact("id", z0.detach(), None)[0], rtol=0, atol=1e-5)


def test_identity_early_stopping_keeps_the_untrained_model_as_a_candidate(store, tmp_path) -> None:  # noqa: F811
    train = np.asarray(store.split("default").train)
    over = dict(residual="linear", val_fraction=0.25, val_by="identity")
    fit, val = holdout(train, 0.25, 0, 0xD7AE, "dr-vae", groups=store.samples.identity[train])
    assert set(store.samples.identity[val]).isdisjoint(store.samples.identity[fit]) and len(val) == 4
    untrained = DRVAE.train_model(store, train, _tiny(**over, **_UNTRAINED), tmp_path / "u").eval()
    trained = DRVAE.train_model(store, train, _tiny(**over, epochs=2), tmp_path / "t").eval()
    x = torch.from_numpy(np.asarray(store.vertices[val], dtype=np.float32))

    def held_out_error(model):  # E_avd of the held-out identity's faces (the model's own centroid)
        with torch.no_grad():
            return float((model.reconstruct(x) - x).norm(dim=-1).mean())

    e0, e1 = held_out_error(untrained), held_out_error(trained)
    assert e1 <= e0 + 1e-6, (e1, e0)
    # a trained residual model's checkpoint reproduces its decode (and its other meshes)
    trained.save(tmp_path / "saved")
    loaded = load_model(tmp_path / "saved")
    with torch.no_grad():
        codes = trained.encode(x)
        for part in ("decode", "identity_mesh", "expression_mesh"):
            assert torch.equal(getattr(loaded, part)(codes), getattr(trained, part)(codes))
    info = json.loads((tmp_path / "t" / "dr_vae_data.json").read_text())
    assert info["num_val"] == len(val) and set(info["best_epoch"]) == {"id", "exp", "fusion", "joint"}
    # each phase validated its starting model as epoch 0 and kept its best; the next phase started
    # from that best: its epoch 0 is the previous phase's best value
    starts, bests = [], []
    for k, phase in enumerate(("id", "exp", "fusion", "joint")):
        state = json.loads((tmp_path / "t" / "phases" / f"{k + 1}-{phase}" / "checkpoints" / "last.json"
                            ).read_text())["state"]
        assert state["best"]["metric"] == "val/e_avd" and state["best"]["epoch"] == info["best_epoch"][phase]
        starts.append(state["start"]["val/e_avd"])
        bests.append(state["best"]["value"])
    assert starts[0] == pytest.approx(e0, rel=1e-4)
    assert all(b <= s for b, s in zip(bests, starts))
    np.testing.assert_allclose(starts[1:], bests[:-1], rtol=1e-5)
    assert bests[-1] == pytest.approx(e1, rel=1e-4)


def test_validation_rows_use_the_training_normalisation_and_targets(store) -> None:  # noqa: F811
    train = np.asarray(store.split("default").train)
    fit, val = holdout(train, 0.25, 0, 0xD7AE, "dr-vae", groups=store.samples.identity[train])
    cfg = _tiny(augment=3)
    data = prepare_training_data(store, fit, cfg, val_indices=val)
    plain = prepare_training_data(store, fit, cfg)
    n, a = data.num_real, data.num_augmented
    # nothing about the validation rows enters the training rows, the reference or the scaling
    np.testing.assert_array_equal(data.features[:n + a], plain.features)
    np.testing.assert_array_equal(data.center, plain.center)
    assert data.num_val == len(val) and list(data.val_rows) == list(range(n + a, n + a + len(val)))
    from facefactor.geometry.dr import DRSolver

    solver = DRSolver(data.ref_verts, store.faces)
    verts = np.asarray(store.vertices[val], dtype=np.float64)
    want = (solver.features(verts) - data.center) / data.scale
    np.testing.assert_allclose(data.features[data.val_rows], want, atol=2e-4)
    np.testing.assert_allclose(data.val_verts, verts, atol=1e-4)
    # identity mesh: the held-out identity's own neutral; expression mesh: the training mean of its label
    neutral = data.val_rows[store.samples.is_neutral[val]]
    assert (data.id_row[data.val_rows] == neutral[0]).all()
    labels = np.unique(store.samples.expression[fit].astype(str))
    np.testing.assert_array_equal(data.exp_row[data.val_rows],
                                  np.searchsorted(labels, store.samples.expression[val].astype(str)))
    # residual targets: DR relative to the held-out identity's own neutral
    res = prepare_training_data(store, fit, _tiny(augment=0, exp_target="residual"), val_indices=val)
    own = DRSolver(verts[store.samples.is_neutral[val]][0], store.faces)
    got = res.exp_features[res.exp_row[res.val_rows]] * res.scale + res.center
    np.testing.assert_allclose(got, own.features(verts), atol=1e-4)
    with pytest.raises(ValueError, match="config val_by: expected 'sample' or 'identity'"):
        _tiny(val_by="face")
    with pytest.raises(ValueError, match="config val_fraction: expected a value in"):
        _tiny(val_fraction=1.0)


def test_augmentation_keeps_working_with_the_linear_residual(store, tmp_path) -> None:  # noqa: F811
    from facefactor.models.dr_vae_losses import phase_loss

    train = np.asarray(store.split("default").train)
    over = dict(residual="linear", augment=6, epochs_exp=0, epochs_fusion=0, epochs_joint=0)
    untrained = DRVAE.train_model(store, train, _tiny(**over, epochs_id=0), tmp_path / "u").eval()
    # (Adam's first steps on the zero-initialised layers overshoot: 4 epochs at 3e-3 end above the
    # start, measured 0.0127 vs 0.0109; 12 at 1e-3 end at 0.0090)
    model = DRVAE.train_model(store, train, _tiny(**over, epochs=12, **{"optimizer.lr": 1e-3}),
                              tmp_path / "run").eval()
    info = json.loads((tmp_path / "run" / "dr_vae_data.json").read_text())
    assert info["num_augmented"] == 6
    data = prepare_training_data(store, train, _tiny(**over))
    rows = np.arange(data.num_real, data.num_real + data.num_augmented)
    aug, aug_verts = torch.from_numpy(data.features[rows]), torch.from_numpy(data.verts[rows])
    batch = {"x": aug, "id": aug, "verts": aug_verts}  # an augmented neutral is its own identity mesh
    loss = phase_loss("id", _tiny().loss_weights())
    with torch.no_grad():
        # the rows keep each augmented neutral's vertices (the linear codes are of vertices)
        np.testing.assert_allclose(untrained.features(aug_verts).numpy(), aug.numpy(), atol=2e-4)
        # untrained, the identity branch gives the DR features of the linear identity mesh of an
        # augmented neutral (its projection on the identity basis); the identity phase, over the
        # real and the augmented rows, learnt some of what that projection misses
        z = untrained.linear_codes(aug_verts)[0]
        lin = untrained.features(untrained.linear_mesh("id", z_id=z).float())
        assert torch.allclose(untrained.branch("id", aug, aug_verts).g, lin, atol=1e-4)
        before, after = loss(untrained, batch, None)[1]["l1"], loss(model, batch, None)[1]["l1"]
    assert after < 0.9 * before, (after, before)


@pytest.fixture(scope="module")
def proc(tmp_path_factory):
    """A procedural fw store with part labels: 3 training identities x 4 expressions of it."""
    from facefactor.data import Store
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("drvae-proc") / "proc"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=4, resolution=24), path)
    st = Store.open(path)
    train = np.asarray(st.split("default").train)
    keep = np.isin(st.samples.expression[train], np.unique(st.samples.expression[train[st.samples.is_neutral[train]]]))
    names = sorted(set(st.samples.expression[train]) - set(st.samples.expression[train][keep]))[:3]
    return st, train[keep | np.isin(st.samples.expression[train], names)]


def test_part_swap_builds_composites_on_vertices_before_the_dr_features(store, proc, tmp_path) -> None:  # noqa: F811
    from facefactor.data.swap import PartSwapAugment
    from facefactor.geometry.dr import DRSolver

    with pytest.raises(ValueError, match=r"part_swap=0.5 needs part labels \(regions.npy\)"):
        DRVAE.train_model(store, store.split("default").train, _tiny(part_swap=0.5), tmp_path / "no")
    with pytest.raises(ValueError, match="config part_swap: expected a probability"):
        _tiny(part_swap=1.5)
    proc, train = proc
    cfg = _tiny(augment=2, part_swap=1.0, residual="linear")  # residual=linear: the rows keep their faces
    data = prepare_training_data(proc, train, cfg)
    solver = DRSolver(data.ref_verts, proc.faces)
    collate = PartSwapFeatures(proc, data, solver, cfg)
    ds = data.dataset(np.arange(data.num_real + data.num_augmented))
    rows = [0, 5, data.num_real + 1]  # two real faces and an augmented neutral
    batch = collate([ds[r] for r in rows])
    # the same draws, independently: a donor of the same expression and another identity
    sample = data.sample_index[rows[:2]]
    donors = PartSwapAugment.from_store(proc, data.sample_index, prob=1.0, seed=cfg.seed).draw(
        2, indices=sample, expressions=np.asarray(proc.expression_ids)[sample],
        identities=np.asarray(proc.identity_ids)[sample])
    sw = collate.augment.swapper
    for k, (s, d) in enumerate(zip(sample, donors)):
        donor = data.sample_index[d]
        assert proc.samples.expression[donor] == proc.samples.expression[s]
        assert proc.samples.identity[donor] != proc.samples.identity[s]
        comp = sw.swap(np.asarray(proc.vertices[donor], dtype=np.float64), np.asarray(proc.vertices[s],
                                                                                       dtype=np.float64))
        neutral = sw.swap(np.asarray(proc.vertices[data.sample_index[data.id_row[d]]], dtype=np.float64),
                          np.asarray(proc.vertices[data.sample_index[data.id_row[rows[k]]]], dtype=np.float64))
        for key, mesh in (("x", comp), ("id", neutral)):
            want = (solver.features(mesh[None])[0] - data.center) / data.scale
            np.testing.assert_allclose(batch[key][k].numpy(), want, atol=1e-5)
        assert float((batch["x"][k] - ds[rows[k]]["x"]).abs().max()) > 1e-2  # it did change
        np.testing.assert_allclose(batch["verts"][k].numpy(), comp, atol=1e-4)  # the composite's vertices
        torch.testing.assert_close(batch["exp"][k], ds[rows[k]]["exp"])  # same label: same mean target
    for key in ("x", "id", "exp", "verts"):  # the augmented neutral passes unchanged
        torch.testing.assert_close(batch[key][2], ds[rows[2]][key])


def test_part_swap_training_is_seeded(proc, tmp_path) -> None:
    proc, train = proc
    cfg = dict(epochs=1, augment=0, epochs_exp=0, epochs_fusion=0, epochs_joint=0)
    plain = DRVAE.train_model(proc, train, _tiny(**cfg), tmp_path / "plain").state_dict()
    swapped = [DRVAE.train_model(proc, train, _tiny(part_swap=1.0, **cfg), tmp_path / f"s{i}").state_dict()
               for i in (0, 1)]
    gap = lambda a, b: max(float((a[k].double() - b[k].double()).abs().max()) for k in a)  # noqa: E731
    # seeded (the ChebConv Laplacian's scaling, from eigsh's random start, varies by ~1e-14 between
    # runs, so equal up to that), and the composites change what is learnt
    assert gap(swapped[0], swapped[1]) < 1e-9 and gap(plain, swapped[0]) > 1e-3
    info = json.loads((tmp_path / "s0" / "dr_vae_data.json").read_text())
    assert info["part_swap_s"] > 0
