"""Linear identity + expression model: bases against numpy references, joint fit, orthogonality."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.models import Codes, load_model
from facefactor.models.linear import LinearConfig, LinearModel, reference_neutrals

FACES = np.array([[0, 1, 2]], dtype=np.int64)


def additive_faces(n_id: int = 9, n_exp: int = 5, v: int = 30, seed: int = 0):
    """Faces = mean + identity offset + expression offset (expression 0 the neutral).

    Returns ``(verts (n_id * n_exp, v, 3) float32, identity (N,) str, expression (N,) int,
    is_neutral (N,) bool)``, identity-major.
    """
    rng = np.random.default_rng(seed)
    mean = rng.normal(scale=80.0, size=(v, 3))
    ids = rng.normal(scale=5.0, size=(n_id, v, 3))
    exps = rng.normal(scale=3.0, size=(n_exp, v, 3))
    exps[0] = 0.0
    verts = (mean + ids[:, None] + exps[None]).reshape(-1, v, 3).astype(np.float32)
    identity = np.repeat([f"s{i}" for i in range(n_id)], n_exp)
    expression = np.tile(np.arange(n_exp), n_id)
    return verts, identity, expression, expression == 0


def test_bases_match_numpy_references() -> None:
    verts, identity, expression, neutral = additive_faces()
    model = LinearModel.fit(verts, FACES, identity, neutral, LinearConfig(latent_id=4, latent_exp=3))
    x = verts.reshape(len(verts), -1).astype(np.float64)
    neutrals = x[neutral]
    np.testing.assert_allclose(model.mean.double().numpy().ravel(), neutrals.mean(axis=0), atol=1e-4)
    _, s, vt = np.linalg.svd(neutrals - neutrals.mean(axis=0), full_matrices=False)
    got = model.basis_id.double().numpy()
    np.testing.assert_allclose(np.abs(got.T @ vt[:4].T), np.eye(4), atol=1e-5)
    np.testing.assert_allclose(model.id_variances.double().numpy(), s[:4] ** 2 / (len(neutrals) - 1), rtol=1e-5)
    # expression basis: uncentred SVD of each expressive sample minus its own neutral
    own = np.repeat(neutrals, 5, axis=0)
    offsets = (x - own)[~neutral]
    _, s, vt = np.linalg.svd(offsets, full_matrices=False)
    got = model.basis_exp.double().numpy()
    np.testing.assert_allclose(np.abs(got.T @ vt[:3].T), np.eye(3), atol=1e-5)


def test_reconstructs_a_face_made_from_its_bases() -> None:
    verts, identity, expression, neutral = additive_faces()
    for orthogonal in (False, True):
        model = LinearModel.fit(verts, FACES, identity, neutral,
                                LinearConfig(latent_id=5, latent_exp=3, orthogonal=orthogonal))
        g = torch.Generator().manual_seed(1)
        ci, ce = torch.randn(4, 5, generator=g) * 10, torch.randn(4, 3, generator=g) * 5
        face = model.decode(Codes(identity=ci, expression=ce))
        ref = model.mean + ((ci @ model.basis_id.T) + (ce @ model.basis_exp.T)).reshape(4, -1, 3)
        assert torch.allclose(face, ref, atol=1e-5)
        codes = model.encode(face)
        assert torch.allclose(codes.identity, ci, atol=1e-3)
        assert torch.allclose(codes.expression, ce, atol=1e-3)
        assert torch.allclose(model.decode(codes), face, atol=1e-4)


def test_joint_fit_equals_lstsq_on_stacked_basis() -> None:
    verts, identity, expression, neutral = additive_faces(seed=2)
    model = LinearModel.fit(verts[:35], FACES, identity[:35], neutral[:35], LinearConfig(latent_id=3, latent_exp=2))
    test = torch.from_numpy(verts[35:])
    codes = model.encode(test)
    a = torch.cat([model.basis_id, model.basis_exp], dim=1).double().numpy()
    rhs = (test.double().numpy().reshape(len(test), -1) - model.mean.double().numpy().ravel()).T
    ref = np.linalg.lstsq(a, rhs, rcond=None)[0].T
    got = torch.cat([codes.identity, codes.expression], dim=1).double().numpy()
    np.testing.assert_allclose(got, ref, atol=1e-3)
    for i in range(len(test)):  # batched equals per item
        one = model.encode(test[i:i + 1])
        assert torch.allclose(one.identity, codes.identity[i:i + 1], atol=1e-4)


def test_orthogonal_option() -> None:
    verts, identity, expression, neutral = additive_faces(seed=3)
    plain = LinearModel.fit(verts, FACES, identity, neutral, LinearConfig(latent_id=5, latent_exp=4))
    ortho = LinearModel.fit(verts, FACES, identity, neutral,
                            LinearConfig(latent_id=5, latent_exp=4, orthogonal=True))
    assert float((plain.basis_id.T @ plain.basis_exp).abs().max()) > 0.05  # random bases overlap
    assert float((ortho.basis_id.T @ ortho.basis_exp).abs().max()) < 1e-5
    np.testing.assert_allclose((ortho.basis_id.T @ ortho.basis_id).numpy(), np.eye(5), atol=1e-5)
    assert torch.equal(ortho.basis_exp, plain.basis_exp)
    # orthogonal bases: the joint fit is the two separate projections
    x = torch.from_numpy(verts[:6]) - ortho.mean
    codes = ortho.encode(torch.from_numpy(verts[:6]))
    assert torch.allclose(codes.identity, x.reshape(6, -1) @ ortho.basis_id, atol=1e-3)
    assert torch.allclose(codes.expression, x.reshape(6, -1) @ ortho.basis_exp, atol=1e-3)


def test_identity_and_expression_mesh_semantics() -> None:
    n_id, n_exp = 9, 5
    verts, identity, expression, neutral = additive_faces(n_id, n_exp, seed=4)
    model = LinearModel.fit(verts, FACES, identity, neutral,
                            LinearConfig(latent_id=n_id - 1, latent_exp=n_exp - 1))
    x = torch.from_numpy(verts)
    codes = model.encode(x)
    mean_face = x[torch.from_numpy(neutral)].mean(dim=0)
    # a neutral face has zero expression: its expression mesh is the mean face
    neutral_codes = codes[torch.from_numpy(neutral)]
    assert torch.allclose(neutral_codes.expression, torch.zeros(n_id, n_exp - 1), atol=1e-3)
    assert torch.allclose(model.expression_mesh(neutral_codes), mean_face.expand(n_id, -1, -1), atol=1e-3)
    # every expressive sample's identity mesh is its subject's neutral
    own_neutral = x[torch.from_numpy(neutral)].repeat_interleave(n_exp, dim=0)
    assert torch.allclose(model.identity_mesh(codes), own_neutral, atol=1e-3)
    # expression mesh = the expression offset placed on the mean face
    offsets = x - own_neutral
    assert torch.allclose(model.expression_mesh(codes), mean_face + offsets, atol=1e-3)
    assert torch.allclose(model.decode(codes), x, atol=1e-3)


def test_priors_and_sampling() -> None:
    verts, identity, expression, neutral = additive_faces(seed=5)
    model = LinearModel.fit(verts, FACES, identity, neutral, LinearConfig(latent_id=3, latent_exp=2))
    id_codes = model.encode(torch.from_numpy(verts[neutral])).identity.double().numpy()
    np.testing.assert_allclose(model.id_prior_mean.numpy(), id_codes.mean(axis=0), atol=1e-3)
    cov = (model.id_prior_factor @ model.id_prior_factor.T).double().numpy()
    np.testing.assert_allclose(cov, np.cov(id_codes, rowvar=False), rtol=1e-3, atol=1e-3)
    s1 = model.sample(7, torch.Generator().manual_seed(2))
    s2 = model.sample(7, torch.Generator().manual_seed(2))
    assert s1.identity.shape == (7, 3) and s1.expression.shape == (7, 2)
    assert torch.equal(s1.identity, s2.identity) and torch.equal(s1.expression, s2.expression)
    assert model.decode(s1).shape == (7, 30, 3)


def test_save_load_round_trip(tmp_path) -> None:
    verts, identity, expression, neutral = additive_faces(seed=6)
    model = LinearModel.fit(verts, FACES, identity, neutral,
                            LinearConfig(latent_id=3, latent_exp=2, orthogonal=True))
    model.save(tmp_path)
    loaded = load_model(tmp_path)
    assert isinstance(loaded, LinearModel) and loaded.config["orthogonal"] is True
    x = torch.from_numpy(verts[:5])
    a, b = model.encode(x), loaded.encode(x)
    assert torch.equal(a.identity, b.identity) and torch.equal(a.expression, b.expression)
    for fn in ("decode", "identity_mesh", "expression_mesh"):
        assert torch.equal(getattr(model, fn)(a), getattr(loaded, fn)(b))


def test_reference_neutrals_first_neutral_wins() -> None:
    identity = np.array(["b", "a", "a", "b", "a"])
    neutral = np.array([False, True, True, True, False])
    ids, ref, rows = reference_neutrals(identity, neutral, np.array([4, 2, 1, 0, 3]))
    assert ids.tolist() == ["a", "b"] and ref.tolist() == [1, 3]
    assert rows.tolist() == [0, 0, 0, 1, 1]


def test_errors() -> None:
    verts, identity, expression, neutral = additive_faces()
    no_neutral = neutral.copy()
    no_neutral[identity == "s3"] = False
    with pytest.raises(ValueError, match="no neutral sample.*'s3'"):
        LinearModel.fit(verts, FACES, identity, no_neutral, LinearConfig(latent_id=3, latent_exp=2))
    with pytest.raises(ValueError, match="latent_id=9 needs at least 10 training identities"):
        LinearModel.fit(verts, FACES, identity, neutral, LinearConfig(latent_id=9, latent_exp=2))
    with pytest.raises(ValueError, match="shape"):
        LinearModel.fit(verts, FACES, identity[:-1], neutral, LinearConfig(latent_id=3, latent_exp=2))
    model = LinearModel.fit(verts, FACES, identity, neutral, LinearConfig(latent_id=3, latent_exp=2))
    with pytest.raises(ValueError, match="no expression"):
        model.decode(Codes(identity=torch.zeros(1, 3)))
    with pytest.raises(ValueError, match=r"identity codes of shape \(B, 3\)"):
        model.identity_mesh(Codes(identity=torch.zeros(1, 4)))


def test_rank_deficient_identities_truncate_with_a_warning() -> None:
    # 9 identities whose neutrals span only 2 directions around the mean: a 5-d identity code
    # would have 3 dead dimensions, so the fit keeps 2 and says so.
    verts, identity, _, neutral = additive_faces()
    verts = verts.astype(np.float64)
    rng = np.random.default_rng(1)
    ids = np.unique(identity)
    base = verts[neutral][0]
    dirs = rng.normal(scale=5.0, size=(2,) + base.shape)
    coeff = rng.normal(size=(len(ids), 2))
    fixed = verts.copy()
    for k, name in enumerate(ids):
        rows = identity == name
        own = verts[rows & neutral][0]
        fixed[rows] = verts[rows] - own + base + np.tensordot(coeff[k], dirs, axes=1)
    with pytest.warns(UserWarning, match="numerical rank 2 < latent_id=5"):
        model = LinearModel.fit(fixed, FACES, identity, neutral, LinearConfig(latent_id=5, latent_exp=3))
    assert model.latent_id == 2
    codes = model.encode(torch.as_tensor(fixed[neutral], dtype=torch.float32))
    assert codes.identity.shape == (len(ids), 2)
