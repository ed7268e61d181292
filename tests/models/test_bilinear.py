"""Bilinear (Tucker) model: HOSVD against numpy, ALS fits, identity/expression meshes, grids."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.models import Codes, load_model
from facefactor.models.bilinear import BilinearConfig, BilinearModel, expression_grid, hosvd_factors

FACES = np.array([[0, 1, 2]], dtype=np.int64)
V = 40


def bilinear_tensor(n_id: int = 7, n_exp: int = 5, r_id: int = 4, r_exp: int = 3, seed: int = 0):
    """An exactly bilinear data set ``T[:, i, e] = C x_2 A[i] x_3 B[e]`` of ranks (r_id, r_exp).

    ``C[:, 0, 0]`` is a 100 mm face, the first columns of A and B are 1 (so every face is near
    it); expression 0 is the neutral. Returns ``(verts (I*E, V, 3) float32 identity-major,
    identity (N,) str, expression (N,) str, is_neutral (N,), (C, A, B))``.
    """
    rng = np.random.default_rng(seed)
    c = rng.normal(scale=4.0, size=(3 * V, r_id, r_exp))
    c[:, 0, 0] = rng.normal(scale=100.0, size=3 * V)
    a = np.c_[np.ones(n_id), rng.normal(scale=0.4, size=(n_id, r_id - 1))]
    b = np.c_[np.ones(n_exp), rng.normal(scale=0.4, size=(n_exp, r_exp - 1))]
    verts = np.einsum("dab,ia,eb->ied", c, a, b).reshape(-1, V, 3).astype(np.float32)
    identity = np.repeat([f"p{i}" for i in range(n_id)], n_exp)
    expression = np.tile([f"e{k}" for k in range(n_exp)], n_id)
    return verts, identity, expression, expression == "e0", (c, a, b)


def fit(verts, identity, expression, neutral, **kw) -> BilinearModel:
    return BilinearModel.fit(verts, FACES, identity, expression, neutral, BilinearConfig(**kw))


def test_hosvd_matches_numpy_unfoldings() -> None:
    verts, identity, expression, neutral, _ = bilinear_tensor(6, 5, 4, 3, seed=1)
    ids, exps, grid, dropped = expression_grid(identity, expression, np.arange(len(verts)))
    assert grid.shape == (6, 5) and not dropped
    core, u_id, u_exp = hosvd_factors(verts, grid, 3, 2, chunk_bytes=8 * 3 * V * 2)  # 1-2 samples a block
    t = verts.astype(np.float64).reshape(6, 5, 3 * V).transpose(2, 0, 1)  # (3V, I, E)
    m2 = t.transpose(1, 0, 2).reshape(6, -1)   # identity unfolding
    m3 = t.transpose(2, 0, 1).reshape(5, -1)   # expression unfolding
    ref_id = np.linalg.svd(m2, full_matrices=False)[0][:, :3]
    ref_exp = np.linalg.svd(m3, full_matrices=False)[0][:, :2]
    np.testing.assert_allclose(np.abs(u_id.T @ ref_id), np.eye(3), atol=1e-8)
    np.testing.assert_allclose(np.abs(u_exp.T @ ref_exp), np.eye(2), atol=1e-8)
    ref_core = np.einsum("die,ia,eb->dab", t, u_id, u_exp)  # naive T x2 U_id^T x3 U_exp^T
    np.testing.assert_allclose(core, ref_core, atol=1e-8)


def test_full_rank_reconstructs_training_tensor() -> None:
    verts, identity, expression, neutral, _ = bilinear_tensor()
    model = fit(verts, identity, expression, neutral, latent_id=4, latent_exp=3)
    x = torch.from_numpy(verts)
    # the HOSVD weights reproduce the tensor
    q = (model.id_weights[:, None, :, None] * model.exp_weights[None, :, None, :]).reshape(-1, 12)
    direct = (q.double() @ model.core.reshape(3 * V, -1).double().T).reshape(-1, V, 3)
    assert torch.allclose(direct.float(), x, atol=1e-4)
    # and ALS finds faces as good
    codes, info = model.fit_codes(x)
    assert torch.allclose(model.decode(codes), x, atol=2e-4)
    assert float(info["rmse"].max()) < 1e-4
    assert int(info["iterations"].max()) < model.als_iters
    assert torch.allclose(codes.expression.double() @ model.gauge.double(), torch.ones(len(x), dtype=torch.float64), atol=1e-6)


def test_als_recovers_face_from_held_out_weights() -> None:
    verts, identity, expression, neutral, (c, a, b) = bilinear_tensor(seed=2)
    model = fit(verts, identity, expression, neutral, latent_id=4, latent_exp=3)
    rng = np.random.default_rng(7)
    wa = np.c_[np.ones(3), rng.normal(scale=0.4, size=(3, 3))]
    wb = np.c_[np.ones(3), rng.normal(scale=0.4, size=(3, 2))]
    faces = torch.from_numpy(np.einsum("dab,na,nb->nd", c, wa, wb).reshape(3, V, 3).astype(np.float32))
    codes = model.encode(faces)
    assert torch.allclose(model.decode(codes), faces, atol=2e-4)
    # batched equals per item
    for i in range(3):
        one = model.encode(faces[i:i + 1])
        assert torch.allclose(one.identity, codes.identity[i:i + 1], atol=1e-5)
        assert torch.allclose(one.expression, codes.expression[i:i + 1], atol=1e-5)


def test_truncated_als_beats_hosvd_projection() -> None:
    verts, identity, expression, neutral, _ = bilinear_tensor(8, 6, 5, 4, seed=3)
    model = fit(verts, identity, expression, neutral, latent_id=3, latent_exp=2)
    x = torch.from_numpy(verts).double()
    q = (model.id_weights[:, None, :, None] * model.exp_weights[None, :, None, :]).reshape(-1, 6).double()
    hosvd = (q @ model.core.reshape(3 * V, -1).double().T).reshape(-1, V, 3)
    codes, info = model.fit_codes(x.float())
    als = model.decode(codes).double()
    err_hosvd = (hosvd - x).pow(2).sum(dim=(1, 2))
    err_als = (als - x).pow(2).sum(dim=(1, 2))
    assert bool((err_als <= err_hosvd * (1 + 1e-4) + 1e-3).all())
    assert float(err_als.sum()) < float(err_hosvd.sum())


def test_identity_and_expression_mesh_semantics() -> None:
    n_id, n_exp = 7, 5
    verts, identity, expression, neutral, _ = bilinear_tensor(n_id, n_exp, seed=4)
    model = fit(verts, identity, expression, neutral, latent_id=4, latent_exp=3)
    x = torch.from_numpy(verts)
    grid = x.reshape(n_id, n_exp, V, 3)
    codes = model.encode(x)
    # identity mesh of every sample = its subject's neutral (expression e0)
    own_neutral = grid[:, :1].expand(-1, n_exp, -1, -1).reshape(-1, V, 3)
    assert torch.allclose(model.identity_mesh(codes), own_neutral, atol=2e-3)
    # expression mesh = the expression averaged over the training identities (Jiang's mean face)
    exp_mean = grid.double().mean(dim=0).float()  # (E, V, 3)
    assert torch.allclose(model.expression_mesh(codes), exp_mean.repeat(n_id, 1, 1), atol=2e-3)
    # so the expression mesh of a neutral face is the mean neutral face
    neutral_codes = codes[torch.from_numpy(neutral)]
    assert torch.allclose(model.expression_mesh(neutral_codes),
                          grid[:, 0].mean(dim=0).expand(n_id, -1, -1), atol=2e-3)
    assert model.config["neutral_expression"] == "e0"


def test_sample_and_round_trip(tmp_path) -> None:
    verts, identity, expression, neutral, _ = bilinear_tensor(seed=5)
    model = fit(verts, identity, expression, neutral, latent_id=3, latent_exp=2, als_iters=30)
    s = model.sample(6, torch.Generator().manual_seed(0))
    assert s.identity.shape == (6, 3) and s.expression.shape == (6, 2)
    assert torch.equal(s.identity, model.sample(6, torch.Generator().manual_seed(0)).identity)
    model.save(tmp_path)
    loaded = load_model(tmp_path)
    assert isinstance(loaded, BilinearModel) and loaded.als_iters == 30
    x = torch.from_numpy(verts[:4])
    a, b = model.encode(x), loaded.encode(x)
    assert torch.equal(a.identity, b.identity) and torch.equal(a.expression, b.expression)
    for fn in ("decode", "identity_mesh", "expression_mesh"):
        assert torch.equal(getattr(model, fn)(a), getattr(loaded, fn)(b))


def test_incomplete_grids() -> None:
    verts, identity, expression, neutral, _ = bilinear_tensor(6, 5, seed=6)
    keep = ~((identity == "p2") & (expression == "e3"))
    idx = np.flatnonzero(keep)
    ids, exps, grid, dropped = expression_grid(identity, expression, idx)
    assert exps.tolist() == ["e0", "e1", "e2", "e4"] and grid.shape == (6, 4)
    assert "1 expressions not shared" in dropped[0] and "e3" in dropped[0]
    assert (grid >= 0).all() and set(grid.ravel()) <= set(idx)
    ids, exps, grid, dropped = expression_grid(identity, expression, idx, "drop_identities")
    assert "p2" not in ids.tolist() and grid.shape == (5, 5) and "p2" in dropped[0]
    with pytest.warns(UserWarning, match="incomplete identity x expression grid.*e3"):
        model = BilinearModel.fit(verts, FACES, identity, expression, neutral,
                                  BilinearConfig(latent_id=3, latent_exp=2), indices=idx)
    assert model.config["expressions"] == ["e0", "e1", "e2", "e4"]


def test_errors() -> None:
    verts, identity, expression, neutral, _ = bilinear_tensor(5, 4, seed=7)
    dup = expression.copy()
    dup[1] = "e2"
    with pytest.raises(ValueError, match="'p0' has 2 samples of expression 'e2'"):
        fit(verts, identity, dup, neutral, latent_id=2, latent_exp=2)
    with pytest.raises(ValueError, match="cannot tell the neutral expression"):
        fit(verts, identity, expression, np.zeros(len(verts), bool), latent_id=2, latent_exp=2)
    model = fit(verts, identity, expression, np.zeros(len(verts), bool), latent_id=2, latent_exp=2,
                neutral_expression="e1")
    assert torch.equal(model.neutral_weights, model.exp_weights[1])
    with pytest.raises(ValueError, match="'e9' is not in the complete training grid"):
        fit(verts, identity, expression, neutral, latent_id=2, latent_exp=2, neutral_expression="e9")
    with pytest.raises(ValueError, match="exceed the training grid of 5 identities x 4 expressions"):
        fit(verts, identity, expression, neutral, latent_id=6, latent_exp=2)
    with pytest.raises(ValueError, match="expression mode has numerical rank 3"):
        fit(verts, identity, expression, neutral, latent_id=2, latent_exp=4)
    with pytest.raises(ValueError, match="incomplete"):
        fit(verts, identity, expression, neutral, latent_id=2, latent_exp=2, incomplete="fill")
    m = fit(verts, identity, expression, neutral, latent_id=2, latent_exp=2)
    with pytest.raises(ValueError, match=r"shape \(B, 40, 3\)"):
        m.encode(torch.zeros(1, 41, 3))
    with pytest.raises(ValueError, match="1 identity codes but 2 expression codes"):
        m.decode(Codes(identity=torch.zeros(1, 2), expression=torch.zeros(2, 2)))


def test_decode_jacobian_is_the_exact_derivative() -> None:
    """dx/dw_id = C x_3 w_exp and dx/dw_exp = C x_2 w_id, against central differences of decode
    (exact for a function linear in each code) and against the tensor itself."""
    verts, identity, expression, neutral, _ = bilinear_tensor(seed=8)
    model = fit(verts, identity, expression, neutral, latent_id=4, latent_exp=3).double()
    codes = model.sample(2, torch.Generator().manual_seed(1))
    jac = model.decode_jacobian(codes)
    assert jac["identity"].shape == (2, 3 * V, 4) and jac["expression"].shape == (2, 3 * V, 3)
    h = 1e-3
    for name, n in (("identity", 4), ("expression", 3)):
        for k in range(n):
            step = torch.zeros(2, n, dtype=torch.float64)
            step[:, k] = h
            plus = model.decode(codes.with_(**{name: getattr(codes, name) + step}))
            minus = model.decode(codes.with_(**{name: getattr(codes, name) - step}))
            numeric = ((plus - minus) / (2 * h)).reshape(2, -1)
            torch.testing.assert_close(jac[name][:, :, k], numeric, atol=1e-8, rtol=1e-8)
    # bilinear: the decode is the Jacobian applied to its own code (Euler's theorem, degree 1 each)
    x = model.decode(codes).reshape(2, -1)
    torch.testing.assert_close(torch.einsum("bdl,bl->bd", jac["identity"], codes.identity), x)
    torch.testing.assert_close(torch.einsum("bdl,bl->bd", jac["expression"], codes.expression), x)
    with pytest.raises(ValueError, match="2 identity codes but 1 expression codes"):
        model.decode_jacobian(Codes(identity=codes.identity, expression=codes.expression[:1]))
