"""DR-VAE (Jiang et al. 2019): augmentation, losses, data preparation, training, save/load, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import facefactor.models.dr_vae  # noqa: F401  (registers "dr-vae" if the package does not yet)
from facefactor.config import resolve_config
from facefactor.geometry.dr import IDENTITY_FEATURE, DRSolver
from facefactor.models import Codes, load_model
from facefactor.models.dr_augment import (
    augment_identities,
    combine_dr_features,
    polar_to_cartesian,
    polar_weights,
)
from facefactor.models.dr_vae import DRVAE, DRVAEConfig
from facefactor.models.dr_vae_train import feature_normalization, prepare_training_data
from facefactor.models.dr_vae_losses import (
    LossWeights,
    disentangling_loss,
    kl_divergence,
    l1_loss,
    phase_loss,
    total_loss,
)

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "dr-vae-tiny.yaml"
N_ID, N_EXP, GRID = 6, 4, 10


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _grid() -> tuple[np.ndarray, np.ndarray]:
    """A 10 x 10 vertex height field (a bump, in mm) and its triangles."""
    u, v = np.meshgrid(np.linspace(-1, 1, GRID), np.linspace(-1, 1, GRID), indexing="ij")
    u, v = u.ravel(), v.ravel()
    verts = np.stack([50 * u, 60 * v, 20 * np.exp(-(u ** 2 + v ** 2))], 1)
    faces = []
    for i in range(GRID - 1):
        for j in range(GRID - 1):
            a, b, c, d = i * GRID + j, i * GRID + j + 1, (i + 1) * GRID + j, (i + 1) * GRID + j + 1
            faces += [[a, c, b], [b, c, d]]
    return verts, np.asarray(faces, dtype=np.int64)


def _faces_of(identity: int, expression: int, base: np.ndarray, rng_ids: np.ndarray) -> np.ndarray:
    scale, bump = rng_ids[identity, :3], rng_ids[identity, 3]
    x = base * scale + bump * np.exp(-((base[:, :2] / 30) ** 2).sum(1))[:, None] * np.array([0, 0, 1.0])
    # the expression bends the lower half about the x axis, smoothly (angle growing with -y)
    ang = 0.25 * expression * np.clip(-x[:, 1] / 60.0, 0.0, 1.0) ** 2
    y, z = x[:, 1].copy(), x[:, 2].copy()
    x[:, 1] = y * np.cos(ang) - z * np.sin(ang)
    x[:, 2] = y * np.sin(ang) + z * np.cos(ang)
    return x


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """6 identities (scales, a bump) x 4 expressions (a rotation of the lower half); the last
    identity is the test split."""
    from facefactor.data import Store, StoreWriter

    base, faces = _grid()
    rng = np.random.default_rng(0)
    params = np.concatenate([rng.uniform(0.9, 1.1, (N_ID, 3)), rng.normal(0, 3, (N_ID, 1))], 1)
    path = tmp_path_factory.mktemp("drvae") / "store"
    with StoreWriter(path, name="grid", faces=faces, num_vertices=len(base)) as w:
        for i in range(N_ID):
            for e in range(N_EXP):
                w.add(_faces_of(i, e, base, params), identity=f"s{i}", expression=f"e{e}", is_neutral=e == 0)
        ids = np.repeat(np.arange(N_ID), N_EXP)
        w.add_split("default", np.flatnonzero(ids < N_ID - 1), np.flatnonzero(ids == N_ID - 1))
    return Store.open(path)


def _tiny(**overrides) -> DRVAEConfig:
    return resolve_config(DRVAEConfig, TINY, [f"{k}={v}" for k, v in overrides.items()])


@pytest.fixture(scope="module")
def trained(store, tmp_path_factory):
    run = tmp_path_factory.mktemp("drvae-run")
    cfg = _tiny(epochs=3)
    model = DRVAE.train_model(store, store.split("default").train, cfg, run)
    return model, run, cfg


def _verts(store, idx) -> torch.Tensor:
    return torch.from_numpy(np.asarray(store.vertices[idx], dtype=np.float32))


# -- augmentation ------------------------------------------------------------------------------
def test_polar_to_cartesian_matches_a_loop() -> None:
    rng = np.random.default_rng(1)
    r, th = rng.uniform(0.5, 1.2, 7), rng.uniform(0, np.pi / 2, (7, 4))
    got = polar_to_cartesian(r, th)
    for n in range(7):
        want = []
        for k in range(5):
            prod = np.prod([np.sin(th[n, j]) for j in range(k)]) if k else 1.0
            want.append(r[n] * prod * (np.cos(th[n, k]) if k < 4 else 1.0))
        np.testing.assert_allclose(got[n], want, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), r, rtol=1e-12)
    np.testing.assert_allclose(polar_to_cartesian(np.array([2.0]), np.zeros((1, 0))), [[2.0]])
    with pytest.raises(ValueError, match=r"angles of shape \(n, m - 1\)"):
        polar_to_cartesian(r, th[:3])


def test_polar_weights_ranges_and_seed() -> None:
    w = polar_weights(500, 5, np.random.default_rng(3))
    assert w.shape == (500, 5) and (w >= 0).all()
    norms = np.linalg.norm(w, axis=1)
    assert norms.min() >= 0.5 and norms.max() <= 1.2
    np.testing.assert_array_equal(w, polar_weights(500, 5, np.random.default_rng(3)))
    with pytest.raises(ValueError, match="m >= 1"):
        polar_weights(3, 0, np.random.default_rng(0))


def test_combine_dr_features_matches_a_loop_and_one_hot() -> None:
    rng = np.random.default_rng(2)
    f = rng.normal(size=(4, 6, 9))
    picks, w = rng.integers(0, 4, (3, 5)), rng.uniform(size=(3, 5))
    got = combine_dr_features(f, picks, w)
    for n in range(3):
        want = IDENTITY_FEATURE + sum(w[n, i] * (f[picks[n, i]] - IDENTITY_FEATURE) for i in range(5))
        np.testing.assert_allclose(got[n], want, rtol=1e-12, atol=1e-12)
    one = combine_dr_features(f, np.array([[2, 0]]), np.array([[1.0, 0.0]]))
    np.testing.assert_allclose(one[0], f[2], atol=1e-12)
    with pytest.raises(ValueError, match="picks must lie"):
        combine_dr_features(f, np.array([[4]]), np.array([[1.0]]))


def test_augmentation_makes_valid_seeded_meshes_of_the_topology(store) -> None:
    idx = store.neutral_indices()
    neutrals = np.asarray(store.vertices[idx], dtype=np.float64)
    ref = neutrals.mean(0)
    solver = DRSolver(ref, store.faces)
    feats = solver.features(neutrals)
    a = augment_identities(solver, feats, n=12, m=5, seed=7)
    b = augment_identities(solver, feats, n=12, m=5, seed=7)
    c = augment_identities(solver, feats, n=12, m=5, seed=8)
    assert a.vertices.shape == (12, store.num_vertices, 3) and np.isfinite(a.vertices).all()
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert not np.allclose(a.vertices, c.vertices)
    assert a.picks.shape == (12, 5) and a.picks.max() < len(idx)
    # same triangles, none degenerate or flipped against the reference
    f = store.faces

    def normals(v):
        p = v[..., f, :]
        return np.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :])

    n_ref, n_aug = normals(ref), normals(a.vertices)
    assert (np.linalg.norm(n_aug, axis=-1) > 1e-6).all()
    assert ((n_aug * n_ref).sum(-1) > 0).all()
    # the new faces lie around the training identities: the mean face within their spread
    spread = np.linalg.norm(neutrals - ref, axis=-1).mean()
    assert np.linalg.norm(a.vertices - ref, axis=-1).mean() < 5 * spread
    with pytest.raises(ValueError, match="neutral_features of shape"):
        augment_identities(solver, feats[:, :5], n=2)


# -- losses ------------------------------------------------------------------------------------
def test_kl_divergence_against_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mu, lv = torch.randn(5, 4, generator=g, dtype=torch.float64), torch.randn(5, 4, generator=g, dtype=torch.float64)
    q = torch.distributions.Normal(mu, (0.5 * lv).exp())
    p = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    want = torch.distributions.kl_divergence(q, p).sum(-1).mean()
    assert torch.allclose(kl_divergence(mu, lv), want)
    assert kl_divergence(torch.zeros(3, 2), torch.zeros(3, 2)) == 0


class _IdentityBranches(torch.nn.Module):
    """Branches that return their input (D(E(g)) = g) and zero codes; fusion = average."""

    def __init__(self, mean):
        super().__init__()
        self.register_buffer("mean_feature", mean)

    def branch(self, name, x, verts=None):
        zero = torch.zeros(x.shape[0], 2)
        return x, zero, zero, zero, None

    def branch_vertices(self, name, out):
        return None

    def fuse_outputs(self, a, b):
        return 0.5 * (a[0] + b[0])


def test_disentangling_and_total_loss_by_hand() -> None:
    g = torch.Generator().manual_seed(1)
    mean = torch.randn(6, 9, generator=g)
    model = _IdentityBranches(mean)
    gi, ge = torch.randn(2, 6, 9, generator=g), torch.randn(2, 6, 9, generator=g)
    want = (gi - mean).abs().mean() + (ge - mean).abs().mean()
    assert torch.allclose(disentangling_loss(model, model.branch("id", gi), model.branch("exp", ge), mean), want)
    x, ti, te = torch.randn(3, 2, 6, 9, generator=g)
    w = LossWeights(rec=2.0, dis=0.5, id=3.0, exp=0.25)
    loss, logs = total_loss(model, x, ti, te, w)
    assert torch.allclose(logs["rec"], torch.tensor(0.0))  # fuse(x, x) = x
    want = 0.5 * 2 * (x - mean).abs().mean() + 3.0 * l1_loss(x, ti) + 0.25 * l1_loss(x, te)
    assert torch.allclose(loss, want)
    with pytest.raises(ValueError, match="unknown DR-VAE training phase"):
        phase_loss("both")


# -- data, model -------------------------------------------------------------------------------
def test_prepare_training_data_targets(store) -> None:
    train = store.split("default").train
    data = prepare_training_data(store, train, _tiny(augment=3))
    verts = np.asarray(store.vertices[train], dtype=np.float64)
    neutral_rows = np.flatnonzero(store.samples.is_neutral[train])
    np.testing.assert_allclose(data.ref_verts, verts[neutral_rows].mean(0), atol=1e-5)
    assert data.num_real == len(train) and data.num_augmented == 3
    assert data.exp_target == "mean"
    # identity mesh = own neutral; expression mesh = the mean over subjects of that expression
    ident = store.samples.identity[train]
    for r in range(len(train)):
        assert store.samples.is_neutral[train[data.id_row[r]]] and ident[data.id_row[r]] == ident[r]
    assert (data.id_row[len(train):] == np.arange(len(train), len(train) + 3)).all()
    solver = DRSolver(data.ref_verts, store.faces)
    expr = store.samples.expression[train]
    for r in (1, 6):
        mean_mesh = verts[expr == expr[r]].mean(0)
        want = (solver.features(mean_mesh) - data.center) / data.scale
        np.testing.assert_allclose(data.exp_features[data.exp_row[r]], want, atol=2e-4)
    want_bar = (IDENTITY_FEATURE - data.center) / data.scale
    np.testing.assert_allclose(data.exp_features[-1], want_bar, atol=1e-5)
    assert (data.exp_row[len(train):] == len(data.exp_features) - 1).all()
    # min-max scaling: every training feature in [-0.95, 0.95]
    assert np.abs(data.features).max() <= 0.95 + 1e-5
    # residual targets (CoMA recipe), Euclidean: mean face + sample - own neutral
    res = prepare_training_data(store, train, _tiny(augment=0, representation="euclidean", exp_target="residual"))
    want = data.ref_verts + verts - verts[res.id_row]
    np.testing.assert_allclose(res.exp_features[:-1] * res.scale + res.center, want, atol=1e-4)


def test_feature_normalization_minmax_and_standard() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(size=(20, 5, 3)) * np.array([1.0, 2.0, 3.0])
    c, s = feature_normalization([x[:7], x[7:]], "minmax", 0.95)
    y = (x - c) / s
    np.testing.assert_allclose(y.max(0), 0.95, atol=1e-12)
    np.testing.assert_allclose(y.min(0), -0.95, atol=1e-12)
    c, s = feature_normalization([x], "standard")
    np.testing.assert_allclose(c, x.mean(0), atol=1e-12)
    np.testing.assert_allclose(s, x.std(0), atol=1e-12)
    const = np.ones((4, 5, 3))
    _, s = feature_normalization([const], "minmax")
    assert (s > 0).all()


def test_model_features_round_trip_through_the_dr_inverse(trained, store) -> None:
    model, _, _ = trained
    v = _verts(store, [0, 5, 22]).double()
    x = model.features(v)
    assert x.shape == (3, store.num_vertices, 9) and x.dtype == torch.float32
    back = model.vertices_from_features(x.double(), v.mean(1))
    # the same as the geometry's own DR round trip, up to the float32 rounding of the features
    solver = DRSolver(model.ref_verts.numpy(), store.faces, gao_weight=model.config["dr_gao_weight"])
    want = solver.vertices(solver.features(v.numpy()), centroid=v.mean(1).numpy())
    assert np.abs(back.numpy() - want).max() < 1e-3
    assert (back - v).norm(dim=-1).mean() < 0.2  # and close to the input


def test_training_lowers_the_loss_and_writes_the_phases(store, trained, tmp_path) -> None:
    model, run, cfg = trained
    data = prepare_training_data(store, store.split("default").train, cfg)
    batch = {k: v for k, v in zip(("x", "id", "exp"), (
        torch.from_numpy(data.features[:data.num_real]), torch.from_numpy(data.features[data.id_row[:data.num_real]]),
        torch.from_numpy(data.exp_features[data.exp_row[:data.num_real]])))}
    fresh = DRVAE.build(data.ref_verts, store.faces, cfg, center=data.center, scale=data.scale).eval()
    loss = phase_loss("joint", cfg.loss_weights())
    with torch.no_grad():
        before = loss(fresh, batch, None)[0]
        after = loss(model, batch, None)[0]
    assert after < 0.7 * before
    for k, phase in enumerate(("id", "exp", "fusion", "joint")):
        log = run / "phases" / f"{k + 1}-{phase}" / "log.csv"
        assert log.is_file() and len(log.read_text().splitlines()) == 1 + cfg.epochs
    info = json.loads((run / "dr_vae_data.json").read_text())
    assert info["num_augmented"] == 8 and info["exp_target"] == "mean"
    assert set(info["phase_wall_s"]) == {"id", "exp", "fusion", "joint"}


def test_save_load_identical_outputs_and_shapes(trained, store, tmp_path) -> None:
    model, _, cfg = trained
    v = _verts(store, [1, 2, 21, 23])
    with torch.no_grad():
        codes = model.encode(v)
        out = [model.decode(codes), model.identity_mesh(codes), model.expression_mesh(codes)]
    assert codes.identity.shape == (4, cfg.latent_id) and codes.expression.shape == (4, cfg.latent_exp)
    assert all(o.shape == (4, store.num_vertices, 3) and o.dtype == torch.float32 for o in out)
    model.save(tmp_path / "m")
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["model.json", "model.safetensors"]
    loaded = load_model(tmp_path / "m")
    assert isinstance(loaded, DRVAE) and loaded._solver_cache is None  # the solver is rebuilt on use
    with torch.no_grad():
        c2 = loaded.encode(v)
        out2 = [loaded.decode(c2), loaded.identity_mesh(c2), loaded.expression_mesh(c2)]
    assert torch.equal(c2.identity, codes.identity) and torch.equal(c2.expression, codes.expression)
    for a, b in zip(out, out2):
        assert torch.equal(a, b)
    g = torch.Generator().manual_seed(0)
    s = loaded.sample(3, generator=g)
    assert s.identity.shape == (3, cfg.latent_id)
    with torch.no_grad():
        assert torch.isfinite(loaded.decode(s)).all()
    with pytest.raises(ValueError, match="expected identity codes of shape"):
        loaded.decode(Codes(identity=torch.zeros(2, 1), expression=torch.zeros(2, cfg.latent_exp)))
    with pytest.raises(ValueError, match="expected vertices of shape"):
        loaded.encode(v[:, :5])


def test_centroid_maps_fit_the_training_centroids(trained, store) -> None:
    model, _, _ = trained
    train = store.split("default").train
    v = _verts(store, train)
    with torch.no_grad():
        rec = model.reconstruct(v)
    ref = model.ref_verts.float().mean(0)
    # the regressed centroids beat the fixed reference centroid on the training set
    err_fit = (rec.mean(1) - v.mean(1)).norm(dim=-1).mean()
    err_ref = (ref - v.mean(1)).norm(dim=-1).mean()
    assert err_fit < err_ref


def test_fitted_prior_samples_like_the_training_codes(store, tmp_path) -> None:
    train = store.split("default").train
    model = DRVAE.train_model(store, train, _tiny(epochs=1, augment=0, prior="fitted"), tmp_path / "run")
    data = prepare_training_data(store, train, _tiny(epochs=1, augment=0))
    _, zi, _ = model.training_codes(data)
    np.testing.assert_allclose(model.id_prior_mean.double(), zi.mean(0), atol=1e-5)
    s = model.sample(4000, generator=torch.Generator().manual_seed(0))
    cov = torch.cov(s.identity.double().T)
    assert torch.allclose(cov, torch.cov(zi.T), atol=0.1 * float(torch.cov(zi.T).diagonal().max()))
    fresh = DRVAE.build(data.ref_verts, store.faces, _tiny())
    assert torch.equal(fresh.id_prior_factor, torch.eye(fresh.latent_id))  # N(0, I) by default


def test_ablation_switches_run(store, tmp_path) -> None:
    train = store.split("default").train
    v = _verts(store, [0, 3])
    for i, (rep, fusion) in enumerate((("euclidean", "additive"), ("dr", "additive"), ("euclidean", "network"))):
        cfg = _tiny(representation=rep, fusion=fusion, epochs=1, augment=0 if i else 4)
        model = DRVAE.train_model(store, train, cfg, tmp_path / f"run{i}")
        assert (model.fusion_net is None) == (fusion == "additive")
        assert model.channels_per_vertex == (9 if rep == "dr" else 3)
        phases = sorted(p.name for p in (tmp_path / f"run{i}" / "phases").iterdir())
        assert phases == (["1-id", "2-exp", "4-joint"] if fusion == "additive" else
                          ["1-id", "2-exp", "3-fusion", "4-joint"])
        with torch.no_grad():
            codes = model.encode(v)
            assert model.decode(codes).shape == v.shape
            assert model.identity_mesh(codes).shape == v.shape
        if fusion == "additive":
            assert not any(k.startswith("fusion_net") for k in model.state_dict())
            with torch.no_grad():
                gi = model.id_branch.decode(codes.identity)
                ge = model.exp_branch.decode(codes.expression)
                assert torch.allclose(model.fuse(gi, ge), gi + ge - model.mean_feature)


def test_spiral_backbone_trains_and_reloads_identically(store, tmp_path) -> None:
    from facefactor.nn import SpiralConv

    train = store.split("default").train
    model = DRVAE.train_model(store, train, _tiny(epochs=2, augment=0, backbone="spiral", spiral_length=5),
                              tmp_path / "run")
    convs = [*model.id_branch.convs, *model.exp_branch.convs, model.fusion_net.out]
    assert all(isinstance(c, SpiralConv) and c.length == 5 for c in convs)
    model.save(tmp_path / "saved")
    loaded = load_model(tmp_path / "saved")
    v = _verts(store, [0, 3])
    with torch.no_grad():
        assert torch.equal(loaded.decode(loaded.encode(v)), model.decode(model.encode(v)))
    with pytest.raises(ValueError, match="config backbone: expected one of cheb, spiral"):
        _tiny(backbone="graph")


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="config representation: expected one of dr, euclidean"):
        _tiny(representation="coords")
    with pytest.raises(ValueError, match="config epochs_fusion"):
        _tiny(epochs_fusion=-2)
    cfg = _tiny(epochs=5, epochs_fusion=0, epochs_joint=7)
    assert cfg.phase_epochs() == {"id": 5, "exp": 5, "fusion": 0, "joint": 7}
    assert _tiny(fusion="additive").phase_epochs()["fusion"] == 0


def test_cli_train(store, tmp_path) -> None:
    """``facefactor train dr-vae STORE --out RUN`` with the tiny config and an ablation switch."""
    from facefactor.cli.main import main

    code = main(["train", "dr-vae", str(store.path), "--out", str(tmp_path / "run"), "--config", str(TINY),
                 "epochs=1", "augment=4", "fusion=additive"])
    assert code == 0
    model = load_model(tmp_path / "run")
    assert model.name == "dr-vae" and model.config["fusion"] == "additive"
    v = _verts(store, store.split("default").test[:2])
    with torch.no_grad():
        assert torch.isfinite(model.reconstruct(v)).all()


def test_procedural_store(tmp_path) -> None:
    """The procedural face (eyes are separate components): both representations train."""
    try:
        from facefactor.data.synth import SynthConfig, synthesize

        synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), tmp_path / "store")
    except ImportError as err:  # the procedural generator is optional here
        pytest.skip(f"procedural store unavailable: {err}")
    from facefactor.data import Store

    st = Store.open(tmp_path / "store")
    train = st.split("default").train
    model = DRVAE.train_model(st, train, _tiny(epochs=1, augment=0, representation="euclidean"), tmp_path / "run")
    v = _verts(st, st.split("default").test[:2])
    with torch.no_grad():
        codes = model.encode(v)
        assert model.decode(codes).shape == v.shape and torch.isfinite(model.expression_mesh(codes)).all()
    # the DR representation works there too (the eyeballs are separate components)
    dr_model = DRVAE.train_model(st, train, _tiny(epochs=1, augment=0), tmp_path / "run-dr")
    with torch.no_grad():
        assert torch.isfinite(dr_model.decode(dr_model.encode(v))).all()


def test_resume_restores_finished_phases(trained, store) -> None:
    model, run, cfg = trained
    again = DRVAE.train_model(store, store.split("default").train, _tiny(epochs=3, resume=True), run)
    for (k, a), b in zip(model.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(FileExistsError, match="already exists"):
        DRVAE.train_model(store, store.split("default").train, _tiny(epochs=3), run)


def test_applications_transfer_and_interpolation(trained, store) -> None:
    from facefactor.apps.interpolate import interpolate
    from facefactor.apps.transfer import transfer_expression

    model, _, _ = trained
    a, b = _verts(store, [0]), _verts(store, [7])  # s0 neutral, s1 expression e3
    with torch.no_grad():
        moved = transfer_expression(model, a, b)
        want = model.decode(Codes(identity=model.encode(a).identity, expression=model.encode(b).expression))
    assert torch.allclose(moved, want)
    faces = interpolate(model, a[0], b[0], "expression", 5)  # steps of 0.25 (Fig. 4)
    assert faces.shape == (5, store.num_vertices, 3) and torch.isfinite(faces).all()
    with torch.no_grad():
        assert torch.allclose(faces[0].float(), model.reconstruct(a)[0], atol=1e-4)


def test_prior_supported_fit_gives_no_weight_to_collapsed_directions() -> None:
    from facefactor.models.dr_vae import _prior_supported_affine_fit

    rng = np.random.default_rng(0)
    n = 400
    z = np.stack([rng.normal(0, 1, n), rng.normal(0, 1e-3, n)], 1)  # the 2nd dimension switched off
    target = np.stack([3.0 * z[:, 0] + 200.0 * z[:, 1] + 5.0, np.zeros(n), np.ones(n)], 1)
    zt, tt = torch.from_numpy(z), torch.from_numpy(target)
    w = _prior_supported_affine_fit(zt, tt, torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64))
    assert w.shape == (3, 3)
    assert float(w[0, 0]) == pytest.approx(3.0, abs=0.05)
    assert abs(float(w[1, 0])) < 0.01  # plain least squares puts 200 mm per unit here
    assert float(w[2, 0]) == pytest.approx(5.0, abs=0.05) and float(w[2, 2]) == pytest.approx(1.0)
    # a prior as narrow as the data there (prior="fitted") keeps the direction
    w_fit = _prior_supported_affine_fit(zt, tt, torch.zeros(2, dtype=torch.float64),
                                        torch.diag(torch.tensor([1.0, 1e-3], dtype=torch.float64)))
    assert float(w_fit[1, 0]) == pytest.approx(200.0, rel=0.05)


@pytest.mark.parametrize("factor", [None, "identity", "expression"])
def test_samples_stay_in_the_data_bounding_box(trained, store, factor) -> None:
    from facefactor.apps.sample import sample_faces
    from facefactor.metrics.generation import samples_outside_box

    model, _, _ = trained
    lo, hi = store.bounding_box()
    faces = sample_faces(model, 64, factor=factor, seed=1)
    assert not samples_outside_box(faces, lo, hi, margin=0.25).any()
