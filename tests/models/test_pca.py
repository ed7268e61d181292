"""PCA 3DMM and the streamed PCA shared by the linear baselines, against numpy SVD references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.models import CapabilityError, Codes, load_model
from facefactor.models._checks import gaussian_fit
from facefactor.models.pca import (
    PCAConfig,
    PCAModel,
    RowSource,
    principal_components,
)

FACES = np.array([[0, 1, 2], [1, 2, 3]], dtype=np.int64)


def low_rank_faces(n: int, v: int, rank: int, seed: int = 0, decay: float = 0.7) -> np.ndarray:
    """(n, v, 3) float32 meshes around a 100 mm mean with ``rank`` modes of decaying size."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(scale=100.0, size=(v * 3,))
    modes = np.linalg.qr(rng.normal(size=(v * 3, rank)))[0] * (20.0 * decay ** np.arange(rank))
    coeffs = rng.normal(size=(n, rank))
    return (mean + coeffs @ modes.T).reshape(n, v, 3).astype(np.float32)


def svd_reference(x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, the first k right singular vectors (dim, k) and variances of the centred rows."""
    x = x.reshape(len(x), -1).astype(np.float64)
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    return mean, vt[:k].T, s[:k] ** 2 / (len(x) - 1)


def aligned(basis: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``basis`` with each column's sign matched to ``ref``."""
    return basis * np.sign(np.sum(basis * ref, axis=0))


@pytest.mark.parametrize("solver", ["exact", "randomized"])
def test_full_rank_reconstructs_training_data(solver: str) -> None:
    verts = low_rank_faces(12, 30, rank=20)  # centred rank is n - 1 = 11
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=11, solver=solver))
    x = torch.from_numpy(verts)
    assert torch.allclose(model.reconstruct(x), x, atol=1e-4, rtol=0)


@pytest.mark.parametrize("n, v, solver", [(40, 30, "exact"),       # Gram path (n < 3V)
                                          (200, 20, "exact"),      # covariance path (3V < n)
                                          (200, 60, "randomized")])
def test_matches_numpy_svd(n: int, v: int, solver: str) -> None:
    verts = low_rank_faces(n, v, rank=30, seed=1)
    k = 8
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=k, solver=solver, power_iters=4))
    mean, basis, var = svd_reference(verts, k)
    got = model.basis.double().numpy()
    np.testing.assert_allclose(model.mean.double().numpy().ravel(), mean, atol=1e-4)
    np.testing.assert_allclose(aligned(got, basis), basis, atol=1e-5)
    np.testing.assert_allclose(model.variances.double().numpy(), var, rtol=1e-5)
    np.testing.assert_allclose(got.T @ got, np.eye(k), atol=1e-6)


@pytest.mark.parametrize("center", [True, False])
def test_streamed_blocks_equal_one_block(center: bool) -> None:
    verts = low_rank_faces(37, 25, rank=15, seed=2)
    idx = np.array([3, 0, 5, 36, 7, 8, 1, 2, 20, 21, 30, 11, 12, 13, 33, 34, 4])
    one = principal_components(RowSource(verts, idx), 6, center=center, solver="exact")
    small = RowSource(verts, idx, chunk_bytes=8 * 75 * 3)  # 3 rows a block
    assert small.block_rows == 3
    many = principal_components(small, 6, center=center, solver="exact")
    np.testing.assert_allclose(many.basis, one.basis, atol=1e-10)
    np.testing.assert_allclose(many.sq_singular, one.sq_singular, rtol=1e-10)
    # and against the numpy SVD of exactly these rows
    x = verts[idx].reshape(len(idx), -1).astype(np.float64)
    x = x - x.mean(axis=0) if center else x
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    np.testing.assert_allclose(aligned(many.basis, vt[:6].T), vt[:6].T, atol=1e-8)
    np.testing.assert_allclose(many.sq_singular, s[:6] ** 2, rtol=1e-9)


def test_fit_on_memmap_subset_equals_in_memory(tmp_path) -> None:
    verts = low_rank_faces(30, 20, rank=12, seed=3)
    np.save(tmp_path / "v.npy", verts)
    mm = np.load(tmp_path / "v.npy", mmap_mode="r")
    idx = np.arange(0, 30, 2)
    a = PCAModel.fit(mm, FACES, PCAConfig(latent=5), indices=idx)
    b = PCAModel.fit(verts[idx], FACES, PCAConfig(latent=5))
    assert torch.equal(a.basis, b.basis) and torch.equal(a.mean, b.mean)


def test_encode_is_least_squares_and_batched_equals_single() -> None:
    verts = low_rank_faces(25, 20, rank=12, seed=4)
    model = PCAModel.fit(verts[:20], FACES, PCAConfig(latent=6))
    test = torch.from_numpy(verts[20:])
    codes = model.encode(test).latent
    basis, mean = model.basis.double().numpy(), model.mean.double().numpy().ravel()
    ref = np.linalg.lstsq(basis, (test.double().numpy().reshape(5, -1) - mean).T, rcond=None)[0].T
    np.testing.assert_allclose(codes.double().numpy(), ref, atol=1e-3)
    for i in range(5):
        assert torch.allclose(model.encode(test[i:i + 1]).latent, codes[i:i + 1], atol=1e-4)
    # decode of the codes is the orthogonal projection: residual orthogonal to the basis
    resid = (test - model.decode(Codes(latent=codes))).double().reshape(5, -1).numpy()
    np.testing.assert_allclose(resid @ basis, 0.0, atol=1e-2)


def test_sample_follows_component_variances() -> None:
    verts = low_rank_faces(40, 20, rank=10, seed=5)
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=4))
    g = torch.Generator().manual_seed(0)
    codes = model.sample(20000, g).latent
    assert codes.shape == (20000, 4)
    np.testing.assert_allclose(codes.var(dim=0).numpy(), model.variances.numpy(), rtol=0.05)
    again = model.sample(20000, torch.Generator().manual_seed(0)).latent
    assert torch.equal(codes, again)
    assert model.decode(model.sample(3)).shape == (3, 20, 3)
    assert model.sample(0).latent.shape == (0, 4)


def test_does_not_disentangle() -> None:
    verts = low_rank_faces(10, 20, rank=10)
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=3))
    codes = model.encode(torch.from_numpy(verts[:2]))
    assert model.supports("reconstruct") and model.supports("sample")
    assert not model.supports("disentangle")
    with pytest.raises(CapabilityError, match="does not disentangle"):
        model.identity_mesh(codes)
    with pytest.raises(CapabilityError, match="does not disentangle"):
        model.expression_mesh(codes)


def test_save_load_round_trip(tmp_path) -> None:
    verts = low_rank_faces(15, 20, rank=10)
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=5))
    model.save(tmp_path / "run")
    loaded = load_model(tmp_path / "run")
    assert isinstance(loaded, PCAModel) and loaded.config == model.config
    x = torch.from_numpy(verts[:4])
    assert torch.equal(loaded.encode(x).latent, model.encode(x).latent)
    assert torch.equal(loaded.reconstruct(x), model.reconstruct(x))
    assert torch.equal(loaded.faces, torch.from_numpy(FACES))
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(loaded.sample(5, g1).latent, model.sample(5, g2).latent)


def test_explained_variance_ratio_sums_to_one_at_full_rank() -> None:
    verts = low_rank_faces(9, 20, rank=20)
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=8))
    assert abs(float(model.explained_variance_ratio.sum()) - 1.0) < 1e-5


def test_bad_input_raises() -> None:
    verts = low_rank_faces(10, 20, rank=3)
    with pytest.raises(ValueError, match="at most 9"):
        PCAModel.fit(verts, FACES, PCAConfig(latent=10))
    for solver in ("exact", "randomized"):
        with pytest.raises(ValueError, match="numerical rank 3"):
            PCAModel.fit(verts, FACES, PCAConfig(latent=5, solver=solver, oversample=2))
    with pytest.raises(ValueError, match="solver"):
        PCAModel.fit(verts, FACES, PCAConfig(latent=2, solver="qr"))
    with pytest.raises(ValueError, match="appears more than once"):
        PCAModel.fit(verts, FACES, PCAConfig(latent=2), indices=[0, 1, 2, 2])
    with pytest.raises(ValueError, match=r"shape \(N, V, 3\)"):
        PCAModel.fit(verts[:, :, :2], FACES, PCAConfig(latent=2))
    bad = verts.copy()
    bad[4, 0, 0] = np.nan
    with pytest.raises(ValueError, match="sample 4 has non-finite"):
        PCAModel.fit(bad, FACES, PCAConfig(latent=2))
    model = PCAModel.fit(verts, FACES, PCAConfig(latent=2))
    with pytest.raises(ValueError, match=r"shape \(B, 20, 3\)"):
        model.encode(torch.zeros(2, 19, 3))
    with pytest.raises(TypeError, match="torch.Tensor"):
        model.encode(verts)
    with pytest.raises(ValueError, match="latent codes of shape"):
        model.decode(Codes(latent=torch.zeros(2, 3)))


def test_gaussian_fit_matches_numpy_cov() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 4)) @ rng.normal(size=(4, 4))
    mean, factor = gaussian_fit(x)
    np.testing.assert_allclose(mean, x.mean(axis=0))
    np.testing.assert_allclose(factor @ factor.T, np.cov(x, rowvar=False), atol=1e-10)
    _, f2 = gaussian_fit(x[:3])  # rank-deficient covariance: still a valid factor
    np.testing.assert_allclose(f2 @ f2.T, np.cov(x[:3], rowvar=False), atol=1e-10)
