"""Per-region metrics: E_avd and SCD / F-score restricted to facial parts (Gu 2024, Tables 4.1-4.4).

Regions are given as a (V,) integer label per vertex and a list of names, label k naming
``names[k]`` (the store's ``regions.npy`` and ``meta["region_names"]``, e.g. ["rest", "nose",
"eyes", "mouth"]). A triangle belongs to the region most of its three vertices belong to (a
triangle with three different labels goes to its first vertex's region), so the regions
partition the surface. Every named region must hold at least one vertex.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from facefactor.metrics._common import as_faces, as_vertex_batch, positive_int, to_numpy, vertex_pair
from facefactor.metrics.surface import DEFAULT_TAUS, SurfaceResult, point_set_metrics
from facefactor.geometry.sampling import sample_points

__all__ = [
    "check_regions",
    "face_regions",
    "regional_mean",
    "regional_vertex_distance",
    "regional_surface_metrics",
    "DEFAULT_REGION_SAMPLES",
]

#: Surface samples per region (Gu samples 6000 per part on FaceScape).
DEFAULT_REGION_SAMPLES = 6000


def check_regions(regions: Any, names: Sequence[str], num_vertices: int
                  ) -> tuple[np.ndarray, tuple[str, ...]]:
    """Validate region labels and names.

    Args:
        regions: (V,) integer labels in ``[0, len(names))``.
        names: region names, one per label.
        num_vertices: V.

    Returns:
        ``(labels (V,) int64, names tuple)``.

    Raises:
        ValueError: wrong shape, a label without a name, duplicate names, or a named region
            without vertices.
        TypeError: non-integer labels or non-string names.
    """
    lab = to_numpy(regions, "regions", dtype=None)
    if lab.ndim != 1 or lab.shape[0] != num_vertices:
        raise ValueError(f"regions: expected shape ({num_vertices},), got {tuple(lab.shape)}")
    if lab.size and not np.issubdtype(lab.dtype, np.integer):
        raise TypeError(f"regions: expected integer labels, got dtype {lab.dtype}")
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise TypeError(f"names: expected a sequence of strings, got {names!r}")
    names = tuple(names)
    if len(set(names)) != len(names):
        raise ValueError(f"names: repeated region name in {list(names)}")
    lab = lab.astype(np.int64)
    bad = (lab < 0) | (lab >= len(names))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"regions: vertex {i} has label {int(lab[i])}, but only {len(names)} "
                         f"names are given ({list(names)})")
    counts = np.bincount(lab, minlength=len(names))
    if np.any(counts == 0):
        k = int(np.flatnonzero(counts == 0)[0])
        raise ValueError(f"regions: region {names[k]!r} (label {k}) has no vertices")
    return lab, names


def face_regions(faces: Any, regions: Any) -> np.ndarray:
    """Region of each triangle: the majority label of its vertices (first vertex's on a 3-way tie).

    Args:
        faces: (F, 3) int.
        regions: (V,) int labels.

    Returns:
        (F,) int64.
    """
    lab = np.asarray(to_numpy(regions, "regions", dtype=None), dtype=np.int64)
    f = as_faces(faces, lab.shape[0])
    l3 = lab[f]  # (F, 3)
    out = l3[:, 0].copy()
    second = (l3[:, 1] == l3[:, 2]) & (l3[:, 0] != l3[:, 1])
    out[second] = l3[second, 1]
    return out


def regional_mean(per_vertex: Any, regions: Any, names: Sequence[str], *, mask: Any = None
                  ) -> dict[str, np.ndarray | float]:
    """Mean of a per-vertex quantity over each region's vertices.

    Args:
        per_vertex: (V,) or (B, V) float (e.g. :func:`per_vertex_error`, or E_sed's sigma).
        regions: (V,) int labels; names: one per label (see :func:`check_regions`).
        mask: optional (V,) bool, vertices to include (e.g. vertices with edges for sigma).

    Returns:
        name -> float (for (V,) input) or (B,) float64.

    Raises:
        ValueError: bad shapes, or a region with no vertex left after ``mask``.
    """
    x = to_numpy(per_vertex, "per_vertex")
    if x.ndim not in (1, 2):
        raise ValueError(f"per_vertex: expected shape (V,) or (B, V), got {tuple(x.shape)}")
    lab, names = check_regions(regions, names, x.shape[-1])
    keep = np.ones(lab.shape[0], dtype=bool)
    if mask is not None:
        keep = to_numpy(mask, "mask", dtype=None)
        if keep.shape != lab.shape or keep.dtype != np.bool_:
            raise ValueError(f"mask: expected a bool array of shape {lab.shape}, "
                             f"got {keep.dtype} {keep.shape}")
    out: dict[str, np.ndarray | float] = {}
    for k, name in enumerate(names):
        sel = (lab == k) & keep
        if not sel.any():
            raise ValueError(f"regional_mean: region {name!r} has no vertex left after the mask")
        v = x[..., sel].mean(axis=-1)
        out[name] = float(v) if np.ndim(v) == 0 else v
    return out


def regional_vertex_distance(pred: Any, gt: Any, regions: Any, names: Sequence[str]
                             ) -> dict[str, np.ndarray | float]:
    """E_avd (Jiang §4.2.1) within each region: mean vertex distance over the region's vertices.

    Args:
        pred: (V, 3) or (B, V, 3) float; gt: same shape.
        regions: (V,) int labels; names: one per label.

    Returns:
        name -> float or (B,) float64 (mm).
    """
    p, g, batched = vertex_pair(pred, gt)
    d = np.linalg.norm(p - g, axis=-1)
    return regional_mean(d if batched else d[0], regions, names)


def regional_surface_metrics(pred_verts: Any, pred_faces: Any, pred_regions: Any, gt_verts: Any,
                             gt_faces: Any, gt_regions: Any, names: Sequence[str], *,
                             n: int = DEFAULT_REGION_SAMPLES,
                             taus: float | Sequence[float] = DEFAULT_TAUS, seed: int = 0,
                             first_index: int = 0) -> dict[str, SurfaceResult]:
    """SCD and F-score (Gu eq. 4.13) between the same region of two meshes.

    Each region's triangles (see :func:`face_regions`) of each mesh are sampled with ``n``
    points; the two meshes may have different topologies if each has its own labels (for one
    topology pass the same faces and labels twice).

    Args:
        pred_verts: (Vp, 3) or (B, Vp, 3) float; pred_faces: (Fp, 3) int; pred_regions: (Vp,) int.
        gt_verts: (Vg, 3) or (B, Vg, 3) float; gt_faces: (Fg, 3) int; gt_regions: (Vg,) int.
        names: region names, one per label.
        n: surface samples per region and mesh.
        taus: F-score thresholds (mm).
        seed: int; region k of mesh b samples with seed (seed, first_index + b, k) on both meshes.
        first_index: index of the batch's first mesh in a larger set processed in chunks.

    Returns:
        name -> SurfaceResult (floats for one pair, (B,) arrays for a batch).

    Raises:
        ValueError: bad shapes, or a region without triangles (or of zero area) in either mesh.
    """
    p, pb = as_vertex_batch(pred_verts, "pred_verts")
    g, gb = as_vertex_batch(gt_verts, "gt_verts")
    if pb != gb or p.shape[0] != g.shape[0]:
        raise ValueError("pred_verts and gt_verts: expected both (V, 3) or both (B, V, 3) with the same B")
    pf = as_faces(pred_faces, p.shape[1], "pred_faces")
    gf = as_faces(gt_faces, g.shape[1], "gt_faces")
    plab, names = check_regions(pred_regions, names, p.shape[1])
    glab, _ = check_regions(gt_regions, names, g.shape[1])
    n = positive_int(n, "n")
    first_index = positive_int(first_index, "first_index", minimum=0)
    pfr, gfr = face_regions(pf, plab), face_regions(gf, glab)
    out: dict[str, SurfaceResult] = {}
    for k, name in enumerate(names):
        pk, gk = pf[pfr == k], gf[gfr == k]
        for what, fk in (("pred", pk), ("gt", gk)):
            if fk.shape[0] == 0:
                raise ValueError(f"regional_surface_metrics: region {name!r} has no triangles in {what}")
        pp = np.empty((p.shape[0], n, 3))
        gp = np.empty((p.shape[0], n, 3))
        for b in range(p.shape[0]):
            key = [int(seed), first_index + b, k]
            pp[b] = sample_points(p[b], pk, n, seed=np.random.default_rng(key))
            gp[b] = sample_points(g[b], gk, n, seed=np.random.default_rng(key))
        out[name] = point_set_metrics(pp if pb else pp[0], gp if gb else gp[0], taus)
    return out
