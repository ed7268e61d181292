"""Surface sampling, closest points on a mesh, Chamfer distance and F-score.

Surface samples are stored as ``(face_index, bary)``: a triangle index and barycentric
coordinates within it. They depend only on the topology once drawn, so the *same* sample
positions can be read off every mesh of a topology with :func:`barycentric_interpolate`
(numpy or differentiable torch).

Distances are in the units of the input (millimetres throughout facefactor). Everything but
:func:`barycentric_interpolate` is numpy: torch tensors are accepted there but converted
(detached, no gradient).

Conventions:

* Chamfer distance follows Gu's thesis, eq. (4.13): the symmetric Chamfer distance is the
  **sum** of the two directed mean nearest-neighbour distances (not their average),
  ``SCD(A, B) = mean_i min_j |A_i - B_j| + mean_j min_i |B_j - A_i|``, with Euclidean
  (not squared) distances by default.
* F-score follows Tatarchenko et al. (2019): precision is the share of predicted points
  closer than ``tau`` (strictly) to the target set, recall the share of target points closer
  than ``tau`` to the prediction, ``F = 2 P R / (P + R)`` (0 where ``P + R = 0``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from scipy.spatial import cKDTree

from ._checks import check_points, check_triangles, is_torch

__all__ = [
    "sample_surface",
    "barycentric_interpolate",
    "sample_points",
    "face_areas",
    "closest_points_on_triangles",
    "closest_points_on_mesh",
    "MeshProjector",
    "MeshProjection",
    "chamfer_distance",
    "ChamferResult",
    "fscore",
    "FScoreResult",
]


# --------------------------------------------------------------------------------------------
# Seeds
# --------------------------------------------------------------------------------------------


def _rng(seed: Any) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(seed, (int, np.integer)):
        return np.random.default_rng(seed)
    raise TypeError(f"seed: expected None, an int or a numpy Generator, got {type(seed).__name__}")


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def face_areas(verts: Any, faces: Any) -> np.ndarray:
    """Triangle areas.

    Args:
        verts: (V, 3) float vertex positions.
        faces: (F, 3) int triangles.

    Returns:
        (F,) float64 areas.
    """
    v = check_points(verts, "verts")
    f = check_triangles(faces, v.shape[0])
    return _face_areas(v, f)


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)


def sample_surface(verts: Any, faces: Any, n: int, *, seed: Any = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` points uniformly (by area) on a triangle mesh surface.

    A triangle is chosen with probability proportional to its area, then a point uniformly
    inside it (the square-root-free "fold" of a unit square: ``u + v > 1 -> (1-u, 1-v)``).

    Args:
        verts: (V, 3) float vertex positions of the mesh that defines the areas.
        faces: (F, 3) int triangles.
        n: number of samples, >= 0.
        seed: None, an int, or a ``numpy.random.Generator``.

    Returns:
        face_index: (n,) int64 triangle of each sample.
        bary: (n, 3) float64 barycentric coordinates (non-negative, rows sum to 1), weights
            of ``faces[face_index, 0..2]``.

    Raises:
        ValueError: bad shapes, non-finite vertices, indices out of range, ``n < 0``, or a
            surface of zero total area.
    """
    v = check_points(verts, "verts")
    f = check_triangles(faces, v.shape[0])
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    rng = _rng(seed)
    area = _face_areas(v, f)
    total = float(area.sum())
    if not total > 0.0:
        raise ValueError("sample_surface: the mesh has zero total area")
    cdf = np.cumsum(area)
    cdf /= cdf[-1]
    face_index = np.searchsorted(cdf, rng.random(int(n)), side="right")
    np.minimum(face_index, f.shape[0] - 1, out=face_index)
    uv = rng.random((int(n), 2))
    fold = uv.sum(axis=1) > 1.0
    uv[fold] = 1.0 - uv[fold]
    bary = np.empty((int(n), 3))
    bary[:, 1:] = uv
    bary[:, 0] = 1.0 - uv.sum(axis=1)
    return face_index.astype(np.int64), bary


def barycentric_interpolate(verts: Any, faces: Any, face_index: Any, bary: Any) -> Any:
    """Evaluate per-vertex values at barycentric sample positions.

    Works for any per-vertex channels (positions, normals, colours). With torch input the
    result is a torch tensor on the input's device and dtype, differentiable in ``verts``
    (and in ``bary`` if it is a tensor that requires grad).

    Args:
        verts: (V, C) or (B, V, C) numpy array or torch tensor.
        faces: (F, 3) int triangles.
        face_index: (n,) int triangle of each sample.
        bary: (n, 3) float barycentric coordinates.

    Returns:
        (n, C) or (B, n, C), same array type as ``verts``.

    Raises:
        ValueError: bad shapes or indices out of range.
    """
    torch_in = is_torch(verts)
    shape = tuple(verts.shape)
    if len(shape) not in (2, 3):
        raise ValueError(f"verts: expected shape (V, C) or (B, V, C), got {shape}")
    nv = shape[-2]
    f = check_triangles(faces, nv)
    fi = face_index.detach().cpu().numpy() if is_torch(face_index) else np.asarray(face_index)
    if fi.ndim != 1:
        raise ValueError(f"face_index: expected shape (n,), got {tuple(fi.shape)}")
    if fi.size and not np.issubdtype(fi.dtype, np.integer):
        raise TypeError(f"face_index: expected integers, got dtype {fi.dtype}")
    fi = fi.astype(np.int64, copy=False)
    if fi.size and (fi.min() < 0 or fi.max() >= f.shape[0]):
        raise ValueError(
            f"face_index: index out of range [0, {f.shape[0]}) (got min {fi.min()}, max {fi.max()})"
        )
    bshape = tuple(bary.shape)
    if bshape != (fi.shape[0], 3):
        raise ValueError(f"bary: expected shape ({fi.shape[0]}, 3), got {bshape}")
    corners = f[fi]  # (n, 3)
    if torch_in:
        import torch

        idx = torch.as_tensor(corners, device=verts.device)
        w = bary if is_torch(bary) else torch.as_tensor(np.asarray(bary))
        w = w.to(device=verts.device, dtype=verts.dtype)
        gathered = verts[..., idx, :]  # (..., n, 3, C)
        return (gathered * w[..., None]).sum(dim=-2)
    v = np.asarray(verts)
    if not np.issubdtype(v.dtype, np.floating):
        v = v.astype(np.float64)
    w = np.asarray(bary, dtype=v.dtype)
    gathered = v[..., corners, :]  # (..., n, 3, C)
    return np.einsum("...nkc,nk->...nc", gathered, w)


def sample_points(verts: Any, faces: Any, n: int, seed: Any = None) -> np.ndarray:
    """Draw ``n`` area-uniform points on a mesh surface.

    Args:
        verts: (V, 3) float vertex positions.
        faces: (F, 3) int triangles.
        n: number of samples.
        seed: None, an int, or a ``numpy.random.Generator``.

    Returns:
        (n, 3) float64 points.
    """
    v = check_points(verts, "verts")
    fi, bary = sample_surface(v, faces, n, seed=seed)
    return barycentric_interpolate(v, faces, fi, bary)


# --------------------------------------------------------------------------------------------
# Closest points
# --------------------------------------------------------------------------------------------


def closest_points_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on each triangle ``(a, b, c)`` to each point, pairwise.

    If the orthogonal projection onto the triangle's plane falls inside, it is the answer;
    otherwise the closest point lies on the boundary, the best of the three edge segments.
    Degenerate (zero-area or needle) triangles are handled as their edges.

    Args:
        points, a, b, c: (N, 3) float64.

    Returns:
        bary: (N, 3) barycentric coordinates (weights of a, b, c) of the closest points.
        dist: (N,) Euclidean distances.
    """
    n = points.shape[0]
    e0, e1 = b - a, c - a
    ap = points - a
    d00 = np.einsum("ij,ij->i", e0, e0)
    d01 = np.einsum("ij,ij->i", e0, e1)
    d11 = np.einsum("ij,ij->i", e1, e1)
    d20 = np.einsum("ij,ij->i", ap, e0)
    d21 = np.einsum("ij,ij->i", ap, e1)
    denom = d00 * d11 - d01 * d01
    ok = denom > 1e-14 * d00 * d11
    safe = np.where(ok, denom, 1.0)
    bv = (d11 * d20 - d01 * d21) / safe
    bw = (d00 * d21 - d01 * d20) / safe
    bu = 1.0 - bv - bw
    inside = ok & (bu >= 0) & (bv >= 0) & (bw >= 0)

    best_bary = np.zeros((n, 3))
    best_d2 = np.full(n, np.inf)
    # segments: (start corner, end corner)
    corners = (a, b, c)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        x, y = corners[i], corners[j]
        seg = y - x
        ll = np.einsum("ij,ij->i", seg, seg)
        t = np.einsum("ij,ij->i", points - x, seg) / np.where(ll > 0, ll, 1.0)
        t = np.clip(np.where(ll > 0, t, 0.0), 0.0, 1.0)
        q = x + t[:, None] * seg
        d2 = np.einsum("ij,ij->i", points - q, points - q)
        better = d2 < best_d2
        bb = np.zeros((n, 3))
        bb[:, i] = 1.0 - t
        bb[:, j] = t
        best_bary[better] = bb[better]
        best_d2[better] = d2[better]
    best_bary[inside, 0] = bu[inside]
    best_bary[inside, 1] = bv[inside]
    best_bary[inside, 2] = bw[inside]
    q = best_bary[:, :1] * a + best_bary[:, 1:2] * b + best_bary[:, 2:] * c
    dist = np.linalg.norm(points - q, axis=1)
    return best_bary, dist


@dataclass(frozen=True)
class MeshProjection:
    """Closest points on a mesh surface.

    Attributes:
        face_index: (N,) int64 triangle holding each closest point.
        bary: (N, 3) float64 barycentric coordinates within that triangle.
        points: (N, 3) float64 closest points.
        distance: (N,) float64 distances from the queries.
    """

    face_index: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    distance: np.ndarray


class MeshProjector:
    """Closest-point queries on one triangle mesh, with the search tree built once.

    Candidate triangles come from a ``cKDTree`` over triangle centroids (the ``k`` nearest);
    with ``exact=True`` every triangle that could be closer (centroid within the best
    distance plus that triangle's circumscribing radius about its centroid) is checked too, so
    the answer is the true closest point.

    Args:
        verts: (V, 3) float vertex positions.
        faces: (F, 3) int triangles.
    """

    def __init__(self, verts: Any, faces: Any):
        self.verts = check_points(verts, "verts")
        self.faces = check_triangles(faces, self.verts.shape[0])
        tri = self.verts[self.faces]  # (F, 3, 3)
        self._centroids = tri.mean(axis=1)
        self._radius = np.linalg.norm(tri - self._centroids[:, None], axis=-1).max(axis=1)
        self._tree = cKDTree(self._centroids)
        # For the exact search, triangles are grouped by radius (factors of 2) so that one
        # huge triangle does not widen the ball query for every other one.
        rmax = float(self._radius.max())
        cls = np.zeros(self._radius.shape[0], dtype=np.int64)
        if rmax > 0:
            ratio = np.maximum(self._radius, rmax * 2.0**-8) / rmax
            cls = np.clip(np.floor(-np.log2(ratio)), 0, 8).astype(np.int64)
        self._groups = []
        for c in np.unique(cls):
            members = np.flatnonzero(cls == c)
            self._groups.append((members, float(self._radius[members].max()),
                                 cKDTree(self._centroids[members])))
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        #: (F, 3) unit face normals (zero for degenerate triangles).
        self.face_normals = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)

    def _eval(self, p: np.ndarray, qi: np.ndarray, fi: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        tri = self.verts[self.faces[fi]]
        return closest_points_on_triangles(p[qi], tri[:, 0], tri[:, 1], tri[:, 2])

    def project(self, points: Any, *, k: int = 8, exact: bool = True) -> MeshProjection:
        """Closest points on the surface.

        Args:
            points: (N, 3) float queries.
            k: number of nearest-centroid candidate triangles tried first.
            exact: also check every triangle that could be closer (guaranteed nearest);
                if False, the best of the ``k`` candidates (fast, almost always the same
                on well-shaped meshes for points near the surface).

        Returns:
            MeshProjection; ties go to the lowest triangle index.
        """
        p = check_points(points, "points", allow_empty=True)
        n = p.shape[0]
        nf = self.faces.shape[0]
        if n == 0:
            return MeshProjection(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                                  np.zeros(0))
        kk = int(min(max(int(k), 1), nf))
        _, cand = self._tree.query(p, k=kk)
        cand = np.asarray(cand, dtype=np.int64).reshape(n, kk)
        qi = np.repeat(np.arange(n), kk)
        fi = cand.reshape(-1)
        if exact:
            bary, dist = self._eval(p, qi, fi)
            best = dist.reshape(n, kk).min(axis=1)
            qs, fs = [], []
            for members, rad, tree in self._groups:
                lists = tree.query_ball_point(p, best + rad + 1e-9 * (1.0 + best))
                counts = np.fromiter(map(len, lists), dtype=np.int64, count=n)
                flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64,
                                   count=int(counts.sum()))
                qs.append(np.repeat(np.arange(n), counts))
                fs.append(members[flat])
            qi, fi = np.concatenate(qs), np.concatenate(fs)
            dc = np.linalg.norm(p[qi] - self._centroids[fi], axis=1)
            keep = dc - self._radius[fi] <= best[qi] + 1e-9 * (1.0 + best[qi])
            qi, fi = qi[keep], fi[keep]
        bary, dist = self._eval(p, qi, fi)
        # per query: minimum distance, ties -> lowest face index
        order = np.lexsort((fi, dist, qi))
        qi, fi, bary, dist = qi[order], fi[order], bary[order], dist[order]
        first = np.ones(qi.shape[0], dtype=bool)
        first[1:] = qi[1:] != qi[:-1]
        fi, bary, dist = fi[first], bary[first], dist[first]
        tri = self.verts[self.faces[fi]]
        pts = np.einsum("nk,nkc->nc", bary, tri)
        return MeshProjection(fi, bary, pts, dist)


def closest_points_on_mesh(points: Any, verts: Any, faces: Any, *, exact: bool = True
                           ) -> MeshProjection:
    """Closest point on a triangle mesh to each query point (see :class:`MeshProjector`).

    Args:
        points: (N, 3) float queries.
        verts: (V, 3) float vertex positions.
        faces: (F, 3) int triangles.
        exact: guarantee the true nearest triangle (see :meth:`MeshProjector.project`).

    Returns:
        MeshProjection with (N,) face_index, (N, 3) bary, (N, 3) points, (N,) distance.
    """
    return MeshProjector(verts, faces).project(points, exact=exact)


# --------------------------------------------------------------------------------------------
# Chamfer distance and F-score
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ChamferResult:
    """Directed and symmetric Chamfer distances.

    Attributes (floats, or (B,) arrays for batched input):
        a_to_b: mean over points of ``a`` of the distance to the nearest point of ``b``.
        b_to_a: mean over points of ``b`` of the distance to the nearest point of ``a``.
        symmetric: ``a_to_b + b_to_a`` (the sum, as Gu's thesis eq. 4.13).
    """

    a_to_b: Any
    b_to_a: Any
    symmetric: Any


def _nn_dist(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return cKDTree(dst).query(src, k=1)[0]


def _pair(a: Any, b: Any) -> tuple[np.ndarray, np.ndarray, bool]:
    a = check_points(a, "a", batched=None)
    b = check_points(b, "b", batched=None)
    if a.ndim != b.ndim:
        raise ValueError(
            f"a and b: expected both (P, 3) or both (B, P, 3), got {a.shape} and {b.shape}"
        )
    if a.ndim == 3 and a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b: batch sizes differ, {a.shape[0]} and {b.shape[0]}")
    return a, b, a.ndim == 3


def chamfer_distance(a: Any, b: Any, *, squared: bool = False) -> ChamferResult:
    """Chamfer distance between two point sets (nearest neighbours by ``cKDTree``).

    ``symmetric = mean_i d(a_i, b) + mean_j d(b_j, a)``: the *sum* of the two directed means,
    as the symmetric Chamfer distance (SCD) of Gu's thesis, eq. (4.13).

    Args:
        a: (P, 3) or (B, P, 3) float points.
        b: (Q, 3) or (B, Q, 3) float points (batched if and only if ``a`` is).
        squared: average squared distances instead of distances.

    Returns:
        ChamferResult of floats, or of (B,) arrays for batched input.

    Raises:
        ValueError: bad shapes, empty sets, NaN or inf.
    """
    a, b, batched = _pair(a, b)
    aa, bb = (a, b) if batched else (a[None], b[None])
    ab = np.empty(aa.shape[0])
    ba = np.empty(aa.shape[0])
    for i in range(aa.shape[0]):
        d_ab, d_ba = _nn_dist(aa[i], bb[i]), _nn_dist(bb[i], aa[i])
        if squared:
            d_ab, d_ba = d_ab**2, d_ba**2
        ab[i], ba[i] = d_ab.mean(), d_ba.mean()
    if not batched:
        return ChamferResult(float(ab[0]), float(ba[0]), float(ab[0] + ba[0]))
    return ChamferResult(ab, ba, ab + ba)


@dataclass(frozen=True)
class FScoreResult:
    """Precision, recall and F-score at one or several thresholds.

    Attributes: floats for a scalar ``tau`` and unbatched input; otherwise arrays of shape
    (T,), (B,) or (B, T).
        precision: share of predicted points within ``tau`` of the target.
        recall: share of target points within ``tau`` of the prediction.
        f: ``2 P R / (P + R)``, 0 where both are 0.
        tau: the thresholds.
    """

    precision: Any
    recall: Any
    f: Any
    tau: Any


def fscore(pred: Any, target: Any, tau: float | Sequence[float]) -> FScoreResult:
    """F-score between a predicted and a target point set (Tatarchenko et al. 2019).

    A point counts as matched when its nearest neighbour in the other set is strictly
    closer than ``tau``.

    Args:
        pred: (P, 3) or (B, P, 3) float predicted (reconstructed) points.
        target: (Q, 3) or (B, Q, 3) float target (ground-truth) points.
        tau: a positive threshold, or a 1-D sequence of them.

    Returns:
        FScoreResult (see its shapes).

    Raises:
        ValueError: bad shapes, NaN, or a non-positive threshold.
    """
    a, b, batched = _pair(pred, target)
    t = np.asarray(tau, dtype=np.float64)
    scalar = t.ndim == 0
    t = np.atleast_1d(t)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"tau: expected a positive number or a 1-D sequence, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError(f"tau: expected positive finite thresholds, got {t.tolist()}")
    aa, bb = (a, b) if batched else (a[None], b[None])
    prec = np.empty((aa.shape[0], t.size))
    rec = np.empty((aa.shape[0], t.size))
    for i in range(aa.shape[0]):
        d_ab, d_ba = _nn_dist(aa[i], bb[i]), _nn_dist(bb[i], aa[i])
        prec[i] = (d_ab[:, None] < t[None]).mean(axis=0)
        rec[i] = (d_ba[:, None] < t[None]).mean(axis=0)
    s = prec + rec
    f = np.divide(2 * prec * rec, s, out=np.zeros_like(s), where=s > 0)
    if scalar:
        prec, rec, f = prec[:, 0], rec[:, 0], f[:, 0]
    if not batched:
        prec, rec, f = prec[0], rec[0], f[0]
        if scalar:
            return FScoreResult(float(prec), float(rec), float(f), float(t[0]))
    return FScoreResult(prec, rec, f, float(t[0]) if scalar else t)
