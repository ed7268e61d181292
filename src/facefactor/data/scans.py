"""Synthetic raw scans made from registered faces, for testing fitting and registration.

A raw scan differs from a registered face in every way a real one does, and
:func:`make_raw_scan` reproduces each on demand, in this order:

1. resampling to another topology: uniform surface points (``"points"``, a point cloud), or a
   depth-scanner-like mesh (``"mesh"``): those points triangulated in the view plane (Delaunay),
   triangles much longer than the sampling spacing dropped;
2. front-facing half only (``front_only``): points whose surface normal faces away from the view
   direction are removed, as a single scanner view loses them;
3. holes: every point within ``hole_radius`` mm of ``holes`` random surface points is removed;
4. Gaussian noise of ``noise`` mm per coordinate;
5. a random similarity transform (rotation up to ``max_rotation`` degrees about a random axis,
   a scale in ``scale_range``, a translation of up to ``max_translation`` mm), so the scan is in its
   own pose and units.

The result keeps what a test needs to score a fit: the transform that maps the original face's
frame to the scan's, and the scan positions of the face's landmarks (before the noise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from facefactor.geometry import barycentric_interpolate, sample_surface, vertex_normals

__all__ = ["RawScan", "make_raw_scan", "random_similarity", "RESAMPLE_KINDS"]

RESAMPLE_KINDS = ("points", "mesh")


@dataclass(frozen=True)
class RawScan:
    """A synthetic raw scan and how it relates to the face it came from.

    Attributes:
        points: (P, 3) float64 scan points (mesh vertices for ``faces`` not None).
        faces: (F, 3) int64 triangles of the scan's own topology, or None for a point cloud.
        scale, rotation, translation: the similarity ``x_scan = s R x + t`` from the face's frame.
        landmarks: (L, 3) float64 landmark positions in the scan's frame, or None.
    """

    points: np.ndarray
    faces: np.ndarray | None
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    landmarks: np.ndarray | None

    def to_scan(self, x: np.ndarray) -> np.ndarray:
        """Face-frame points (N, 3) -> scan frame."""
        return self.scale * np.asarray(x, dtype=np.float64) @ self.rotation.T + self.translation

    def from_scan(self, x: np.ndarray) -> np.ndarray:
        """Scan-frame points (N, 3) -> the face's frame."""
        return (np.asarray(x, dtype=np.float64) - self.translation) @ self.rotation / self.scale


def random_similarity(rng: np.random.Generator, max_rotation: float = 30.0,
                      scale_range: tuple[float, float] = (1.0, 1.0), max_translation: float = 50.0
                      ) -> tuple[float, np.ndarray, np.ndarray]:
    """A random similarity: rotation of at most ``max_rotation`` degrees about a uniform axis,
    a log-uniform scale in ``scale_range``, a translation uniform in a cube of half-side
    ``max_translation``. Returns ``(s, R (3, 3), t (3,))``."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(max_rotation) * rng.uniform(-1.0, 1.0)
    lo, hi = scale_range
    if not (0 < lo <= hi):
        raise ValueError(f"scale_range: expected 0 < low <= high, got {scale_range}")
    s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    t = rng.uniform(-max_translation, max_translation, size=3)
    return s, Rotation.from_rotvec(axis * angle).as_matrix(), t


def make_raw_scan(verts: Any, faces: Any, *, resample: str = "points", n_points: int = 30000,
                  front_only: bool = False, view: Any = (0.0, 0.0, 1.0), holes: int = 0,
                  hole_radius: float = 10.0, noise: float = 0.0, max_rotation: float = 0.0,
                  scale_range: tuple[float, float] = (1.0, 1.0), max_translation: float = 0.0,
                  landmarks: Any = None, seed: Any = 0) -> RawScan:
    """A raw scan of a registered face; see the module docstring for each step.

    Args:
        verts: (V, 3) float face vertices, mm.
        faces: (F, 3) int triangles.
        resample: "points" (a point cloud) or "mesh" (the points triangulated in the view plane).
        n_points: surface points drawn before the front-only cut and the holes.
        front_only: keep the half facing ``view``.
        view: (3,) direction from the face towards the scanner (the face's frame).
        holes: number of holes.
        hole_radius: radius of each hole, mm.
        noise: Gaussian noise std per coordinate, mm (after the holes, before the transform).
        max_rotation, scale_range, max_translation: the random similarity (see
            :func:`random_similarity`); the defaults leave the scan in the face's frame.
        landmarks: (L,) int vertex indices whose scan positions to return, or None.
        seed: None, an int or a numpy Generator.

    Returns:
        RawScan.

    Raises:
        ValueError: unknown ``resample``, ``n_points < 4``, negative noise, radius or holes, or
            nothing left after the cuts.
    """
    if resample not in RESAMPLE_KINDS:
        raise ValueError(f"resample: expected one of {RESAMPLE_KINDS}, got {resample!r}")
    if not isinstance(n_points, (int, np.integer)) or n_points < 4:
        raise ValueError(f"n_points: expected an integer >= 4, got {n_points!r}")
    if noise < 0 or hole_radius < 0 or holes < 0:
        raise ValueError("noise, hole_radius and holes must be >= 0")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fi, bary = sample_surface(v, f, int(n_points), seed=rng)
    pts = barycentric_interpolate(v, f, fi, bary)
    vn = vertex_normals(v, f)
    nrm = barycentric_interpolate(vn, f, fi, bary)
    d = np.asarray(view, dtype=np.float64)
    d = d / np.linalg.norm(d)
    keep = np.ones(pts.shape[0], dtype=bool)
    if front_only:
        keep &= nrm @ d > 0.0
    if holes:
        cand = np.flatnonzero(keep)
        centres = pts[rng.choice(cand, size=min(int(holes), cand.size), replace=False)]
        for c in centres:
            keep &= np.linalg.norm(pts - c, axis=1) > hole_radius
    pts = pts[keep]
    if pts.shape[0] < 4:
        raise ValueError(f"make_raw_scan: only {pts.shape[0]} points left after the cuts")
    tri = None
    if resample == "mesh":
        # A depth-scanner-like mesh: triangulate in the view plane, drop long triangles.
        a = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(d, a)
        uv = np.stack([pts @ a, pts @ b], axis=1)
        tri = Delaunay(uv).simplices.astype(np.int64)
        # consistent orientation: counter-clockwise seen from the scanner
        e1 = uv[tri[:, 1]] - uv[tri[:, 0]]
        e2 = uv[tri[:, 2]] - uv[tri[:, 0]]
        flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
        tri[flip] = tri[flip][:, [0, 2, 1]]
        lengths = np.stack([np.linalg.norm(pts[tri[:, i]] - pts[tri[:, (i + 1) % 3]], axis=1)
                            for i in range(3)], axis=1).max(axis=1)
        total = float(np.sum(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                            axis=1)) / 2)
        spacing = np.sqrt(total / n_points)
        tri = tri[lengths < 4.0 * spacing]
        used = np.unique(tri)
        remap = np.full(pts.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        pts, tri = pts[used], remap[tri]
    if noise:
        pts = pts + rng.normal(scale=float(noise), size=pts.shape)
    s, r, t = random_similarity(rng, max_rotation, scale_range, max_translation)
    lm = None
    if landmarks is not None:
        lm = s * v[np.asarray(landmarks, dtype=np.int64)] @ r.T + t
    return RawScan(s * pts @ r.T + t, tri, s, r, t, lm)
