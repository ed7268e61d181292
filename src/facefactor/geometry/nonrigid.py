"""Non-rigid ICP: a template mesh deformed onto a scan (Amberg, Romdhani and Vetter, CVPR 2007).

Every template vertex ``v_i`` gets its own affine transform ``X_i`` (4, 3), so the deformed vertex
is ``[v_i^T, 1] X_i``. For a stiffness ``alpha`` the transforms minimise (Amberg et al. 2007, eq. 5-8)

    E(X) = alpha^2 ||(M kron G) X||^2 + ||W (D X - U)||^2 + beta^2 ||D_L X - U_L||^2

with ``M`` the (E, V) node-arc incidence matrix of the template's edges, ``G = diag(1, 1, 1,
gamma)`` weighing the rotation-and-skew part against the translation, ``D`` the (V, 4V) sparse
matrix of the template's homogeneous vertices, ``U`` (V, 3) the vertices' current closest points on
the scan and ``W`` their weights, and the optional landmark term pinning vertices ``L`` to
positions ``U_L``. Each ``alpha`` of a decreasing schedule alternates closest points (a
``cKDTree`` on the scan's points, or the exact closest point on the scan's triangles) with the
sparse linear least-squares solve of ``X`` (normal equations by SciPy's conjugate gradients,
warm-started from the previous solve) until the vertices
stop moving; stiff stages first fit the face's pose and shape globally, soft stages the detail.

Holes and outliers (Amberg et al. §3.3): a correspondence gets weight 0 when the closest scan point
is farther than ``max_distance``, when the normals disagree by more than ``max_angle``, when the
closest point lies much nearer to another part of the template (``reciprocal``), or, for a
scan mesh, when the closest point lies on the scan's border (for a point cloud: when the offset to
the closest point is mostly tangential, see ``_Target``); those vertices then follow the
stiffness term alone and are reported as unmatched (:attr:`NonrigidResult.matched`) instead of being
passed off as measured.

The solve runs on coordinates centred on the template and divided by its RMS radius, so the
stiffness schedule does not depend on the units; results are returned in the input units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from .deformation import vertex_normals
from .sampling import MeshProjector
from .topology import boundary_edges, edges

__all__ = ["NonrigidResult", "nonrigid_icp", "point_normals", "DEFAULT_STIFFNESS"]

#: The stiffness schedule (alpha per stage, unit-free: coordinates are divided by the template's
#: RMS radius before the solve). Amberg et al. 2007 use a decreasing sequence of this kind.
DEFAULT_STIFFNESS: tuple[float, ...] = (50.0, 20.0, 8.0, 3.0, 1.5, 0.8)


@dataclass(frozen=True)
class NonrigidResult:
    """Output of :func:`nonrigid_icp`.

    Attributes:
        vertices: (V, 3) float64 the deformed template, in the input units.
        matched: (V,) bool, vertices with a scan correspondence accepted in the last iteration;
            the others (holes, parts the scan does not show) were moved only by the stiffness term.
        distances: (V,) float64 distance from each deformed vertex to its closest scan point.
        transforms: (V, 4, 3) float64 per-vertex affine transforms in the normalised frame.
        iterations: total correspondence updates over all stages.
        stages: number of stiffness stages run.
    """

    vertices: np.ndarray
    matched: np.ndarray
    distances: np.ndarray
    transforms: np.ndarray
    iterations: int
    stages: int


def _check_points(x: Any, name: str) -> np.ndarray:
    p = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"{name}: expected points of shape (P, 3) with P >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains NaN or inf")
    return p


def _check_faces(faces: Any, n: int, name: str = "faces") -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}: expected triangles of shape (F, 3), got {f.shape}")
    if f.dtype == bool or not np.issubdtype(f.dtype, np.integer):
        raise TypeError(f"{name}: expected integer indices, got dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= n):
        raise ValueError(f"{name}: vertex indices must lie in [0, {n}), found [{f.min()}, {f.max()}]")
    return f.astype(np.int64)


def point_normals(points: Any, k: int = 12) -> np.ndarray:
    """Unoriented unit normals of a point cloud from the PCA of each point's ``k`` neighbours.

    Args:
        points: (P, 3) float points.
        k: neighbours per point (including itself).

    Returns:
        (P, 3) float64 unit normals (the direction of least spread; the sign is arbitrary).
    """
    return _normals_and_spacing(_check_points(points, "points"), k)[0]


def _normals_and_spacing(p: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, 3) PCA normals, (P,) local spacing (mean distance to the ``k - 1`` nearest others) and
    (P, 3) the neighbourhoods' centroids."""
    kk = int(min(max(k, 3), p.shape[0]))
    dist, nbr = cKDTree(p).query(p, k=kk)
    q = p[np.asarray(nbr).reshape(p.shape[0], kk)]  # (P, k, 3)
    centroid = q.mean(axis=1)
    q = q - centroid[:, None]
    cov = np.einsum("pki,pkj->pij", q, q)
    _, vec = np.linalg.eigh(cov)
    spacing = np.asarray(dist).reshape(p.shape[0], kk)[:, 1:].mean(axis=1) if kk > 1 else np.zeros(p.shape[0])
    return vec[:, :, 0], spacing, centroid


def _incidence(faces: np.ndarray, n: int) -> sp.csr_matrix:
    e = edges(faces).T  # (E, 2)
    m = e.shape[0]
    rows = np.repeat(np.arange(m), 2)
    cols = e.reshape(-1)
    vals = np.tile([-1.0, 1.0], m)
    return sp.csr_matrix((vals, (rows, cols)), shape=(m, n))


def _homogeneous(v: np.ndarray, rows: np.ndarray | None = None) -> sp.csr_matrix:
    """(R, 4V) sparse matrix whose row r holds [v_i, 1] at columns 4i..4i+3 (i = rows[r])."""
    n = v.shape[0]
    idx = np.arange(n) if rows is None else np.asarray(rows, dtype=np.int64)
    r = idx.shape[0]
    vals = np.concatenate([v[idx], np.ones((r, 1))], axis=1).reshape(-1)
    cols = (4 * idx[:, None] + np.arange(4)).reshape(-1)
    return sp.csr_matrix((vals, (np.repeat(np.arange(r), 4), cols)), shape=(r, 4 * n))


class _Target:
    """Closest points, their normals and border flags on the scan (a mesh or a point cloud).

    A point cloud has no border edges; its border is found from the correspondence itself. The
    closest point ``u`` of a vertex ``x`` inside the sampled surface lies along the normal from
    ``x`` (the tangential part of ``x - u`` is at most about one point spacing, the radius of
    ``u``'s Voronoi cell on the surface); a vertex beyond the scan's edge (a cut-off side, a hole)
    finds a point on the edge, offset mostly tangentially. So a correspondence whose tangential
    offset exceeds ``border_ratio`` times the local spacing at ``u`` counts as on the border: the
    point-cloud form of Amberg et al.'s (2007, §3.3) border rejection. Without it the unseen parts
    of the template are dragged onto the scan's edge.

    Normals: a point cloud's PCA normals have no sign, and a raw scan mesh need not be consistently
    oriented. :meth:`orient` gives each scan normal the side of the nearest vertex normal of the
    aligned template, once before the first stage, so the normal test can be signed: a surface of
    the template that faces away (the inside of the lips, the mouth cavity) is not matched to the
    scan's front surface beside it.
    """

    def __init__(self, points: np.ndarray, faces: np.ndarray | None, normal_k: int,
                 border_ratio: float = 1.0, plane: bool = True):
        self.points = points
        self.faces = faces
        if faces is not None:
            self.projector = MeshProjector(points, faces)
            self.face_normals = self.projector.face_normals.copy()
            be = boundary_edges(faces).T  # (E, 2)
            self._border = {tuple(sorted(map(int, e))) for e in be}
        else:
            self.tree = cKDTree(points)
            self.normals, self.spacing, self.centroids = _normals_and_spacing(points, normal_k)
            self.plane = bool(plane)
            self.border_ratio = float(border_ratio)

    def orient(self, verts: np.ndarray, normals: np.ndarray) -> None:
        """Flip each scan normal to the side of the nearest of ``verts``' ``normals``."""
        if self.faces is None:
            at, own = self.points, self.normals
        else:
            at, own = self.points[self.faces].mean(axis=1), self.face_normals
        _, j = cKDTree(verts).query(at)
        flip = np.einsum("ij,ij->i", own, normals[j]) < 0
        own[flip] *= -1.0

    def closest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(closest points (V, 3), unit normals there (V, 3), on-border flags (V,))."""
        if self.faces is None:
            _, j = self.tree.query(x)
            u, un = self.points[j], self.normals[j]
            off = x - u
            tangential = off - np.einsum("ij,ij->i", off, un)[:, None] * un
            border = np.linalg.norm(tangential, axis=1) > self.border_ratio * self.spacing[j]
            if self.plane:  # the foot of x on the plane fitted to u's neighbours
                u = x - np.einsum("ij,ij->i", x - self.centroids[j], un)[:, None] * un
            return u, un, border
        m = self.projector.project(x, exact=False)
        n = self.face_normals[m.face_index]
        border = np.zeros(x.shape[0], dtype=bool)
        if self._border:
            tri = self.faces[m.face_index]  # (V, 3)
            for k in range(3):  # edge opposite vertex k lies on the border and bary_k ~ 0
                a, b = tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]
                on_edge = m.bary[:, k] < 1e-6
                if on_edge.any():
                    idx = np.flatnonzero(on_edge)
                    hit = np.fromiter(((min(a[i], b[i]), max(a[i], b[i])) in self._border for i in idx),
                                      dtype=bool, count=idx.size)
                    border[idx[hit]] = True
        return m.points, n, border


def _solve(lhs: sp.csr_matrix, rhs: np.ndarray, x0: np.ndarray, iters: int, rtol: float = 1e-7
           ) -> np.ndarray:
    """Solve the SPD normal equations ``lhs X = rhs`` (4V, 3) by Jacobi-preconditioned conjugate
    gradients, the three columns at once, warm-started from the previous transforms ``x0``.

    (Reductions are element-wise sums, not BLAS dot products, whose threads oversubscribe a
    loaded machine.)
    """
    inv_diag = 1.0 / lhs.diagonal()[:, None]
    x = x0.copy()
    r = rhs - lhs @ x
    z = r * inv_diag
    p = z.copy()
    rz = (r * z).sum(0)
    stop = rtol * np.sqrt((rhs * rhs).sum(0)) + 1e-300
    for _ in range(iters):
        if np.all(np.sqrt((r * r).sum(0)) <= stop):
            break
        ap = lhs @ p
        alpha = rz / np.maximum((p * ap).sum(0), 1e-300)
        x += alpha * p
        r -= alpha * ap
        z = r * inv_diag
        rz_new = (r * z).sum(0)
        p = z + (rz_new / np.maximum(rz, 1e-300)) * p
        rz = rz_new
    return x


def nonrigid_icp(verts: Any, faces: Any, target: Any, target_faces: Any = None, *,
                 stiffness: Sequence[float] = DEFAULT_STIFFNESS, gamma: float = 1.0,
                 landmarks: Any = None, landmark_targets: Any = None, landmark_weight: float = 1.0,
                 max_distance: float | None = 10.0, max_angle: float = 60.0,
                 max_iters: int = 8, tol: float = 1e-3, reject_border: bool = True,
                 border_ratio: float = 1.0, reciprocal: bool = True, hold_unmatched: float = 0.0,
                 point_to_plane: bool = True,
                 normal_k: int = 12,
                 cg_iters: int = 300) -> NonrigidResult:
    """Deform a template onto a scan by non-rigid ICP (Amberg et al. 2007); see the module docstring.

    The template should already be roughly aligned with the scan (similarity alignment from
    landmarks, rigid ICP, or a model fit: :func:`facefactor.apps.fit.fit`).

    Args:
        verts: (V, 3) float template vertices, in the scan's units.
        faces: (F, 3) int template triangles.
        target: (P, 3) float scan points (or scan mesh vertices).
        target_faces: (F', 3) int scan triangles, or None for a point cloud.
        stiffness: decreasing alpha per stage (unit-free).
        gamma: weight of the translation column in the stiffness term.
        landmarks: (L,) int template vertex indices, or None.
        landmark_targets: (L, 3) float their positions on the scan (NaN rows are skipped).
        landmark_weight: beta at the first stage; it falls with alpha (beta_k = weight * alpha_k /
            alpha_0), so landmarks guide the stiff stages and let the data decide the soft ones.
        max_distance: reject correspondences farther than this (input units); None: no limit.
        max_angle: reject correspondences whose normals differ by more than this (degrees; the
            scan's normals are first oriented from the aligned template, so scans of either
            orientation work, and point clouds too).
        max_iters: correspondence updates per stage at most.
        tol: a stage ends when the vertices move less than ``tol`` (normalised units, RMS).
        reject_border: reject closest points on the scan's border: a scan mesh's border edges, or
            for a point cloud a closest point offset tangentially by more than ``border_ratio``
            times the cloud's local spacing there (see ``_Target``).
        border_ratio: the point-cloud border test's threshold (spacing: the mean distance of a
            scan point to its ``normal_k - 1`` nearest others).
        reciprocal: reject a correspondence ``x -> u`` when ``u`` lies nearer to another vertex of
            the current template than to ``x`` by more than the template's mean edge length (the
            reciprocal test of ICP correspondences): ``x`` is then a part of the template hidden
            behind the surface that explains ``u``, such as the mouth cavity behind the lips.
        hold_unmatched: weight of a term holding each vertex without an accepted correspondence at
            its start position (0: Amberg et al.'s formulation, such vertices follow the stiffness
            term alone; 1: as strongly as a matched vertex is pulled to the scan). For a start
            fitted by a model, the model's guess where the scan says nothing.
        point_to_plane: for a point cloud, the target of a vertex is its foot on the plane fitted
            to its closest point's ``normal_k`` neighbours (their centroid and PCA normal) instead
            of the closest point itself, whose noise the soft stages would otherwise follow.
        normal_k: neighbours for point-cloud normals.
        cg_iters: conjugate-gradient iterations per solve at most.

    Returns:
        NonrigidResult.

    Raises:
        ValueError: bad shapes, non-finite values, an empty or increasing stiffness schedule,
            landmarks without targets (or of different lengths), or no correspondence accepted.
    """
    v0 = _check_points(verts, "verts")
    f = _check_faces(faces, v0.shape[0])
    tp = _check_points(target, "target")
    tf = None if target_faces is None else _check_faces(target_faces, tp.shape[0], "target_faces")
    alphas = [float(a) for a in stiffness]
    if not alphas or any(not np.isfinite(a) or a <= 0 for a in alphas):
        raise ValueError(f"stiffness: expected a non-empty schedule of positive numbers, got {alphas}")
    if any(b > a for a, b in zip(alphas, alphas[1:])):
        raise ValueError(f"stiffness: expected a non-increasing schedule, got {alphas}")
    if not (np.isfinite(border_ratio) and border_ratio > 0):
        raise ValueError(f"border_ratio: expected a positive number, got {border_ratio!r}")
    if not (np.isfinite(hold_unmatched) and hold_unmatched >= 0):
        raise ValueError(f"hold_unmatched: expected a number >= 0, got {hold_unmatched!r}")
    if max_iters < 1:
        raise ValueError(f"max_iters: expected >= 1, got {max_iters}")
    if max_distance is not None and not (np.isfinite(max_distance) and max_distance > 0):
        raise ValueError(f"max_distance: expected a positive number or None, got {max_distance!r}")
    lm_idx = lm_pos = None
    if landmarks is not None or landmark_targets is not None:
        if landmarks is None or landmark_targets is None:
            raise ValueError("landmarks and landmark_targets: give both or neither")
        lm_idx = np.asarray(landmarks, dtype=np.int64).reshape(-1)
        lm_pos = np.asarray(landmark_targets, dtype=np.float64)
        if lm_pos.shape != (lm_idx.shape[0], 3):
            raise ValueError(f"landmark_targets: expected shape ({lm_idx.shape[0]}, 3), got {lm_pos.shape}")
        if lm_idx.size and (lm_idx.min() < 0 or lm_idx.max() >= v0.shape[0]):
            raise ValueError(f"landmarks: vertex indices must lie in [0, {v0.shape[0]})")
        keep = np.all(np.isfinite(lm_pos), axis=1)
        lm_idx, lm_pos = lm_idx[keep], lm_pos[keep]
        if lm_idx.size == 0:
            lm_idx = lm_pos = None

    # Normalised frame: centred on the template, unit RMS radius.
    centre = v0.mean(axis=0)
    scale = float(np.sqrt(((v0 - centre) ** 2).sum(1).mean())) or 1.0
    v = (v0 - centre) / scale
    tgt = _Target((tp - centre) / scale, tf, normal_k, border_ratio, point_to_plane)
    if lm_pos is not None:
        lm_pos = (lm_pos - centre) / scale
    dmax = np.inf if max_distance is None else float(max_distance) / scale
    cos_max = float(np.cos(np.deg2rad(max_angle)))
    tgt.orient(v, vertex_normals(v, f))
    slack = float(np.linalg.norm(v[edges(f)[0]] - v[edges(f)[1]], axis=1).mean()) if f.size else 0.0

    def accept(cur: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest points, distances and the accepted-correspondence mask of the vertices ``cur``."""
        u, un, border = tgt.closest(cur)
        dist = np.linalg.norm(u - cur, axis=1)
        ok = dist <= dmax
        ok &= np.einsum("ij,ij->i", vertex_normals(cur, f), un) >= cos_max
        if reject_border:
            ok &= ~border
        if reciprocal:
            # u lies much nearer to another part of the template than to this vertex: the vertex
            # is hidden behind that part (the mouth cavity behind the lips), not its match.
            near, _ = cKDTree(cur).query(u)
            ok &= near >= dist - slack
        return u, dist, ok

    n = v.shape[0]
    mg = sp.kron(_incidence(f, n), sp.diags([1.0, 1.0, 1.0, float(gamma)])).tocsr()
    stiff = (mg.T @ mg).tocsc()
    d = _homogeneous(v).tocsr()
    dl = _homogeneous(v, lm_idx) if lm_idx is not None else None
    x = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))  # (4V, 3) identity transforms
    cur = v.copy()
    w = np.zeros(n)
    dist = np.zeros(n)
    total = 0
    for k, alpha in enumerate(alphas):
        beta = landmark_weight * alpha / alphas[0]
        for _ in range(max_iters):
            total += 1
            u, dist, ok = accept(cur)
            w = ok.astype(np.float64)
            if hold_unmatched > 0:  # vertices without a match are held at their start positions
                w = np.where(ok, 1.0, float(hold_unmatched))
                u = np.where(ok[:, None], u, v)
            if not ok.any() and lm_idx is None:
                raise ValueError(
                    f"nonrigid_icp: no correspondence accepted at stage {k + 1} (every template vertex is "
                    f"farther than max_distance={max_distance} from the scan, or its normal disagrees); "
                    "align the template with the scan first")
            wd = sp.diags(w) @ d
            lhs = alpha**2 * stiff + (wd.T @ wd)
            rhs = wd.T @ (w[:, None] * u)
            if dl is not None:
                lhs = lhs + beta**2 * (dl.T @ dl)
                rhs = rhs + beta**2 * (dl.T @ lm_pos)
            lhs = (lhs + 1e-10 * sp.identity(4 * n)).tocsr()
            x_new = _solve(lhs, np.asarray(rhs), x, cg_iters)
            new = d @ x_new
            move = float(np.sqrt(((new - cur) ** 2).sum(1).mean()))
            x, cur = x_new, new
            if move < tol:
                break
    _, dist, matched = accept(cur)
    return NonrigidResult(cur * scale + centre, matched, dist * scale, x.reshape(n, 4, 3), total,
                          len(alphas))
