"""Surface metrics between meshes of any topologies: symmetric Chamfer distance and F-score.

After Gu 2024, §4.2.4, eq. (4.13):

    SCD(A, B) = (1/n) sum_i min_j ||A_i - B_j||_2 + (1/n) sum_i min_j ||B_i - A_j||_2

with A and B ``n`` points sampled on the ground-truth and the reconstructed surface (Gu: 150,000
on full faces, 6000 / 10,000 per facial part, 50,000 in chapter 5). Note SCD is the *sum* of the
two directed means, not their average. The F-score at threshold tau is ``2 P R / (P + R)`` with
precision P the share of predicted samples within tau of the ground-truth samples (accuracy) and
recall R the share of ground-truth samples within tau of the prediction (completeness); a point
is within tau when its nearest neighbour is strictly closer than tau (Tatarchenko et al. 2019).
Gu uses tau = 0.01 in normalised units; for millimetre faces we default to 1 mm and 5 mm as NPHM
reports. F-scores are shares in [0, 1] (the papers print percentages).

Points are drawn uniformly by area on each mesh (``facefactor.geometry.sampling``), point to
point distances between the two samples, as in eq. (4.13) (not point to surface), so even two
independent samplings of one surface have an SCD above 0 that shrinks as n grows (about
``0.5 / sqrt(n / area)`` per direction). Mesh b of a batch is sampled with the seed
``(seed, first_index + b)`` for *both* pred and gt, so identical meshes give identical samples
and an SCD of exactly 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from facefactor.geometry.sampling import chamfer_distance, fscore, sample_points
from facefactor.metrics._common import as_faces, as_vertex_batch, positive_int, to_numpy

__all__ = ["DEFAULT_TAUS", "DEFAULT_SURFACE_SAMPLES", "SurfaceResult", "surface_points",
           "surface_metrics", "point_set_metrics"]

#: F-score thresholds in mm (NPHM's 1 mm and 5 mm).
DEFAULT_TAUS: tuple[float, ...] = (1.0, 5.0)
#: Default number of surface samples per mesh (Gu's chapter 5 uses 50,000; chapter 4 150,000).
DEFAULT_SURFACE_SAMPLES = 50_000


@dataclass(frozen=True)
class SurfaceResult:
    """SCD and F-scores of one mesh pair (floats, (T,) arrays) or a batch ((B,), (B, T) arrays).

    Attributes:
        scd: symmetric Chamfer distance, ``pred_to_gt + gt_to_pred`` (mm).
        pred_to_gt: mean distance of predicted samples to the nearest ground-truth sample
            (accuracy, mm).
        gt_to_pred: mean distance of ground-truth samples to the nearest predicted sample
            (completeness, mm).
        fscore: F-score at each threshold, in [0, 1].
        precision: share of predicted samples within tau of the ground truth.
        recall: share of ground-truth samples within tau of the prediction.
        taus: (T,) float64 thresholds (mm).
    """

    scd: Any
    pred_to_gt: Any
    gt_to_pred: Any
    fscore: Any
    precision: Any
    recall: Any
    taus: np.ndarray


def _taus(taus: float | Sequence[float]) -> np.ndarray:
    t = np.atleast_1d(to_numpy(taus, "taus"))
    if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise ValueError(f"taus: expected positive thresholds, got {np.asarray(taus).tolist()}")
    return t


def surface_points(verts: Any, faces: Any, n: int = DEFAULT_SURFACE_SAMPLES, *, seed: Any = 0) -> np.ndarray:
    """``n`` area-uniform points on a triangle mesh.

    Args:
        verts: (V, 3) float.
        faces: (F, 3) int.
        n: number of points.
        seed: None, an int, a sequence of ints or a numpy Generator.

    Returns:
        (n, 3) float64.
    """
    v, batched = as_vertex_batch(verts, "verts")
    if batched:
        raise ValueError(f"verts: expected shape (V, 3), got {tuple(v.shape)}")
    f = as_faces(faces, v.shape[1])
    n = positive_int(n, "n")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    return sample_points(v[0], f, n, seed=rng)


def point_set_metrics(pred_points: Any, gt_points: Any, taus: float | Sequence[float] = DEFAULT_TAUS
                      ) -> SurfaceResult:
    """SCD (eq. 4.13) and F-scores between two point sets (one pair or a batch).

    Args:
        pred_points: (P, 3) or (B, P, 3) float reconstructed points.
        gt_points: (Q, 3) or (B, Q, 3) float ground-truth points.
        taus: F-score thresholds (mm).

    Returns:
        SurfaceResult.
    """
    t = _taus(taus)
    ch = chamfer_distance(pred_points, gt_points)
    fs = fscore(pred_points, gt_points, t)
    return SurfaceResult(scd=ch.symmetric, pred_to_gt=ch.a_to_b, gt_to_pred=ch.b_to_a,
                         fscore=fs.f, precision=fs.precision, recall=fs.recall, taus=t)


def surface_metrics(pred_verts: Any, pred_faces: Any, gt_verts: Any, gt_faces: Any, *,
                    n: int = DEFAULT_SURFACE_SAMPLES, taus: float | Sequence[float] = DEFAULT_TAUS,
                    seed: int = 0, first_index: int = 0) -> SurfaceResult:
    """SCD and F-score between reconstructed and ground-truth surfaces (Gu 2024, eq. 4.13).

    The two meshes may have different topologies (an implicit model's marching-cubes output
    against a registered scan): ``n`` points are sampled on each.

    Args:
        pred_verts: (Vp, 3) or (B, Vp, 3) float reconstructed vertices.
        pred_faces: (Fp, 3) int triangles of the reconstruction (shared by the batch).
        gt_verts: (Vg, 3) or (B, Vg, 3) float ground-truth vertices (batched iff pred is).
        gt_faces: (Fg, 3) int triangles of the ground truth.
        n: surface samples per mesh.
        taus: F-score thresholds (mm), default (1, 5).
        seed: int; mesh b of the batch samples with seed (seed, first_index + b).
        first_index: index of the batch's first mesh in a larger set processed in chunks, so
            every mesh of the set gets its own sample positions.

    Returns:
        SurfaceResult of floats / (T,) (one pair) or (B,) / (B, T) arrays (a batch).

    Raises:
        ValueError: bad shapes or indices, batch sizes differ, zero-area mesh.
    """
    p, pb = as_vertex_batch(pred_verts, "pred_verts")
    g, gb = as_vertex_batch(gt_verts, "gt_verts")
    if pb != gb or p.shape[0] != g.shape[0]:
        raise ValueError(f"pred_verts and gt_verts: expected both (V, 3) or both (B, V, 3) with the "
                         f"same B, got {tuple(np.shape(pred_verts))} and {tuple(np.shape(gt_verts))}")
    pf = as_faces(pred_faces, p.shape[1], "pred_faces")
    gf = as_faces(gt_faces, g.shape[1], "gt_faces")
    n = positive_int(n, "n")
    t = _taus(taus)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: expected an int, got {type(seed).__name__}")
    first_index = positive_int(first_index, "first_index", minimum=0)
    b = p.shape[0]
    pp = np.empty((b, n, 3))
    gp = np.empty((b, n, 3))
    for k in range(b):
        key = [int(seed), first_index + k]
        pp[k] = sample_points(p[k], pf, n, seed=np.random.default_rng(key))
        gp[k] = sample_points(g[k], gf, n, seed=np.random.default_rng(key))
    res = point_set_metrics(pp if pb else pp[0], gp if gb else gp[0], t)
    return res
