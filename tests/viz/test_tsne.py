"""Exact t-SNE: affinities match their definition, clusters stay apart, seeds reproduce."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.metrics.clusters import silhouette_score
from facefactor.viz.tsne import tsne, tsne_affinities


def _clusters(n_per: int = 25, k: int = 4, d: int = 10, seed: int = 0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(scale=10.0, size=(k, d))
    labels = np.repeat(np.arange(k), n_per)
    return centres[labels] + rng.normal(size=(k * n_per, d)), labels


def test_affinities_match_perplexity():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 3))
    perp = 5.0
    p = tsne_affinities(x, perp)
    np.testing.assert_allclose(p, p.T)
    assert p.sum() == pytest.approx(1.0)
    assert np.all(np.diag(p) == 0)
    # Recover every conditional row from its own definition with a naive 1-D bisection.
    d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
    cond = np.zeros_like(d2)
    for i in range(len(x)):
        dj = np.delete(d2[i], i)
        lo, hi = 1e-8, 1e8
        for _ in range(200):
            b = np.sqrt(lo * hi)
            w = np.exp(-b * (dj - dj.min()))
            q = w / w.sum()
            h = -(q * np.log(np.maximum(q, 1e-300))).sum()
            lo, hi = (b, hi) if h > np.log(perp) else (lo, b)
        cond[i] = np.insert(q, i, 0.0)
    np.testing.assert_allclose(p, (cond + cond.T) / (2 * len(x)), atol=1e-6)


def test_separates_clusters_and_reproducible():
    x, labels = _clusters()
    y1 = tsne(x, perplexity=10.0, seed=3, n_iter=400)
    y2 = tsne(x, perplexity=10.0, seed=3, n_iter=400)
    y3 = tsne(x, perplexity=10.0, seed=4, n_iter=400)
    assert y1.shape == (100, 2)
    np.testing.assert_array_equal(y1, y2)
    assert not np.allclose(y1, y3)
    assert silhouette_score(y1, labels) > 0.8
    np.testing.assert_allclose(y1.mean(0), 0.0, atol=1e-8)


def test_bad_input():
    with pytest.raises(ValueError, match=r"shape \(N, D\) with N >= 4"):
        tsne(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="perplexity"):
        tsne(np.random.default_rng(0).normal(size=(10, 2)), perplexity=10.0)
    with pytest.raises(ValueError, match="NaN"):
        tsne(np.full((10, 2), np.nan), perplexity=3.0)
    with pytest.raises(TypeError, match="numeric"):
        tsne([["a", "b"]] * 5)
