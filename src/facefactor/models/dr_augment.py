"""DR augmentation of training identities (Jiang et al. 2019, §3.4, supplement D).

FaceWarehouse has 150 subjects, too few for the identity branch, so Jiang et al. make new
neutral faces from combinations of ``m`` training identities' deformation representations (DR,
:mod:`facefactor.geometry.dr`): for each new face a bootstrap sample of ``m`` identities (drawn
with replacement) and a weight vector drawn in polar (hyperspherical) coordinates,

    r ~ U(0.5, 1.2),    theta_1, ..., theta_{m-1} ~ U(0, pi / 2),
    a_1 = r cos theta_1,   a_k = r sin theta_1 ... sin theta_{k-1} cos theta_k,
    a_m = r sin theta_1 ... sin theta_{m-1},

so ``a`` lies in the positive orthant with ``|a| = r``; the new DR feature is the weighted
combination of the ``m`` features and the new mesh its DR inverse. With m = 5 they make 2,000.

The weights do not sum to one (``sum a_i`` lies in [r, r sqrt(m)]), so what is combined matters.
We combine the *deviations from the reference*: with the DR reference the mean neutral face,
whose own feature is the identity ``(0, 0, 0, 1, 0, 0, 1, 0, 1)``,

    f_new = f_ref + sum_i a_i (f_{p_i} - f_ref),

i.e. the rotation vectors and ``S - I`` are combined (the form that is zero at the reference).
Combining the raw 9-vectors instead would scale every ``S`` by ``sum a_i`` (up to 2.7 for m = 5),
an overall scaling of the face rather than a new identity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from facefactor.geometry.dr import IDENTITY_FEATURE, DRSolver

__all__ = [
    "AugmentedIdentities",
    "polar_to_cartesian",
    "polar_weights",
    "combine_dr_features",
    "augment_identities",
]


def polar_to_cartesian(r: Any, angles: Any) -> np.ndarray:
    """Hyperspherical to Cartesian coordinates.

    Args:
        r: (n,) float radii.
        angles: (n, m - 1) float angles ``theta_1 .. theta_{m-1}`` (m >= 1; zero columns for m = 1).

    Returns:
        (n, m) float64: ``a_k = r prod_{j<k} sin(theta_j) cos(theta_k)`` for k < m and
        ``a_m = r prod_{j<m} sin(theta_j)``; ``|a| = |r|``.

    Raises:
        ValueError: for mismatched shapes.
    """
    r = np.asarray(r, dtype=np.float64)
    th = np.asarray(angles, dtype=np.float64)
    if r.ndim != 1 or th.ndim != 2 or th.shape[0] != r.shape[0]:
        raise ValueError(f"expected r of shape (n,) and angles of shape (n, m - 1), got {r.shape} and {th.shape}")
    n, k = th.shape
    sin_prefix = np.ones((n, k + 1))
    if k:
        sin_prefix[:, 1:] = np.cumprod(np.sin(th), axis=1)  # prod_{j<=k} sin theta_j
    out = np.empty((n, k + 1))
    out[:, :k] = sin_prefix[:, :k] * np.cos(th)
    out[:, k] = sin_prefix[:, k]
    return out * r[:, None]


def polar_weights(n: int, m: int, rng: np.random.Generator, r_range: Sequence[float] = (0.5, 1.2),
                  angle_range: Sequence[float] = (0.0, np.pi / 2)) -> np.ndarray:
    """``n`` weight vectors of Jiang et al.'s polar draw (§3.4).

    Args:
        n: number of vectors.
        m: identities combined per vector (>= 1).
        rng: numpy generator.
        r_range: the radius's uniform range.
        angle_range: every angle's uniform range.

    Returns:
        (n, m) float64 weights, non-negative for angles in [0, pi/2], with norm in ``r_range``.

    Raises:
        ValueError: for n < 0, m < 1 or an empty range.
    """
    if n < 0 or m < 1:
        raise ValueError(f"polar_weights: expected n >= 0 and m >= 1, got n={n}, m={m}")
    (r0, r1), (t0, t1) = r_range, angle_range
    if not (r1 >= r0 and t1 >= t0):
        raise ValueError(f"polar_weights: expected increasing ranges, got r {tuple(r_range)}, "
                         f"angles {tuple(angle_range)}")
    r = rng.uniform(r0, r1, size=n)
    angles = rng.uniform(t0, t1, size=(n, m - 1))
    return polar_to_cartesian(r, angles)


def combine_dr_features(features: Any, picks: Any, weights: Any, base: Any = IDENTITY_FEATURE) -> np.ndarray:
    """``base + sum_i weights[:, i] (features[picks[:, i]] - base)``.

    Args:
        features: (I, V, 9) float DR features of the identities to combine.
        picks: (n, m) int rows of ``features``.
        weights: (n, m) float.
        base: (9,) or (V, 9) the reference's feature (the combination's origin).

    Returns:
        (n, V, 9) float64.

    Raises:
        ValueError: for mismatched shapes or out-of-range picks.
    """
    f = np.asarray(features, dtype=np.float64)
    p = np.asarray(picks)
    w = np.asarray(weights, dtype=np.float64)
    if f.ndim != 3 or p.ndim != 2 or w.shape != p.shape:
        raise ValueError(f"expected features (I, V, 9), picks (n, m) and weights (n, m), got "
                         f"{f.shape}, {p.shape} and {w.shape}")
    if p.size and (p.min() < 0 or p.max() >= f.shape[0]):
        raise ValueError(f"picks must lie in [0, {f.shape[0]}), found [{p.min()}, {p.max()}]")
    b = np.broadcast_to(np.asarray(base, dtype=np.float64), f.shape[1:])
    dev = (f - b).reshape(f.shape[0], -1)  # (I, V*9)
    # sum over the m picks, one identity at a time (no (n, m, V, 9) temporary)
    out = np.zeros((p.shape[0], dev.shape[1]))
    for i in range(p.shape[1]):
        out += w[:, i:i + 1] * dev[p[:, i]]
    return out.reshape((p.shape[0],) + f.shape[1:]) + b


@dataclass(frozen=True)
class AugmentedIdentities:
    """New neutral faces made by :func:`augment_identities`.

    Attributes:
        vertices: (n, V, 3) float64 meshes (the reference's topology and vertex order, its centroid).
        weights: (n, m) float64 the combination weights.
        picks: (n, m) int64 which training identities each combines (rows of the given features).
    """

    vertices: np.ndarray
    weights: np.ndarray
    picks: np.ndarray


def augment_identities(solver: DRSolver, neutral_features: Any, n: int = 2000, m: int = 5, *,
                       r_range: Sequence[float] = (0.5, 1.2), seed: int = 0, chunk: int = 128
                       ) -> AugmentedIdentities:
    """Jiang et al.'s DR augmentation: ``n`` new neutral faces from ``m``-identity combinations.

    Args:
        solver: the :class:`DRSolver` of the DR reference (the mean neutral face).
        neutral_features: (I, V, 9) DR features of the training identities' neutral faces
            relative to ``solver``'s reference.
        n: number of new faces.
        m: identities per combination (a bootstrap sample: drawn with replacement).
        r_range: range of the weight vector's norm.
        seed: seeds the draw (the same seed gives the same faces).
        chunk: faces reconstructed per batched DR inverse.

    Returns:
        :class:`AugmentedIdentities`.

    Raises:
        ValueError: for no identities, n < 0 or m < 1, or features of the wrong shape.
    """
    f = np.asarray(neutral_features, dtype=np.float64)
    if f.ndim != 3 or f.shape[1:] != (solver.num_vertices, 9):
        raise ValueError(f"expected neutral_features of shape (I, {solver.num_vertices}, 9), got {f.shape}")
    if f.shape[0] < 1:
        raise ValueError("augment_identities: no identities to combine")
    if n < 0 or m < 1:
        raise ValueError(f"augment_identities: expected n >= 0 and m >= 1, got n={n}, m={m}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD4A6]))
    weights = polar_weights(n, m, rng, r_range)
    picks = rng.integers(0, f.shape[0], size=(n, m), dtype=np.int64)
    verts = np.empty((n, solver.num_vertices, 3))
    for s in range(0, n, max(1, chunk)):
        sl = slice(s, min(n, s + max(1, chunk)))
        verts[sl] = solver.vertices(combine_dr_features(f, picks[sl], weights[sl]))
    return AugmentedIdentities(vertices=verts, weights=weights, picks=picks)
