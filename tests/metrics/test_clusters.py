"""Silhouette score against a naive per-sample loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.metrics.clusters import silhouette_samples, silhouette_score


def _naive(x: np.ndarray, labels: np.ndarray) -> np.ndarray:
    n = len(x)
    out = np.zeros(n)
    for i in range(n):
        own = [j for j in range(n) if labels[j] == labels[i] and j != i]
        if not own:
            continue
        a = np.mean([np.linalg.norm(x[i] - x[j]) for j in own])
        b = min(np.mean([np.linalg.norm(x[i] - x[j]) for j in range(n) if labels[j] == c])
                for c in set(labels.tolist()) if c != labels[i])
        out[i] = (b - a) / max(a, b)
    return out


def test_matches_naive_loop():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 5))
    labels = rng.integers(0, 4, size=40)
    np.testing.assert_allclose(silhouette_samples(x, labels), _naive(x, labels), atol=1e-10)
    assert silhouette_score(x, labels) == pytest.approx(_naive(x, labels).mean(), abs=1e-10)


def test_singleton_cluster_and_string_labels():
    x = np.array([[0.0, 0], [0.1, 0], [5, 0], [5.1, 0], [10, 0]])
    labels = np.array(["a", "a", "b", "b", "c"])
    s = silhouette_samples(x, labels)
    assert s[4] == 0.0
    np.testing.assert_allclose(s, _naive(x, labels), atol=1e-12)


def test_known_values():
    # Two points per cluster at distance 1, clusters 10 apart along a line: s = (b - a) / b.
    x = np.array([[0.0], [1.0], [10.0], [11.0]])
    s = silhouette_samples(x, [0, 0, 1, 1])
    # point 0: a = 1, b = mean(10, 11) = 10.5; point 1: a = 1, b = mean(9, 10) = 9.5
    np.testing.assert_allclose(s, [9.5 / 10.5, 8.5 / 9.5, 8.5 / 9.5, 9.5 / 10.5])


def test_separated_high_mixed_low_and_torch_input():
    rng = np.random.default_rng(1)
    centres = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]])
    labels = np.repeat(np.arange(3), 30)
    x = centres[labels] + rng.normal(size=(90, 2))
    assert silhouette_score(torch.from_numpy(x), labels) > 0.85
    assert abs(silhouette_score(x, rng.permutation(labels))) < 0.1


def test_bad_input():
    with pytest.raises(ValueError, match=r"expected shape \(N, D\)"):
        silhouette_score(np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="labels: expected shape"):
        silhouette_score(np.zeros((5, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="distinct labels"):
        silhouette_score(np.zeros((5, 2)), np.zeros(5))
    with pytest.raises(ValueError, match="NaN or inf"):
        silhouette_score(np.full((4, 2), np.nan), [0, 0, 1, 1])
