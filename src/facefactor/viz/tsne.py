"""Exact t-SNE (van der Maaten & Hinton 2008) in numpy, for pictures of latent codes.

The algorithm of the paper and its reference implementation:

1. Affinities: for each point i a Gaussian bandwidth is found by bisection on its precision
   beta_i = 1 / (2 sigma_i^2) so that the entropy of p_{j|i} matches log(perplexity) (all rows
   bisected at once); P = (P_{j|i} + P_{i|j}) / 2N.
2. Low-dimensional affinities with a Student-t kernel: q_ij ∝ (1 + |y_i - y_j|^2)^-1.
3. Gradient descent on KL(P || Q), gradient ``4 Σ_j (p_ij - q_ij)(y_i - y_j)(1 + |y_i - y_j|^2)^-1``,
   with early exaggeration (P × 12 for the first 250 iterations), momentum 0.5 then 0.8, and
   per-coordinate adaptive gains (delta-bar-delta, +0.2 / × 0.8, floor 0.01).

Exact means O(N^2) memory and time per iteration: N = 2000 takes 32 MB per matrix and about a
minute for 1000 iterations on one core. The input is centred and scaled to unit mean squared
norm per feature set before the distances (scale only changes the bandwidths the bisection finds;
it keeps the bisection well conditioned).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["tsne", "tsne_affinities"]

_EXAGGERATION = 12.0
_EXAGGERATION_ITERS = 250
_MOMENTUM_SWITCH = 250


def _sq_distances(x: np.ndarray) -> np.ndarray:
    sq = np.einsum("nd,nd->n", x, x)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)
    np.maximum(d2, 0.0, out=d2)
    np.fill_diagonal(d2, 0.0)
    return d2


def tsne_affinities(x: np.ndarray, perplexity: float, *, tol: float = 1e-5,
                    max_steps: int = 100) -> np.ndarray:
    """Symmetric joint probabilities P of exact t-SNE.

    Args:
        x: (N, D) float64 points.
        perplexity: target perplexity of every conditional p_{.|i}, 1 <= perplexity < N.
        tol: tolerance on the entropy (nats) for the bisection.
        max_steps: bisection steps at most.

    Returns:
        (N, N) float64, symmetric, zero diagonal, summing to 1.
    """
    n = x.shape[0]
    d2 = _sq_distances(x)                                      # (N, N)
    target = np.log(perplexity)
    beta = np.ones(n)
    lo = np.full(n, -np.inf)
    hi = np.full(n, np.inf)
    off = ~np.eye(n, dtype=bool)
    # Shift each row by its smallest off-diagonal distance: exp(-beta (d - dmin)) cannot underflow
    # to all zeros, and the conditional probabilities are unchanged.
    dmin = np.where(off, d2, np.inf).min(1, keepdims=True)
    dsh = np.where(off, d2 - dmin, 0.0)
    for _ in range(max_steps):
        w = np.exp(-dsh * beta[:, None]) * off                # (N, N)
        z = w.sum(1)
        p = w / z[:, None]
        entropy = np.log(z) + beta * (p * dsh).sum(1)        # H = log Z + beta E[d]
        diff = entropy - target
        if np.all(np.abs(diff) < tol):
            break
        up = diff > 0                                          # too flat: raise beta
        lo = np.where(up, beta, lo)
        hi = np.where(up, hi, beta)
        beta = np.where(up, np.where(np.isinf(hi), beta * 2.0, (beta + hi) / 2.0),
                        np.where(np.isinf(lo), beta / 2.0, (beta + lo) / 2.0))
    w = np.exp(-dsh * beta[:, None]) * off
    p = w / w.sum(1, keepdims=True)
    p = (p + p.T) / (2.0 * n)
    return p


def tsne(x: Any, *, perplexity: float = 30.0, seed: int = 0, n_iter: int = 1000,
         learning_rate: float | None = None) -> np.ndarray:
    """Embed points in 2-D with exact t-SNE.

    Args:
        x: (N, D) float (numpy or torch; computed in float64), N >= 4.
        perplexity: effective number of neighbours, 1 <= perplexity < N; values above
            (N - 1) / 3 are allowed but give a blurred embedding.
        seed: seed of the initial layout (Gaussian, std 1e-4); the same seed and input give the
            same embedding on the same machine.
        n_iter: gradient steps (the first 250 with early exaggeration), >= 1.
        learning_rate: step size; default ``max(N / 12, 50)`` (Belkina et al. 2019).

    Returns:
        (N, 2) float64 embedding, centred at the origin.

    Raises:
        TypeError: x is not numeric.
        ValueError: x is not (N, D) with N >= 4, has NaN/inf, or perplexity / n_iter is out of range.
    """
    if type(x).__module__.split(".")[0] == "torch":
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"tsne: expected a numeric (N, D) array, got {type(x).__name__}") from exc
    if arr.ndim != 2 or arr.shape[0] < 4 or arr.shape[1] < 1:
        raise ValueError(f"tsne: expected x of shape (N, D) with N >= 4, D >= 1, got {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("tsne: x contains NaN or inf")
    n = arr.shape[0]
    if not (1.0 <= float(perplexity) < n):
        raise ValueError(f"tsne: expected 1 <= perplexity < N = {n}, got {perplexity}")
    if int(n_iter) < 1:
        raise ValueError(f"tsne: expected n_iter >= 1, got {n_iter}")
    lr = float(learning_rate) if learning_rate is not None else max(n / _EXAGGERATION, 50.0)
    if not lr > 0:
        raise ValueError(f"tsne: expected learning_rate > 0, got {learning_rate}")

    arr = arr - arr.mean(0)
    scale = np.sqrt((arr ** 2).sum(1).mean())
    if scale > 0:
        arr = arr / scale
    p = tsne_affinities(arr, float(perplexity))
    p = np.maximum(p, 1e-12)
    np.fill_diagonal(p, 0.0)

    rng = np.random.default_rng(seed)
    y = rng.normal(0.0, 1e-4, size=(n, 2))
    update = np.zeros_like(y)
    gains = np.ones_like(y)
    for it in range(int(n_iter)):
        exag = _EXAGGERATION if it < _EXAGGERATION_ITERS else 1.0
        momentum = 0.5 if it < _MOMENTUM_SWITCH else 0.8
        num = 1.0 / (1.0 + _sq_distances(y))                  # (N, N) Student-t kernel
        np.fill_diagonal(num, 0.0)
        q = np.maximum(num / num.sum(), 1e-12)
        w = (exag * p - q) * num                               # (N, N)
        grad = 4.0 * (w.sum(1)[:, None] * y - w @ y)           # (N, 2)
        same = (grad > 0) == (update > 0)
        gains = np.where(same, gains * 0.8, gains + 0.2)
        np.maximum(gains, 0.01, out=gains)
        update = momentum * update - lr * gains * grad
        y = y + update
        y = y - y.mean(0)
    return y
