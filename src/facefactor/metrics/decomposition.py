"""Decomposition (disentanglement) metrics: E_id, E_exp (Jiang et al. 2019), E_dis, AVD_neu (Gu 2024).

The inputs are meshes a model *extracted*: identity meshes (the face with its expression removed,
``FaceModel.identity_mesh``) and expression meshes (the expression placed on the mean face,
``FaceModel.expression_mesh``), one per test sample, with the sample's identity or expression
label. A good decomposition gives the same identity mesh for every expression of a person and
the same expression mesh for every person showing an expression.

All distances are in the units of the input (mm). Inputs are numpy or torch, computed in float64.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from facefactor.metrics._common import as_labels, as_vertex_batch, positive_int, vertex_pair
from facefactor.metrics.summary import summarize

__all__ = [
    "GroupedError",
    "mesh_set_deviation",
    "identity_error",
    "expression_error",
    "centroid_distance",
    "disentanglement_error",
    "neutral_distance",
]


@dataclass(frozen=True)
class GroupedError:
    """One metric value per group (an identity or an expression).

    Attributes:
        values: (G,) float64, one value per group.
        groups: (G,) the group labels, sorted (``np.unique`` order).
        sizes: (G,) int64, the number of meshes in each group.
        skipped: labels of groups left out for having fewer than ``min_size`` meshes.
    """

    values: np.ndarray
    groups: np.ndarray
    sizes: np.ndarray
    skipped: tuple = ()

    @property
    def mean(self) -> float:
        return float(self.values.mean())

    @property
    def median(self) -> float:
        return float(np.median(self.values))

    def summary(self) -> dict[str, float | int]:
        """:func:`facefactor.metrics.summarize` of the per-group values."""
        return summarize(self.values)


def mesh_set_deviation(meshes: Any) -> float:
    """The standard deviation operator sigma of Jiang et al. 2019, eq. (9), of one set of meshes.

    ``sigma({x^k}) = (1 / V) sum_v sqrt( (1 / K) sum_k ||x_v^k - mean_k x_v^k||^2 )``:
    per vertex, the root-mean-square distance of the K positions to their mean (a population
    standard deviation of the 3D point), averaged over vertices ("this metric adopts vertex
    distance"). In mm. A single mesh gives 0.

    Args:
        meshes: (K, V, 3) float, K >= 1 meshes of one topology.

    Returns:
        float.

    Raises:
        ValueError: bad shape, K = 0, NaN or inf.
    """
    x, batched = as_vertex_batch(meshes, "meshes")
    if not batched:
        raise ValueError(f"meshes: expected shape (K, V, 3), got {tuple(x.shape[1:])}")
    if x.shape[0] == 0:
        raise ValueError("meshes: expected at least one mesh, got K = 0")
    return float(_deviation(x))


def _centred(x: np.ndarray) -> np.ndarray:
    # relative to the first mesh first, so identical meshes give exact zeros
    r = x - x[:1]
    return r - r.mean(axis=0, keepdims=True)


def _deviation(x: np.ndarray) -> float:
    dev = _centred(x)
    return float(np.sqrt((dev**2).sum(axis=-1).mean(axis=0)).mean())


def _mean_centroid_distance(x: np.ndarray) -> float:
    return float(np.linalg.norm(_centred(x), axis=-1).mean())


def _grouped(meshes: Any, labels: Any, min_size: int, fn, what: str) -> GroupedError:
    x, batched = as_vertex_batch(meshes, "meshes")
    if not batched:
        raise ValueError(f"meshes: expected shape (N, V, 3), got {tuple(x.shape[1:])}")
    lab = as_labels(labels, x.shape[0], "labels")
    min_size = positive_int(min_size, "min_size")
    uniq, inverse = np.unique(lab, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    counts = np.bincount(inverse, minlength=uniq.size)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    values, groups, sizes, skipped = [], [], [], []
    for g in range(uniq.size):
        idx = order[starts[g]:starts[g] + counts[g]]
        if counts[g] < min_size:
            skipped.append(uniq[g].item() if hasattr(uniq[g], "item") else uniq[g])
            continue
        values.append(fn(x[idx]))
        groups.append(g)
        sizes.append(counts[g])
    if not values:
        raise ValueError(f"{what}: no group has at least {min_size} meshes "
                         f"({uniq.size} groups, largest has {int(counts.max()) if counts.size else 0})")
    return GroupedError(np.asarray(values, dtype=np.float64), uniq[np.asarray(groups, dtype=np.int64)],
                        np.asarray(sizes, dtype=np.int64), tuple(skipped))


def identity_error(identity_meshes: Any, identity_labels: Any, *, min_size: int = 2) -> GroupedError:
    """E_id (Jiang et al. 2019, eq. 9): the spread of extracted identity meshes of one person.

    For each test identity, the identity meshes the model extracts from each of its K
    (expressive) samples; ``E_id(identity) = sigma({M_id^k})`` with sigma from
    :func:`mesh_set_deviation`. Jiang's table reports mean and median over identities.

    Args:
        identity_meshes: (N, V, 3) float, one extracted identity mesh per test sample.
        identity_labels: (N,) identity of each sample (int or str).
        min_size: groups with fewer meshes are skipped (a single mesh has deviation 0, which
            says nothing); they are listed in ``GroupedError.skipped``.

    Returns:
        GroupedError over identities.

    Raises:
        ValueError: bad shapes, or no identity with ``min_size`` samples.
    """
    return _grouped(identity_meshes, identity_labels, min_size, _deviation, "identity_error")


def expression_error(expression_meshes: Any, expression_labels: Any, *, min_size: int = 2) -> GroupedError:
    """E_exp (Jiang et al. 2019, eq. 9): the spread of extracted expression meshes of one expression.

    For each expression, the expression meshes (expression on the mean face) the model extracts
    from the samples of that expression across test identities; ``E_exp(expression) =
    sigma({N_exp^j})``, then mean / median over expressions.

    Args:
        expression_meshes: (N, V, 3) float, one extracted expression mesh per test sample.
        expression_labels: (N,) expression of each sample.
        min_size: see :func:`identity_error`.

    Returns:
        GroupedError over expressions.

    Raises:
        ValueError: bad shapes, or no expression with ``min_size`` samples.
    """
    return _grouped(expression_meshes, expression_labels, min_size, _deviation, "expression_error")


def centroid_distance(meshes: Any) -> float:
    """Mean over meshes and vertices of the distance to the set's centroid mesh (Gu eq. 3.10's inner term).

    ``(1 / K) sum_k (1 / V) sum_v ||x_v^k - mean_k x_v^k||_2``.

    Args:
        meshes: (K, V, 3) float.

    Returns:
        float (mm).
    """
    x, batched = as_vertex_batch(meshes, "meshes")
    if not batched or x.shape[0] == 0:
        raise ValueError(f"meshes: expected shape (K, V, 3) with K >= 1, got {tuple(np.shape(x))}")
    return _mean_centroid_distance(x)


def disentanglement_error(identity_meshes: Any, identity_labels: Any, *, min_size: int = 2) -> GroupedError:
    """E_dis (Gu 2024, eq. 3.10): consistency of the neutrals extracted from one person's expressions.

    Gu writes ``E_dis = sigma(||X_hat_(i,a) - X_bar_(i,a)||_2)`` with ``X_bar`` the mean of the K
    extracted identity shapes of identity i. The operator sigma is not spelled out; we take,
    per identity, the mean over its K extracted neutrals of their average
    vertex distance to the centroid (:func:`centroid_distance`), then mean and median over
    identities. Unlike Jiang's E_id (a per-vertex RMS over k), this averages plain distances, so
    E_dis <= E_id for the same meshes.

    Args:
        identity_meshes: (N, V, 3) float extracted identity (neutral) meshes, one per sample.
        identity_labels: (N,) identity of each sample.
        min_size: see :func:`identity_error`.

    Returns:
        GroupedError over identities.
    """
    return _grouped(identity_meshes, identity_labels, min_size, _mean_centroid_distance,
                    "disentanglement_error")


def neutral_distance(pred_neutrals: Any, true_neutrals: Any) -> np.ndarray | float:
    """AVD_neu (Gu 2024, eq. 3.11): average vertex distance of an extracted neutral to the true one.

    ``AVD_neu = (1 / n) sum_v ||X_(i,a) - X_hat_(i,a)||_2`` per sample, n the vertex count; the
    caller pairs each sample's extracted identity mesh with its identity's ground-truth neutral
    (e.g. ``store.vertices[store.neutral_index(identity)]``). Gu reports mean +- std and median
    over samples.

    Args:
        pred_neutrals: (V, 3) or (N, V, 3) float extracted identity meshes.
        true_neutrals: same shape, the ground-truth neutral of each sample's identity.

    Returns:
        float or (N,) float64, mm.
    """
    p, g, batched = vertex_pair(pred_neutrals, true_neutrals, "pred_neutrals", "true_neutrals")
    d = np.linalg.norm(p - g, axis=-1).mean(axis=-1)
    return d if batched else float(d[0])
