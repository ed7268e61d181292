"""Cluster quality of codes: the mean silhouette score (Rousseeuw 1987), Euclidean.

For sample i with label c, a(i) is the mean distance to the other members of c, b(i) the
smallest mean distance to the members of any other cluster, and
``s(i) = (b(i) - a(i)) / max(a(i), b(i))``; a sample alone in its cluster has s(i) = 0 (the
convention of Rousseeuw and of scikit-learn). The score is the mean of s(i) over all samples,
in [-1, 1]: near 1 for compact, well separated clusters, near 0 for overlapping ones.

Used to put a number on the "clusters" of the t-SNE pictures of Taherkhani et al. 2023, Fig. 3.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from facefactor.metrics._common import check_finite, to_numpy

__all__ = ["silhouette_samples", "silhouette_score"]


def _pairwise_distances(x: np.ndarray, block: int = 1024) -> np.ndarray:
    """(N, N) Euclidean distances, blocked, clipped at 0 before the square root."""
    sq = np.einsum("nd,nd->n", x, x)
    out = np.empty((x.shape[0], x.shape[0]), dtype=np.float64)
    for s in range(0, x.shape[0], block):
        d2 = sq[s:s + block, None] + sq[None, :] - 2.0 * (x[s:s + block] @ x.T)
        np.sqrt(np.maximum(d2, 0.0), out=out[s:s + block])
    np.fill_diagonal(out, 0.0)
    return out


def _check(x: Any, labels: Any) -> tuple[np.ndarray, np.ndarray]:
    arr = to_numpy(x, "x")
    if arr.ndim != 2:
        raise ValueError(f"x: expected shape (N, D), got {tuple(arr.shape)}")
    check_finite(arr, "x")
    lab = np.asarray(to_numpy(labels, "labels", dtype=None))
    if lab.ndim != 1 or lab.shape[0] != arr.shape[0]:
        raise ValueError(f"labels: expected shape ({arr.shape[0]},) to match x, got {tuple(lab.shape)}")
    _, inv = np.unique(lab, return_inverse=True)
    k = int(inv.max()) + 1 if inv.size else 0
    if k < 2 or k > arr.shape[0] - 1:
        raise ValueError(f"labels: expected between 2 and N - 1 = {arr.shape[0] - 1} distinct "
                         f"labels, got {k}")
    return arr, inv.astype(np.int64)


def silhouette_samples(x: Any, labels: Any) -> np.ndarray:
    """Silhouette s(i) of every sample.

    Args:
        x: (N, D) float, the codes (numpy or torch; computed in float64).
        labels: (N,) any hashable labels (ints, strings); 2 <= distinct labels <= N - 1.

    Returns:
        (N,) float64 in [-1, 1]; 0 for a sample alone in its cluster.

    Raises:
        ValueError: wrong shapes, non-finite x, or too few / too many distinct labels.
    """
    arr, inv = _check(x, labels)
    n = arr.shape[0]
    k = int(inv.max()) + 1
    dist = _pairwise_distances(arr)                                   # (N, N)
    onehot = np.zeros((n, k), dtype=np.float64)
    onehot[np.arange(n), inv] = 1.0
    counts = onehot.sum(0)                                            # (K,)
    sums = dist @ onehot                                              # (N, K) distance sums per cluster
    own = counts[inv]
    a = sums[np.arange(n), inv] / np.maximum(own - 1.0, 1.0)
    means = sums / counts[None, :]
    means[np.arange(n), inv] = np.inf
    b = means.min(1)
    denom = np.maximum(a, b)
    s = np.where(denom > 0, (b - a) / np.where(denom > 0, denom, 1.0), 0.0)
    return np.where(own > 1, s, 0.0)


def silhouette_score(x: Any, labels: Any) -> float:
    """Mean silhouette score of ``x`` clustered by ``labels`` (Euclidean).

    Args:
        x: (N, D) float, the codes (numpy or torch; computed in float64).
        labels: (N,) labels; 2 <= distinct labels <= N - 1.

    Returns:
        The mean of :func:`silhouette_samples`, in [-1, 1].

    Raises:
        ValueError: as :func:`silhouette_samples`.
    """
    return float(silhouette_samples(x, labels).mean())
