"""Cumulative error curves; compactness, generalisation and specificity of PCA."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.metrics import cumulative_error_curve, fit_pca, model_curves, pca_curves, specificity


def test_cumulative_error_curve_known_values():
    e = np.array([[0.0, 0.5, 1.0, 2.0], [3.0, 0.5, 0.5, 4.0]])
    c = cumulative_error_curve(e, [0.0, 0.5, 1.0, 10.0])
    assert c.tolist() == [1 / 8, 4 / 8, 5 / 8, 1.0]
    naive = [sum(x <= t for x in e.ravel()) / e.size for t in (0.7, 2.5)]
    assert cumulative_error_curve(e, [0.7, 2.5]).tolist() == naive
    with pytest.raises(ValueError, match="non-negative"):
        cumulative_error_curve([-1.0], [1.0])


def _low_rank_data(rng, n, rank=3, v=10, noise=0.0):
    mean = rng.standard_normal((v, 3))
    basis = rng.standard_normal((rank, v, 3))
    scale = np.array([5.0, 2.0, 1.0, 0.5, 0.2])[:rank]
    z = rng.standard_normal((n, rank)) * scale
    return mean + np.einsum("nk,kvc->nvc", z, basis) + noise * rng.standard_normal((n, v, 3))


def test_pca_reconstructs_its_span_and_matches_covariance(rng):
    x = _low_rank_data(rng, 40)
    b = fit_pca(x)
    np.testing.assert_allclose(b.reconstruct(x, 3), x, atol=1e-10)
    flat = x.reshape(40, -1)
    eig = np.sort(np.linalg.eigvalsh(np.cov(flat.T)))[::-1]
    np.testing.assert_allclose(b.variances[:3], eig[:3], rtol=1e-9)
    assert b.total_variance == pytest.approx(eig.sum(), rel=1e-9)
    comps = b.components.reshape(b.components.shape[0], -1)[:3]
    np.testing.assert_allclose(comps @ comps.T, np.eye(3), atol=1e-10)


def test_pca_curves_on_low_rank_data(rng):
    x = _low_rank_data(rng, 60, noise=0.01)
    train, test = x[:45], x[45:]
    c = pca_curves(train, test, [0, 1, 2, 3, 10], n_samples=50, seed=0)
    assert c.compactness[0] == 0.0 and np.all(np.diff(c.compactness) >= 0)
    assert c.compactness[3] > 0.999
    assert np.all(np.diff(c.generalisation) <= 1e-12)
    assert c.generalisation[3] < 0.05 < c.generalisation[0]
    # L = 0: every sample is the mean face
    assert c.specificity[0] == pytest.approx(specificity(train.mean(0)[None], train, candidates=None).value)
    assert set(c.as_dict()) == {"components", "compactness", "generalisation", "generalisation_median",
                                "specificity"}


def test_model_curves_with_pca_closure_equals_pca_curves(rng):
    x = _low_rank_data(rng, 30, noise=0.05)
    train, test = x[:24], x[24:]
    basis = fit_pca(train)

    class Fit:
        def __init__(self, n):
            self.n = n

        def reconstruct(self, verts):
            return basis.reconstruct(verts, self.n)

        def sample(self, n, rng):
            return basis.sample(n, self.n, seed=rng)

    a = pca_curves(train, test, [1, 2, 5], n_samples=20, seed=7)
    b = model_curves(Fit, [1, 2, 5], train, test, n_samples=20, seed=7)
    np.testing.assert_allclose(b.compactness, a.compactness, rtol=1e-9)
    np.testing.assert_allclose(b.generalisation, a.generalisation, rtol=1e-12)
    np.testing.assert_allclose(b.specificity, a.specificity, rtol=1e-12)


def test_bad_input(rng):
    x = _low_rank_data(rng, 5)
    with pytest.raises(ValueError, match="at most 4"):
        fit_pca(x, 9)
    with pytest.raises(ValueError, match="components"):
        pca_curves(x, x, [])
    with pytest.raises(ValueError, match="n_components"):
        fit_pca(x).reconstruct(x, 7)
