"""Signed distances to face meshes, and the SDF samples that implicit face models learn from.

A registered face is an open surface (a rim around the face, holes at the eyes and the mouth),
so "inside" is not defined until it is closed. Gu's thesis (section 4.2.1, after ImFace) makes
*pseudo-watertight* shapes: crop, remove hidden inner surfaces, close. Here the closure is
:func:`close_holes`: every boundary loop gets a fan of triangles (a *lid*) to one new vertex,
the centroid of the loop for the small loops (eyes, mouth) and, for the longest loop (the face's
rim), a point pushed back behind the face by ``lid_depth`` times the face's depth along its mean
normal, so the lid is a shallow cone behind the face rather than a sheet through it. The result
is a closed, consistently oriented surface whose inside is the volume behind the face; the
registered faces carry no inner surfaces (mouth cavity, eyeballs), so nothing needs removing.

Signs come from the generalised winding number of the closed mesh (Jacobson et al. 2013; the
fast hierarchical approximation of Barill et al. 2018, through the ``libigl`` package): inside
where the winding number exceeds 1/2. On a closed mesh it agrees with the parity of ray
crossings and, unlike the pseudo-normal test, it stays right where the lid meets the face at a
sharp crease or where an eye or mouth lid cuts through an eyelid or lip (on ICT faces the two
tests disagree on about 1 point in 4,000, all within a few mm of such places). Distances are
exact point-to-triangle distances (libigl's AABB tree). Sign convention: negative inside, positive outside (the thesis, section
2.4.2), millimetres.

:func:`sample_sdf` draws what an SDF network is trained on (thesis section 4.2.3): points on the
face surface with unit normals (SDF 0), points near it (the surface points moved by Gaussian
noise), and points uniform in a bounding ball, the last two with their signed distance.

``libigl`` is an optional dependency (``pip install facefactor[sdf]``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .sampling import _check_faces, _check_points, _rng, sample_surface
from .topology import boundary_edges, boundary_loops

__all__ = ["SIGN_METHODS", "SDFSamples", "close_holes", "signed_distance", "sample_sdf",
           "uniform_ball"]

#: Ways to sign a distance: ``winding`` (the fast generalised winding number, the default) or
#: ``pseudonormal`` (angle-weighted pseudo-normal of the closest feature; exact on closed
#: manifold meshes without self-intersections, and slightly cheaper).
SIGN_METHODS = ("winding", "pseudonormal")


def _igl() -> Any:
    # libigl parallelises each query batch over all cores; parallel workers set
    # IGL_NUM_THREADS=1 themselves (see facefactor.data.sdf_store).
    try:
        import igl
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "signed distances need the libigl package: pip install 'facefactor[sdf]'"
        ) from exc
    return igl


@dataclass(frozen=True)
class SDFSamples:
    """SDF training samples of one mesh (float32 would be the store's dtype; here float64).

    Attributes:
        surface_points: (S, 3) points on the surface (SDF 0).
        surface_normals: (S, 3) unit normals there (barycentric blend of area-weighted
            vertex normals, pointing out of the closed shape).
        near_points: (N, 3) points near the surface.
        near_sdf: (N,) their signed distances (mm, negative inside).
        uniform_points: (U, 3) points uniform in the bounding ball.
        uniform_sdf: (U,) their signed distances.
    """

    surface_points: np.ndarray
    surface_normals: np.ndarray
    near_points: np.ndarray
    near_sdf: np.ndarray
    uniform_points: np.ndarray
    uniform_sdf: np.ndarray


def close_holes(verts: Any, faces: Any, *, lid_depth: float = 0.5,
                forward: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Close every boundary loop of a surface with a fan of triangles (pseudo-watertight).

    The original vertices and triangles come first, unchanged and in order; each loop adds one
    vertex (appended in :func:`~facefactor.geometry.boundary_loops` order) and one triangle per
    boundary edge, oriented to match the surface. The longest loop's vertex is its centroid
    moved back by ``lid_depth`` times the surface's extent along ``forward``; the other loops'
    vertices are their centroids. A closed mesh is returned as it came.

    Args:
        verts: (V, 3) float vertices.
        faces: (F, 3) int triangles, consistently oriented with normals pointing out of the
            head (the lids close the volume on the side the normals point away from).
        lid_depth: how far behind the rim the rim's lid vertex goes, as a fraction of the
            surface's depth along ``forward`` (>= 0).
        forward: optional (3,) direction the face looks along; default the area-weighted mean
            of the face normals.

    Returns:
        verts: (V + K, 3) float64, faces: (F + E_b, 3) int64 for K loops and E_b boundary edges.

    Raises:
        ValueError: bad shapes, a non-manifold boundary (a vertex on two loops), a negative
            ``lid_depth`` or a zero ``forward``.
    """
    v = _check_points(verts, "verts")
    f = _check_faces(faces, v.shape[0])
    if not (np.isfinite(lid_depth) and lid_depth >= 0):
        raise ValueError(f"lid_depth: expected a non-negative number, got {lid_depth!r}")
    loops = boundary_loops(f)
    if not loops:
        return v.copy(), f.copy()
    starts = np.concatenate(loops)
    if np.unique(starts).size != starts.size:
        raise ValueError("close_holes: a vertex lies on two boundary loops (non-manifold "
                         "boundary); cannot close the surface with lids")
    if forward is None:
        tri = v[f]
        fwd = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    else:
        fwd = np.asarray(forward, dtype=np.float64).reshape(-1)
        if fwd.shape != (3,):
            raise ValueError(f"forward: expected a (3,) direction, got shape {fwd.shape}")
    norm = float(np.linalg.norm(fwd))
    if not norm > 0:
        raise ValueError("close_holes: the forward direction is zero (pass forward=)")
    fwd = fwd / norm
    along = v @ fwd
    depth = float(along.max() - along.min())
    perimeter = [float(np.linalg.norm(v[lp] - v[np.roll(lp, -1)], axis=1).sum()) for lp in loops]
    rim = int(np.argmax(perimeter))
    new_v, new_f = [v], [f]
    nv = v.shape[0]
    for k, lp in enumerate(loops):
        apex = v[lp].mean(axis=0)
        if k == rim:
            apex = apex - lid_depth * depth * fwd
        new_v.append(apex[None])
        # the loop runs a -> b as in its triangle; the lid uses b -> a
        new_f.append(np.stack([np.roll(lp, -1), lp, np.full(lp.size, nv)], axis=1))
        nv += 1
    return np.concatenate(new_v), np.concatenate(new_f).astype(np.int64)


def _check_closed(f: np.ndarray) -> None:
    be = boundary_edges(f)
    if be.shape[1]:
        raise ValueError(
            f"signed_distance: the mesh is not closed ({be.shape[1]} boundary edges, the first "
            f"{int(be[0, 0])}-{int(be[1, 0])}); close it first (facefactor.geometry.close_holes)"
        )


def signed_distance(points: Any, verts: Any, faces: Any, *, sign: str = "winding",
                    check: bool = True) -> np.ndarray:
    """Signed distance from points to a closed triangle mesh (negative inside).

    Args:
        points: (P, 3) float query points.
        verts: (V, 3) float vertices of a closed, consistently oriented mesh.
        faces: (F, 3) int triangles.
        sign: one of :data:`SIGN_METHODS`.
        check: verify that the mesh is closed (every edge in two triangles).

    Returns:
        (P,) float64 signed distances.

    Raises:
        ValueError: bad shapes or values, an unknown ``sign``, or an open mesh.
        ImportError: libigl is not installed.
    """
    if sign not in SIGN_METHODS:
        raise ValueError(f"sign: expected one of {SIGN_METHODS}, got {sign!r}")
    p = _check_points(points, "points", allow_empty=True)
    v = _check_points(verts, "verts")
    f = _check_faces(faces, v.shape[0])
    if check:
        _check_closed(f)
    if p.shape[0] == 0:
        return np.zeros(0)
    igl = _igl()
    p = np.ascontiguousarray(p)
    v = np.ascontiguousarray(v)
    f = np.ascontiguousarray(f, dtype=np.int64)
    if sign == "pseudonormal":
        s, _, _, _ = igl.signed_distance(p, v, f, igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        return np.asarray(s, dtype=np.float64)
    # libigl's combined fast-winding-number signed distance shortens far distances (0.13 mm at
    # 66 mm on a face); the exact AABB distance and the winding number are taken apart instead.
    d, _, _, _ = igl.signed_distance(p, v, f, igl.SIGNED_DISTANCE_TYPE_UNSIGNED)
    w = igl.fast_winding_number(v, f, p)
    return np.where(np.asarray(w) > 0.5, -1.0, 1.0) * np.abs(np.asarray(d, dtype=np.float64))


def uniform_ball(n: int, center: Any, radius: float, *, seed: Any = None) -> np.ndarray:
    """``n`` points uniform in the ball of ``radius`` about ``center``: (n, 3) float64."""
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius: expected a positive number, got {radius!r}")
    c = np.asarray(center, dtype=np.float64).reshape(3)
    rng = _rng(seed)
    d = rng.standard_normal((int(n), 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    r = radius * rng.random(int(n)) ** (1.0 / 3.0)
    return c + d * r[:, None]


def sample_sdf(verts: Any, faces: Any, *, surface: int, near: int, uniform: int,
               center: Any, radius: float, near_sigma: Sequence[float] = (1.0, 5.0),
               sign: str = "winding", lid_depth: float = 0.5, seed: Any = None) -> SDFSamples:
    """SDF samples of one face: surface points with normals, near and uniform points with SDF.

    The open face is closed with :func:`close_holes`; surface and near points are drawn on the
    face itself (by area, not on the lids); near points are surface points plus isotropic
    Gaussian noise, the ``near`` of them split evenly over the ``near_sigma`` scales; uniform
    points fill the ball (``center``, ``radius``). Distances and signs are to the closed mesh.

    Args:
        verts: (V, 3) float face vertices (mm).
        faces: (F, 3) int triangles, normals pointing out of the head.
        surface, near, uniform: sample counts (>= 0).
        center: (3,) centre of the bounding ball; radius: its radius (mm).
        near_sigma: standard deviations (mm) of the near-surface noise.
        sign: one of :data:`SIGN_METHODS`.
        lid_depth: see :func:`close_holes`.
        seed: None, an int, or a ``numpy.random.Generator``.

    Returns:
        :class:`SDFSamples` (float64).
    """
    for name, n in (("surface", surface), ("near", near), ("uniform", uniform)):
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
            raise ValueError(f"{name}: expected a non-negative integer count, got {n!r}")
    sig = np.asarray(near_sigma, dtype=np.float64).reshape(-1)
    if sig.size == 0 or not np.all(np.isfinite(sig) & (sig > 0)):
        raise ValueError(f"near_sigma: expected positive standard deviations, got {near_sigma!r}")
    v = _check_points(verts, "verts")
    f = _check_faces(faces, v.shape[0])
    rng = _rng(seed)
    from .deformation import vertex_normals

    vn = vertex_normals(v, f)
    fi, bc = sample_surface(v, f, int(surface) + int(near), seed=rng)
    corners = f[fi]  # (S + N, 3)
    pts = np.einsum("pk,pkc->pc", bc, v[corners])
    nrm = np.einsum("pk,pkc->pc", bc, vn[corners])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    s_pts, s_nrm = pts[:surface], nrm[:surface]
    scale = sig[np.arange(int(near)) % sig.size]
    n_pts = pts[surface:] + rng.standard_normal((int(near), 3)) * scale[:, None]
    u_pts = uniform_ball(int(uniform), center, radius, seed=rng)
    cv, cf = close_holes(v, f, lid_depth=lid_depth)
    d = signed_distance(np.concatenate([n_pts, u_pts]), cv, cf, sign=sign, check=False)
    return SDFSamples(surface_points=s_pts, surface_normals=s_nrm, near_points=n_pts,
                      near_sdf=d[:near], uniform_points=u_pts, uniform_sdf=d[near:])

