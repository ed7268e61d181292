"""Least-squares alignment: rigid, similarity and affine fits, generalised Procrustes, ICP.

All fits minimise a weighted sum of squared residuals between *corresponding* points,
``sum_i w_i |T(src_i) - dst_i|^2``:

* :func:`rigid_fit`: ``T(x) = R x + t`` with ``R`` a proper rotation (``det R = +1``),
  Kabsch / Umeyama (1991) via one 3x3 SVD, reflections excluded by the sign correction.
* :func:`similarity_fit`: ``T(x) = s R x + t`` with ``s > 0`` (Umeyama's closed form).
* :func:`affine_fit`: ``T(x) = A x + t``, a weighted linear least-squares solve; this is the
  fit Gu's thesis (section 4.1.4) uses to graft a facial part onto a face.

Each accepts one pair ``(P, 3)`` or a batch ``(B, P, 3)``; points with weight 0 are ignored.
:func:`procrustes_align` aligns a set of meshes of one topology to their iterated mean, and
:func:`icp` aligns a point cloud (e.g. a scan) to a triangle mesh without correspondences.
Distances are in the input's units (millimetres in facefactor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._checks import check_points, is_torch
from .sampling import MeshProjector

__all__ = [
    "rigid_fit",
    "similarity_fit",
    "affine_fit",
    "apply_transform",
    "procrustes_align",
    "ProcrustesResult",
    "icp",
    "ICPResult",
]


# --------------------------------------------------------------------------------------------
# Corresponding-point fits
# --------------------------------------------------------------------------------------------


def _fit_inputs(src: Any, dst: Any, weights: Any
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Validate, return src, dst as (B, P, 3), normalised weights (B, P), batched flag."""
    s = check_points(src, "src", batched=None)
    d = check_points(dst, "dst", batched=None)
    if s.shape != d.shape:
        raise ValueError(f"src and dst: expected the same shape, got {s.shape} and {d.shape}")
    batched = s.ndim == 3
    if not batched:
        s, d = s[None], d[None]
    b, p = s.shape[:2]
    if weights is None:
        w = np.ones((b, p))
    else:
        w = np.asarray(weights.detach().cpu().numpy() if is_torch(weights) else weights,
                       dtype=np.float64)
        if w.shape == (p,):
            w = np.broadcast_to(w, (b, p))
        elif not (batched and w.shape == (b, p)):
            want = f"({p},) or ({b}, {p})" if batched else f"({p},)"
            raise ValueError(f"weights: expected shape {want}, got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("weights: contains NaN or inf")
        if np.any(w < 0):
            raise ValueError(f"weights: expected non-negative weights, got min {w.min()}")
    total = w.sum(axis=1)
    if np.any(total <= 0):
        i = int(np.argmax(total <= 0))
        raise ValueError(f"weights: all weights are zero (batch item {i})")
    return s, d, w / total[:, None], batched


def _umeyama(src: np.ndarray, dst: np.ndarray, w: np.ndarray, with_scale: bool
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched weighted Umeyama. src, dst (B, P, 3), w (B, P) summing to 1."""
    mu_s = np.einsum("bp,bpc->bc", w, src)
    mu_d = np.einsum("bp,bpc->bc", w, dst)
    xs = src - mu_s[:, None]
    yd = dst - mu_d[:, None]
    cov = np.einsum("bp,bpi,bpj->bij", w, yd, xs)  # (B, 3, 3) sum w y x^T
    u, sig, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    sign[sign == 0] = 1.0
    dvec = np.ones_like(sig)
    dvec[:, 2] = sign
    rot = (u * dvec[:, None, :]) @ vt
    if with_scale:
        var = np.einsum("bp,bpc,bpc->b", w, xs, xs)
        if np.any(var <= 0):
            i = int(np.argmax(var <= 0))
            raise ValueError(
                f"similarity_fit: the weighted source points all coincide (batch item {i}); "
                "the scale is undefined"
            )
        scale = (sig * dvec).sum(axis=1) / var
    else:
        scale = np.ones(src.shape[0])
    t = mu_d - scale[:, None] * np.einsum("bij,bj->bi", rot, mu_s)
    return scale, rot, t


def rigid_fit(src: Any, dst: Any, weights: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Best rotation and translation mapping ``src`` onto ``dst`` (weighted Kabsch).

    Minimises ``sum_i w_i |R src_i + t - dst_i|^2`` over rotations ``R`` (``det R = +1``; a
    reflection is never returned) and translations ``t``. With fewer than three
    non-collinear weighted points the rotation is not unique; one minimiser is returned.

    Args:
        src: (P, 3) or (B, P, 3) float source points.
        dst: same shape as ``src``, the corresponding target points.
        weights: None, (P,) or (B, P) non-negative weights (0 ignores a point).

    Returns:
        R: (3, 3) or (B, 3, 3) rotation matrices.
        t: (3,) or (B, 3) translations.

    Raises:
        ValueError: shape mismatch, NaN or inf, negative weights or all weights zero.
    """
    s, d, w, batched = _fit_inputs(src, dst, weights)
    _, rot, t = _umeyama(s, d, w, with_scale=False)
    return (rot, t) if batched else (rot[0], t[0])


def similarity_fit(src: Any, dst: Any, weights: Any = None
                   ) -> tuple[Any, np.ndarray, np.ndarray]:
    """Best scale, rotation and translation mapping ``src`` onto ``dst`` (weighted Umeyama).

    Minimises ``sum_i w_i |s R src_i + t - dst_i|^2`` with ``det R = +1`` and ``s > 0``
    (``s`` can be 0 only when the points cannot be matched better than by their centroid).

    Args:
        src: (P, 3) or (B, P, 3) float source points.
        dst: same shape, the corresponding target points.
        weights: None, (P,) or (B, P) non-negative weights.

    Returns:
        s: float, or (B,) scales.
        R: (3, 3) or (B, 3, 3) rotations.
        t: (3,) or (B, 3) translations.

    Raises:
        ValueError: as :func:`rigid_fit`, or if the weighted source points all coincide.
    """
    s, d, w, batched = _fit_inputs(src, dst, weights)
    scale, rot, t = _umeyama(s, d, w, with_scale=True)
    return (scale, rot, t) if batched else (float(scale[0]), rot[0], t[0])


def affine_fit(src: Any, dst: Any, weights: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Best affine map ``x -> A x + t`` from ``src`` onto ``dst`` (weighted least squares).

    Minimises ``sum_i w_i |A src_i + t - dst_i|^2``. Needs at least four non-coplanar points
    with positive weight.

    Args:
        src: (P, 3) or (B, P, 3) float source points.
        dst: same shape, the corresponding target points.
        weights: None, (P,) or (B, P) non-negative weights.

    Returns:
        A: (3, 3) or (B, 3, 3) linear parts.
        t: (3,) or (B, 3) translations.

    Raises:
        ValueError: as :func:`rigid_fit`, or if the weighted source points are coplanar.
    """
    s, d, w, batched = _fit_inputs(src, dst, weights)
    mu_s = np.einsum("bp,bpc->bc", w, s)
    mu_d = np.einsum("bp,bpc->bc", w, d)
    xs = s - mu_s[:, None]
    yd = d - mu_d[:, None]
    sxx = np.einsum("bp,bpi,bpj->bij", w, xs, xs)
    syx = np.einsum("bp,bpi,bpj->bij", w, yd, xs)
    ev = np.linalg.eigvalsh(sxx)
    bad = ev[:, 0] <= 1e-12 * np.maximum(ev[:, 2], np.finfo(float).tiny)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(
            "affine_fit: the weighted source points are coplanar (or fewer than 4 have positive "
            f"weight) in batch item {i}; the affine map is undefined"
        )
    # A sxx = syx  ->  A = syx sxx^-1 ; solve sxx^T A^T = syx^T (sxx symmetric)
    a = np.swapaxes(np.linalg.solve(sxx, np.swapaxes(syx, -1, -2)), -1, -2)
    t = mu_d - np.einsum("bij,bj->bi", a, mu_s)
    return (a, t) if batched else (a[0], t[0])


def apply_transform(points: Any, R: Any, t: Any, s: Any = None) -> Any:
    """Apply ``x -> s R x + t`` (``R`` may be any 3x3 linear part, e.g. an affine ``A``).

    numpy or torch (the result follows ``points``' type); broadcasts over leading batch
    dimensions, e.g. points (B, P, 3) with R (B, 3, 3), t (B, 3), s (B,).

    Args:
        points: (..., P, 3) points.
        R: (..., 3, 3) linear parts.
        t: (..., 3) translations.
        s: None, a scalar, or (...,) scales.

    Returns:
        (..., P, 3) transformed points.
    """
    if tuple(points.shape[-1:]) != (3,):
        raise ValueError(f"points: expected shape (..., P, 3), got {tuple(points.shape)}")
    if tuple(R.shape[-2:]) != (3, 3):
        raise ValueError(f"R: expected shape (..., 3, 3), got {tuple(R.shape)}")
    if tuple(t.shape[-1:]) != (3,):
        raise ValueError(f"t: expected shape (..., 3), got {tuple(t.shape)}")
    if is_torch(points):
        import torch

        R = torch.as_tensor(R, dtype=points.dtype, device=points.device)
        t = torch.as_tensor(t, dtype=points.dtype, device=points.device)
        out = points @ R.transpose(-1, -2)
        if s is not None:
            s = torch.as_tensor(s, dtype=points.dtype, device=points.device)
            out = out * s[..., None, None]
        return out + t[..., None, :]
    p = np.asarray(points, dtype=np.float64)
    out = p @ np.swapaxes(np.asarray(R, dtype=np.float64), -1, -2)
    if s is not None:
        out = out * np.asarray(s, dtype=np.float64)[..., None, None]
    return out + np.asarray(t, dtype=np.float64)[..., None, :]


# --------------------------------------------------------------------------------------------
# Generalised Procrustes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcrustesResult:
    """Output of :func:`procrustes_align`.

    Attributes:
        aligned: (B, V, 3) ``s_b R_b verts_b + t_b``.
        reference: (V, 3) the reference all were aligned to (the converged mean, or the given
            reference).
        s: (B,) scales (ones unless ``scale=True``).
        R: (B, 3, 3) rotations.
        t: (B, 3) translations.
        iterations: number of mean updates made.
        converged: whether the mean moved less than the tolerance.
    """

    aligned: np.ndarray
    reference: np.ndarray
    s: np.ndarray
    R: np.ndarray
    t: np.ndarray
    iterations: int
    converged: bool


def procrustes_align(verts: Any, reference: Any = None, *, scale: bool = False,
                     weights: Any = None, max_iters: int = 100, tol: float = 1e-10
                     ) -> ProcrustesResult:
    """Generalised Procrustes alignment of meshes sharing one topology.

    With ``reference`` given, each mesh is fitted to it once (ordinary Procrustes). Without,
    the reference starts as ``verts[0]`` and is iterated: fit every mesh to the reference,
    take the (per-vertex) mean of the aligned meshes, and re-pose that mean onto
    ``verts[0]`` (rigid, or similarity with ``scale=True``) so that the result stays in the
    first mesh's frame and size (which also stops the mean shrinking when scales are fitted).
    Iteration stops when the reference moves less than ``tol`` times its size (RMS).

    Args:
        verts: (B, V, 3) float meshes.
        reference: optional (V, 3) float target.
        scale: fit similarity transforms instead of rigid ones.
        weights: optional (V,) non-negative per-vertex weights (e.g. 0 on the jaw).
        max_iters: maximum mean updates.
        tol: relative RMS tolerance on the reference change.

    Returns:
        ProcrustesResult.

    Raises:
        ValueError: bad shapes, NaN, bad weights, reference of another vertex count.
    """
    x = check_points(verts, "verts", batched=True)
    b, v = x.shape[:2]
    fit = similarity_fit if scale else rigid_fit

    def fit_all(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        refs = np.broadcast_to(ref, x.shape)
        if scale:
            s, r, t = similarity_fit(x, refs, weights)
        else:
            r, t = rigid_fit(x, refs, weights)
            s = np.ones(b)
        return np.asarray(s), r, t

    if reference is not None:
        ref = check_points(reference, "reference")
        if ref.shape[0] != v:
            raise ValueError(f"reference: expected shape ({v}, 3), got {ref.shape}")
        s, r, t = fit_all(ref)
        return ProcrustesResult(apply_transform(x, r, t, s), ref.copy(), s, r, t, 1, True)

    if max_iters < 1:
        raise ValueError(f"max_iters: expected >= 1, got {max_iters}")
    first = x[0]
    ref = first.copy()
    size = float(np.sqrt(((first - first.mean(0)) ** 2).sum(1).mean())) or 1.0
    converged = False
    it = 0
    for it in range(1, max_iters + 1):
        s, r, t = fit_all(ref)
        mean = apply_transform(x, r, t, s).mean(axis=0)
        # re-pose the mean onto the first mesh (gauge: pose and size of verts[0])
        if scale:
            ss, rr, tt = fit(mean, first, weights)
        else:
            rr, tt = fit(mean, first, weights)
            ss = 1.0
        new_ref = apply_transform(mean, rr, tt, ss)
        change = float(np.sqrt(((new_ref - ref) ** 2).sum(1).mean()))
        ref = new_ref
        if change <= tol * size:
            converged = True
            break
    s, r, t = fit_all(ref)
    return ProcrustesResult(apply_transform(x, r, t, s), ref, s, r, t, it, converged)


# --------------------------------------------------------------------------------------------
# ICP
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ICPResult:
    """Output of :func:`icp`: the transform ``x -> s R x + t`` taking the points to the mesh.

    Attributes:
        R: (3, 3) rotation.
        t: (3,) translation.
        s: scale (1.0 unless ``scale=True``).
        rmse: root mean square point-to-surface distance over *all* points after alignment
            (outliers included).
        iterations: correspondence updates made.
        converged: whether the points moved less than the tolerance in the last step.
        distances: (P,) final point-to-surface distances.
        weights: (P,) final robust weights in [0, 1].
    """

    R: np.ndarray
    t: np.ndarray
    s: float
    rmse: float
    iterations: int
    converged: bool
    distances: np.ndarray
    weights: np.ndarray


_LOSSES = ("l2", "huber", "tukey")
_LOSS_K = {"huber": 1.345, "tukey": 4.685}


def _robust_weights(r: np.ndarray, loss: str, delta: float | None, floor: float) -> np.ndarray:
    if loss == "l2":
        return np.ones_like(r)
    if delta is None:
        sigma = 1.4826 * float(np.median(r))
        c = _LOSS_K[loss] * max(sigma, floor)
    else:
        c = float(delta)
    if loss == "huber":
        return np.minimum(1.0, c / np.maximum(r, np.finfo(float).tiny))
    u = r / c
    return np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k /= theta
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def _parse_init(init: Any) -> tuple[float, np.ndarray, np.ndarray]:
    if init is None:
        return 1.0, np.eye(3), np.zeros(3)
    if isinstance(init, ICPResult):
        return float(init.s), np.asarray(init.R, float), np.asarray(init.t, float)
    if isinstance(init, (tuple, list)) and len(init) in (2, 3):
        if len(init) == 2:
            s, (r, t) = 1.0, init
        else:
            s, r, t = init
        r = np.asarray(r, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"init: expected R (3, 3) and t (3,), got {r.shape} and {t.shape}")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t)) and np.isfinite(s) and s > 0):
            raise ValueError("init: expected finite R, t and a positive scale")
        return float(s), r, t
    raise TypeError("init: expected None, (R, t), (s, R, t) or an ICPResult")


def icp(points: Any, verts: Any, faces: Any, *, init: Any = None, max_iters: int = 50,
        loss: str = "huber", delta: float | None = None, scale: bool = False,
        point_to_plane: bool = False, tol: float = 1e-5, exact: bool = False) -> ICPResult:
    """Iterative closest point alignment of a point cloud to a triangle mesh.

    Each iteration finds, for every transformed point, its closest point on the mesh surface
    (candidate triangles from a ``cKDTree`` over triangle centroids, then the exact closest
    point on each candidate triangle), weights the residual distances ``r`` with a robust
    loss (iteratively reweighted least squares), and refits the transform:

    * point-to-point (default): the weighted rigid (or similarity, ``scale=True``) fit of the
      original points to their closest points, minimising ``sum w |s R p + t - q|^2``;
    * point-to-plane: one linearised step minimising ``sum w ((x - q) . n)^2`` with ``n`` the
      normal of the closest point's triangle (rigid only), converging faster on smooth parts.

    Robust weights: ``l2`` -> 1; ``huber`` -> ``min(1, delta / r)``; ``tukey`` ->
    ``(1 - (r / delta)^2)^2`` for ``r < delta`` else 0 (rejects gross outliers). With
    ``delta=None`` it adapts every iteration: ``delta = k * 1.4826 * median(r)`` with
    ``k = 1.345`` (huber) or ``4.685`` (tukey).

    Args:
        points: (P, 3) float points (e.g. a scan), in the mesh's units.
        verts: (V, 3) float mesh vertices.
        faces: (F, 3) int triangles.
        init: None (identity), ``(R, t)``, ``(s, R, t)`` or an earlier ICPResult.
        max_iters: maximum correspondence updates.
        loss: "huber", "l2" or "tukey".
        delta: robust threshold in distance units, or None for the adaptive one.
        scale: also fit a uniform scale (point-to-point only).
        point_to_plane: use the point-to-plane step.
        tol: stop when the points move less than ``tol`` times the cloud's bounding-box
            diagonal (RMS) in one iteration. The closest-point map is piecewise (triangle by
            triangle), so near the optimum the transform jitters by about 1e-6 of the extent
            from one iteration to the next, by an amount that depends on the BLAS kernels; the
            default 1e-5 (2 um on a 200 mm face) stops there instead of running to max_iters.
        exact: use the guaranteed-exact closest-point search (slower far from the surface).

    Returns:
        ICPResult with the transform taking ``points`` onto the mesh.

    Raises:
        ValueError: bad shapes, NaN, unknown loss, non-positive delta, scale with
            point-to-plane, or all robust weights zero.
    """
    p = check_points(points, "points")
    if loss not in _LOSSES:
        raise ValueError(f"loss: expected one of {_LOSSES}, got {loss!r}")
    if delta is not None and not (np.isfinite(delta) and delta > 0):
        raise ValueError(f"delta: expected a positive number or None, got {delta!r}")
    if scale and point_to_plane:
        raise ValueError(
            "icp: scale=True is only supported with point-to-point (point_to_plane=False)"
        )
    if max_iters < 1:
        raise ValueError(f"max_iters: expected >= 1, got {max_iters}")
    proj = MeshProjector(verts, faces)
    s, r, t = _parse_init(init)
    extent = float(np.linalg.norm(p.max(0) - p.min(0))) or 1.0
    floor = 1e-12 * extent
    x = s * p @ r.T + t
    converged = False
    it = 0
    for it in range(1, max_iters + 1):
        m = proj.project(x, exact=exact)
        w = _robust_weights(m.distance, loss, delta, floor)
        if not np.any(w > 0):
            raise ValueError(
                f"icp: every point is farther than delta={delta} from the mesh at iteration {it}"
            )
        if point_to_plane:
            n = proj.face_normals[m.face_index]
            c = (w[:, None] * x).sum(0) / w.sum()
            xc = x - c
            a = np.concatenate([np.cross(xc, n), n], axis=1)  # (P, 6)
            bvec = np.einsum("ij,ij->i", m.points - x, n)
            ata = (a * w[:, None]).T @ a
            atb = (a * w[:, None]).T @ bvec
            ata += 1e-12 * np.trace(ata) * np.eye(6)
            step = np.linalg.solve(ata, atb)
            dr = _rodrigues(step[:3])
            r = dr @ r
            t = dr @ (t - c) + c + step[3:]
        elif scale:
            s, r, t = similarity_fit(p, m.points, w)
        else:
            r, t = rigid_fit(p, m.points, w)
        x_new = s * p @ r.T + t
        move = float(np.sqrt(((x_new - x) ** 2).sum(1).mean()))
        x = x_new
        if move <= tol * extent:
            converged = True
            break
    m = proj.project(x, exact=exact)
    w = _robust_weights(m.distance, loss, delta, floor)
    rmse = float(np.sqrt(np.mean(m.distance**2)))
    return ICPResult(r, t, float(s), rmse, it, converged, m.distance, w)
