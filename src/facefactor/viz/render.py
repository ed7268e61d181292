"""A small headless software rasteriser in numpy: shaded mesh renders, grids, colour maps, PNG.

No display, GPU, OpenGL or image library is needed: triangles are rasterised with numpy, text is
drawn with a built-in 5x7 bitmap font and PNG files are encoded with :mod:`zlib`.

Conventions:
    * World coordinates are those of the faces in this package: millimetres, +x to the subject's
      left (the viewer's right in a front view), +y up, +z towards the viewer.
    * A view is a rotation ``R`` (3, 3): view coordinates are ``verts @ R.T``; the image x axis is
      view +x (to the right), the image y axis is view +y (up) and view +z points at the camera.
      ``"front"`` is the identity, ``"side"`` a 90 degree turn about +y that shows the subject's
      left profile (the camera on the subject's left, the nose pointing to the image's left) and
      ``"three_quarter"`` a 45 degree turn the same way.
    * Projection is orthographic, fitted to the bounds of the mesh (or of ``fit_to`` points) with
      a 6 % margin, keeping the aspect ratio.
    * Rasterisation: a pixel is covered when its centre lies inside a triangle (edge tests with a
      tolerance of 1e-9, so shared edges leave no holes); the z-buffer keeps the fragment nearest
      to the camera; colours (or scalars, mapped after interpolation) and vertex normals are
      interpolated with perspective-free barycentric weights.
    * Shading: Blinn-Phong from area-weighted vertex normals, ``ambient 0.28 + diffuse 0.72 *
      max(0, n.l)`` times the colour plus ``0.12 * max(0, n.h)^24`` white specular, light from the
      upper left front by default. Open surfaces are lit two-sided: where the camera sees the back
      of a triangle the normal is flipped and the colour darkened by ``back_shade`` (0.6), so the
      inside of a mask (through the mouth) reads as inside.
    * Triangles are rasterised in batches grouped by the size of their pixel bounding box (1, 2,
      4, ... pixels), each batch fully vectorised: a 6.7k-vertex face at 256 x 256 takes a few
      tens of milliseconds.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from typing import Sequence

import numpy as np

from facefactor._atomic import atomic_path

__all__ = [
    "VIEWS",
    "view_rotation",
    "render_mesh",
    "render_grid",
    "colormap",
    "COLORMAPS",
    "part_colors",
    "PART_PALETTE",
    "add_colorbar",
    "draw_text",
    "text_size",
    "encode_png",
    "save_png",
]

VIEWS = ("front", "side", "three_quarter")

_DEFAULT_COLOR = (0.80, 0.74, 0.68)
_MARGIN = 0.06


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def view_rotation(view) -> np.ndarray:
    """The (3, 3) rotation of a named view, or a given rotation checked.

    Args:
        view: ``"front"``, ``"side"``, ``"three_quarter"`` or a (3, 3) rotation matrix.

    Returns:
        (3, 3) float64 rotation ``R``; view coordinates are ``verts @ R.T``.

    Raises:
        ValueError: unknown view name, or a matrix that is not a rotation.
    """
    if isinstance(view, str):
        if view == "front":
            return np.eye(3)
        if view == "side":
            return _rot_y(-90.0)
        if view == "three_quarter":
            return _rot_y(-45.0)
        raise ValueError(f"unknown view {view!r}: expected one of {VIEWS} or a (3, 3) rotation")
    R = np.asarray(view, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(
            f"expected view as a name or a finite (3, 3) rotation, got shape {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("view matrix is not a rotation (R @ R.T != I or det(R) < 0)")
    return R


# ----------------------------------------------------------------------------- colour maps

#: Anchor colours of the colour maps (position in [0, 1], RGB in [0, 1]), written for this package.
COLORMAPS: dict[str, np.ndarray] = {
    # A few anchors along viridis (dark purple - blue - teal - green - yellow).
    "viridis": np.array([
        [0.000, 0.267, 0.005, 0.329],
        [0.125, 0.282, 0.156, 0.471],
        [0.250, 0.231, 0.322, 0.545],
        [0.375, 0.173, 0.443, 0.557],
        [0.500, 0.129, 0.567, 0.551],
        [0.625, 0.153, 0.680, 0.506],
        [0.750, 0.369, 0.788, 0.384],
        [0.875, 0.678, 0.863, 0.188],
        [1.000, 0.993, 0.906, 0.144],
    ]),
    # The classic jet ramp: dark blue - blue - cyan - yellow - red - dark red.
    "jet": np.array([
        [0.000, 0.0, 0.0, 0.5],
        [0.125, 0.0, 0.0, 1.0],
        [0.375, 0.0, 1.0, 1.0],
        [0.625, 1.0, 1.0, 0.0],
        [0.875, 1.0, 0.0, 0.0],
        [1.000, 0.5, 0.0, 0.0],
    ]),
    # A diverging blue - light grey - red map.
    "coolwarm": np.array([
        [0.00, 0.230, 0.299, 0.754],
        [0.25, 0.552, 0.690, 0.996],
        [0.50, 0.865, 0.865, 0.865],
        [0.75, 0.958, 0.604, 0.482],
        [1.00, 0.706, 0.016, 0.150],
    ]),
}


def colormap(values, name: str = "viridis", vmin: float | None = None,
             vmax: float | None = None) -> np.ndarray:
    """Map scalars to RGB by piecewise-linear interpolation between the anchors of a colour map.

    Args:
        values: (N,) finite float scalars.
        name: ``"viridis"``, ``"jet"`` or ``"coolwarm"``.
        vmin, vmax: the values mapped to the two ends (default: min and max of ``values``);
            values outside are clamped. When ``vmax == vmin`` every value maps to the middle.

    Returns:
        (N, 3) float64 RGB in [0, 1].

    Raises:
        ValueError: unknown map name, non-finite values or bounds, or ``vmax < vmin``.
    """
    if name not in COLORMAPS:
        raise ValueError(f"unknown colour map {name!r}: expected one of {sorted(COLORMAPS)}")
    vals = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(vals)):
        raise ValueError("colormap values contain NaN or inf")
    lo = float(vals.min()) if vmin is None and vals.size else (0.0 if vmin is None else float(vmin))
    hi = float(vals.max()) if vmax is None and vals.size else (1.0 if vmax is None else float(vmax))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"colormap bounds must be finite, got vmin={lo}, vmax={hi}")
    if hi < lo:
        raise ValueError(f"colormap needs vmin <= vmax, got vmin={lo}, vmax={hi}")
    t = np.full(vals.shape, 0.5) if hi == lo else np.clip((vals - lo) / (hi - lo), 0.0, 1.0)
    lut = COLORMAPS[name]
    return np.stack([np.interp(t, lut[:, 0], lut[:, c]) for c in (1, 2, 3)], axis=-1)


#: Colours of the facial parts: rest (light grey), nose (green), eyes (orange), mouth (blue),
#: then further colours for extra regions.
PART_PALETTE = np.array([
    [0.82, 0.82, 0.80],
    [0.36, 0.72, 0.36],
    [0.96, 0.62, 0.22],
    [0.30, 0.52, 0.88],
    [0.80, 0.35, 0.70],
    [0.85, 0.80, 0.30],
    [0.40, 0.75, 0.80],
    [0.60, 0.45, 0.30],
])


def part_colors(regions) -> np.ndarray:
    """Per-vertex RGB for integer region labels, from the fixed :data:`PART_PALETTE`.

    Args:
        regions: (V,) non-negative integer labels (labels beyond the palette wrap around).

    Returns:
        (V, 3) float64 RGB in [0, 1].

    Raises:
        TypeError: labels are not integers.
        ValueError: not one-dimensional, or a negative label.
    """
    reg = np.asarray(regions)
    if reg.ndim != 1:
        raise ValueError(f"expected regions of shape (V,), got {reg.shape}")
    if reg.size and not np.issubdtype(reg.dtype, np.integer):
        raise TypeError(f"expected integer region labels, got dtype {reg.dtype}")
    if reg.size and reg.min() < 0:
        raise ValueError(f"region labels must be >= 0, got {int(reg.min())}")
    return PART_PALETTE[reg.astype(np.int64) % len(PART_PALETTE)]


# ----------------------------------------------------------------------------- validation


def _check_mesh(verts, faces, where: str = "render_mesh") -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(verts)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{where}: expected vertices of shape (V, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.issubdtype(v.dtype, np.complexfloating):
        raise TypeError(f"{where}: expected real vertices, got dtype {v.dtype}")
    v = v.astype(np.float64, copy=False)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise ValueError(f"{where}: vertices contain NaN or inf (vertex {bad})")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{where}: expected faces of shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise TypeError(f"{where}: expected integer faces, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        bad = int(np.flatnonzero(((f < 0) | (f >= len(v))).any(axis=1))[0])
        raise ValueError(f"{where}: face {bad} has vertex index out of range for {len(v)} "
                         f"vertices: {f[bad].tolist()}")
    return v, f


def _check_size(size, name: str = "size") -> tuple[int, int]:
    try:
        h, w = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"expected {name} as (H, W) integers, got {size!r}") from None
    if h < 1 or w < 1 or h > 8192 or w > 8192:
        raise ValueError(f"expected {name} (H, W) between 1 and 8192, got {(h, w)}")
    return h, w


def _check_color3(color, name: str) -> np.ndarray:
    c = np.asarray(color, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise ValueError(f"expected {name} as 3 finite numbers, got {color!r}")
    return c


# ----------------------------------------------------------------------------- rasteriser


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(norm > 0, norm, 1.0)


def _rasterize(sx: np.ndarray, sy: np.ndarray, z: np.ndarray, f: np.ndarray, h: int, w: int):
    """Visible fragment per covered pixel.

    Args:
        sx, sy: (V,) pixel coordinates (x right, y down; pixel (i, j) has its centre at
            (j + 0.5, i + 0.5)).
        z: (V,) depth, larger is nearer.
        f: (F, 3) triangles.

    Returns:
        pix (P,) flat pixel indices, tri (P,) triangle indices, bary (P, 3) barycentric weights.
    """
    x0, x1, x2 = sx[f[:, 0]], sx[f[:, 1]], sx[f[:, 2]]
    y0, y1, y2 = sy[f[:, 0]], sy[f[:, 1]], sy[f[:, 2]]
    den = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
    cmin = np.ceil(np.minimum(np.minimum(x0, x1), x2) - 0.5)
    cmax = np.floor(np.maximum(np.maximum(x0, x1), x2) - 0.5)
    rmin = np.ceil(np.minimum(np.minimum(y0, y1), y2) - 0.5)
    rmax = np.floor(np.maximum(np.maximum(y0, y1), y2) - 0.5)
    cmin = np.maximum(cmin, 0)
    rmin = np.maximum(rmin, 0)
    cmax = np.minimum(cmax, w - 1)
    rmax = np.minimum(rmax, h - 1)
    ok = (np.abs(den) > 1e-12) & (cmax >= cmin) & (rmax >= rmin)
    empty = np.zeros(0, dtype=np.int64)
    if not ok.any():
        return empty, empty, np.zeros((0, 3))
    ext = np.where(ok, np.maximum(cmax - cmin, rmax - rmin) + 1, 1).astype(np.int64)
    pix_all, tri_all, bary_all, depth_all = [], [], [], []
    # Group triangles by bounding-box size class (powers of two), one vectorised pass per class.
    size_class = np.where(ok, np.ceil(np.log2(ext)).astype(np.int64), -1)
    for cls in np.unique(size_class[size_class >= 0]):
        side = int(2 ** cls)
        idx = np.flatnonzero(size_class == cls)
        # Bound the working set: chunks of at most ~2M candidate pixels.
        step = max(1, 2_000_000 // (side * side))
        oj, oi = np.meshgrid(np.arange(side), np.arange(side))
        oj = oj.reshape(-1)
        oi = oi.reshape(-1)
        for s0 in range(0, len(idx), step):
            t = idx[s0:s0 + step]
            cols = cmin[t, None] + oj[None, :]  # (T, side*side)
            rows = rmin[t, None] + oi[None, :]
            inside_box = (cols <= cmax[t, None]) & (rows <= rmax[t, None])
            px = cols + 0.5
            py = rows + 0.5
            d = den[t, None]
            b0 = ((y1[t, None] - y2[t, None]) * (px - x2[t, None])
                  + (x2[t, None] - x1[t, None]) * (py - y2[t, None])) / d
            b1 = ((y2[t, None] - y0[t, None]) * (px - x2[t, None])
                  + (x0[t, None] - x2[t, None]) * (py - y2[t, None])) / d
            b2 = 1.0 - b0 - b1
            eps = -1e-9
            m = inside_box & (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
            if not m.any():
                continue
            ti, ci = np.nonzero(m)
            tt = t[ti]
            bb = np.stack([b0[ti, ci], b1[ti, ci], b2[ti, ci]], axis=1)
            pix_all.append((rows[ti, ci] * w + cols[ti, ci]).astype(np.int64))
            tri_all.append(tt)
            bary_all.append(bb)
            depth_all.append((bb * z[f[tt]]).sum(axis=1))
    if not pix_all:
        return empty, empty, np.zeros((0, 3))
    pix = np.concatenate(pix_all)
    tri = np.concatenate(tri_all)
    bary = np.concatenate(bary_all)
    depth = np.concatenate(depth_all)
    # z-buffer: per pixel keep the nearest fragment (largest z); ties go to the lower triangle id.
    order = np.lexsort((tri, -depth, pix))
    pix_s = pix[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    keep = order[first]
    return pix[keep], tri[keep], bary[keep]


def _fit(points_view: np.ndarray, h: int, w: int):
    lo = points_view[:, :2].min(axis=0)
    hi = points_view[:, :2].max(axis=0)
    center = (lo + hi) / 2.0
    extent = np.maximum(hi - lo, 1e-9)
    scale = min(w * (1 - 2 * _MARGIN) / extent[0], h * (1 - 2 * _MARGIN) / extent[1])
    return center, scale


def render_mesh(verts, faces, *, view="front", colors=None, cmap: str = "viridis",
                vmin: float | None = None, vmax: float | None = None,
                size: Sequence[int] = (256, 256), light=(-0.45, 0.55, 1.0),
                background=(255, 255, 255), base_color=_DEFAULT_COLOR, back_shade: float = 0.6,
                fit_to=None, supersample: int = 1) -> np.ndarray:
    """Render a triangle mesh with Blinn-Phong shading, orthographic projection and a z-buffer.

    Args:
        verts: (V, 3) float vertices (mm).
        faces: (F, 3) int triangles (counter-clockwise seen from the front side).
        view: ``"front"``, ``"side"``, ``"three_quarter"`` or a (3, 3) rotation (see module doc).
        colors: None (``base_color`` everywhere), (V,) scalars mapped through ``cmap`` with
            ``vmin``/``vmax`` after interpolation, or (V, 3) RGB in [0, 1].
        cmap: colour map name for scalar colours (:func:`colormap`).
        vmin, vmax: scalar range (default: min and max of ``colors``).
        size: (H, W) of the image in pixels.
        light: direction towards the light in view coordinates (normalised here).
        background: RGB 0-255 of uncovered pixels.
        base_color: RGB in [0, 1] used when ``colors`` is None.
        back_shade: factor applied to the colour where the back of a triangle is seen.
        fit_to: optional (P, 3) world points whose bounds fix the projection (to frame several
            meshes alike); default the mesh's own vertices.
        supersample: render at this factor and box-filter down (anti-aliasing), 1 to 4.

    Returns:
        (H, W, 3) uint8 image.

    Raises:
        ValueError: non-finite vertices, faces out of range, bad shapes, unknown view or map.
        TypeError: non-numeric vertices or non-integer faces.
    """
    v, f = _check_mesh(verts, faces)
    h, w = _check_size(size)
    R = view_rotation(view)
    ss = int(supersample)
    if ss < 1 or ss > 4:
        raise ValueError(f"supersample must be 1 to 4, got {supersample}")
    bg = _check_color3(background, "background")
    if np.any(bg < 0) or np.any(bg > 255):
        raise ValueError(f"background must be RGB in 0..255, got {background!r}")
    base = _check_color3(base_color, "base_color")
    lvec = _check_color3(light, "light")
    if np.linalg.norm(lvec) == 0:
        raise ValueError("light direction must be non-zero")
    lvec = lvec / np.linalg.norm(lvec)

    scalar = None
    rgb = None
    if colors is not None:
        c = np.asarray(colors, dtype=np.float64)
        if c.shape == (len(v),):
            if not np.all(np.isfinite(c)):
                raise ValueError("render_mesh: scalar colors contain NaN or inf")
            if cmap not in COLORMAPS:
                raise ValueError(
                    f"unknown colour map {cmap!r}: expected one of {sorted(COLORMAPS)}")
            lo = float(c.min()) if vmin is None else float(vmin)
            hi = float(c.max()) if vmax is None else float(vmax)
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
                raise ValueError(f"render_mesh: bad scalar range vmin={lo}, vmax={hi}")
            scalar = c
        elif c.shape == (len(v), 3):
            if not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 1:
                raise ValueError("render_mesh: RGB colors must be finite and in [0, 1]")
            rgb = c
        else:
            raise ValueError(f"render_mesh: expected colors of shape ({len(v)},) or ({len(v)}, 3), "
                             f"got {c.shape}")

    H, W = h * ss, w * ss
    pv = v @ R.T
    if fit_to is not None:
        fp = np.asarray(fit_to, dtype=np.float64).reshape(-1, 3)
        if not len(fp) or not np.all(np.isfinite(fp)):
            raise ValueError("render_mesh: fit_to must be finite (P, 3) points, P >= 1")
        fit_pts = fp @ R.T
    else:
        fit_pts = pv
    image = np.empty((H, W, 3))
    image[:] = bg / 255.0
    if len(f) and len(v):
        center, scale = _fit(fit_pts, H, W)
        sx = (pv[:, 0] - center[0]) * scale + W / 2.0
        sy = H / 2.0 - (pv[:, 1] - center[1]) * scale
        # Screen y points down, which mirrors the orientation: a front-facing (CCW) triangle has
        # a negative `den` in _rasterize; only the sign of the geometric normal matters below.
        pix, tri, bary = _rasterize(sx, sy, pv[:, 2], f, H, W)
        if len(pix):
            vn = _vertex_normals(pv, f)
            tf = f[tri]  # (P, 3)
            n = np.einsum("pk,pkc->pc", bary, vn[tf])
            e1, e2 = pv[f[:, 1]] - pv[f[:, 0]], pv[f[:, 2]] - pv[f[:, 0]]
            face_z = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]     # z of each face normal
            back = face_z[tri] < 0
            n[back] *= -1.0
            nn = np.linalg.norm(n, axis=1, keepdims=True)
            n = n / np.where(nn > 0, nn, 1.0)
            half = lvec + np.array([0.0, 0.0, 1.0])
            half = half / np.linalg.norm(half) if np.linalg.norm(half) > 1e-12 else -lvec
            diff = np.clip(n @ lvec, 0.0, None)
            spec = np.clip(n @ half, 0.0, None) ** 24
            if scalar is not None:
                s = np.einsum("pk,pk->p", bary, scalar[tf])
                col = colormap(s, cmap, lo, hi)
            elif rgb is not None:
                col = np.einsum("pk,pkc->pc", bary, rgb[tf])
            else:
                col = np.broadcast_to(base, (len(pix), 3))
            shade = (0.28 + 0.72 * diff)[:, None] * col + 0.12 * spec[:, None]
            shade[back] *= back_shade
            image.reshape(-1, 3)[pix] = shade
    if ss > 1:
        image = image.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    return np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)


def render_grid(meshes, faces, *, views=("front", "side"), colors=None, titles=None,
                cell: Sequence[int] = (256, 256), ncols: int | None = None,
                cmap: str = "viridis", vmin: float | None = None, vmax: float | None = None,
                same_scale: bool = True, background=(255, 255, 255),
                supersample: int = 1) -> np.ndarray:
    """Render several meshes of one topology, each under several views, into one image.

    Each mesh gets a block of ``len(views)`` cells side by side (its title above); blocks are laid
    out left to right, ``ncols`` blocks per row.

    Args:
        meshes: sequence of (V, 3) vertex arrays, or a (N, V, 3) array.
        faces: (F, 3) shared triangles.
        views: view names or rotations, one cell each per mesh.
        colors: None, one numpy array for all meshes ((V,) scalars or (V, 3) RGB), or a list
            with one spec (or None) per mesh.
        titles: optional list of strings, one per mesh (shortened with ".." where longer than
            the block is wide).
        cell: (H, W) of one cell in pixels.
        ncols: blocks per row (default: all in one row up to 6, else ceil(sqrt(N))).
        cmap, vmin, vmax: scalar colour mapping; with scalars and no bounds, the range is taken
            over all meshes so the cells compare.
        same_scale: frame every mesh of a view alike (fitted to the union of their bounds).
        background: RGB 0-255.
        supersample: anti-aliasing factor passed to :func:`render_mesh`.

    Returns:
        (rows * (title + H), blocks * len(views) * W, 3) uint8 image.

    Raises:
        ValueError: no meshes, mismatched shapes or list lengths, bad colours.
    """
    if isinstance(meshes, np.ndarray) and meshes.ndim == 3:
        meshes = list(meshes)
    meshes = list(meshes)
    if not meshes:
        raise ValueError("render_grid: expected at least one mesh")
    first = np.asarray(meshes[0])
    for k, m in enumerate(meshes):
        if np.shape(m) != first.shape:
            raise ValueError(
                f"render_grid: mesh {k} has shape {np.shape(m)}, expected {first.shape}")
    views = list(views)
    if not views:
        raise ValueError("render_grid: expected at least one view")
    n = len(meshes)
    if colors is None or isinstance(colors, np.ndarray):
        color_list = [colors] * n
    else:
        color_list = list(colors)
        if len(color_list) != n:
            raise ValueError(f"render_grid: got {len(color_list)} colour specs for {n} meshes")
    if titles is not None:
        titles = [str(t) for t in titles]
        if len(titles) != n:
            raise ValueError(f"render_grid: got {len(titles)} titles for {n} meshes")
    ch, cw = _check_size(cell, "cell")
    if ncols is None:
        ncols = n if n <= 6 else int(math.ceil(math.sqrt(n)))
    ncols = max(1, min(int(ncols), n))
    nrows = int(math.ceil(n / ncols))
    scale = 1 if ch < 384 else (2 if ch < 640 else 3)
    title_h = (7 * scale + 6) if titles is not None else 0
    lo, hi = vmin, vmax
    scalars = [np.asarray(c, dtype=np.float64) for c in color_list
               if c is not None and np.ndim(c) == 1]
    if scalars:
        if lo is None:
            lo = float(min(s.min() for s in scalars))
        if hi is None:
            hi = float(max(s.max() for s in scalars))
    fit = None
    if same_scale:
        stack = np.stack([np.asarray(m, dtype=np.float64) for m in meshes])
        if not np.all(np.isfinite(stack)):
            raise ValueError("render_grid: mesh vertices contain NaN or inf")
        # The corners of every mesh's bounding box: rotated, their bounds frame all the meshes.
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        fit = np.where(corners[None] == 0, stack.min(axis=1)[:, None], stack.max(axis=1)[:, None])
        fit = fit.reshape(-1, 3)
    bg = np.asarray(background, dtype=np.uint8)
    out = np.empty((nrows * (title_h + ch), ncols * len(views) * cw, 3), dtype=np.uint8)
    out[:] = bg
    for k, (m, c) in enumerate(zip(meshes, color_list)):
        r, q = divmod(k, ncols)
        y0 = r * (title_h + ch)
        x0 = q * len(views) * cw
        if titles is not None:
            title = titles[k]
            fit_chars = max(1, (len(views) * cw + 1) // (6 * scale))
            if len(title) > fit_chars:        # shorten what does not fit above its block
                title = title[:max(1, fit_chars - 2)] + ".."
            tw, _ = text_size(title, scale)
            tx = x0 + max(0, (len(views) * cw - tw) // 2)
            draw_text(out, title, (tx, y0 + 3), color=(20, 20, 20), scale=scale)
        for j, vw in enumerate(views):
            img = render_mesh(m, faces, view=vw, colors=c, cmap=cmap, vmin=lo, vmax=hi,
                              size=(ch, cw), background=background, fit_to=fit,
                              supersample=supersample)
            out[y0 + title_h:y0 + title_h + ch, x0 + j * cw:x0 + (j + 1) * cw] = img
    return out


# ----------------------------------------------------------------------------- text

# A 5x7 bitmap font drawn for this package: each glyph is 7 rows of 5 columns ('#' = ink).
_GLYPHS_SRC = {
    " ": ".....|.....|.....|.....|.....|.....|.....",
    "0": ".###.|#...#|#..##|#.#.#|##..#|#...#|.###.",
    "1": "..#..|.##..|..#..|..#..|..#..|..#..|.###.",
    "2": ".###.|#...#|....#|...#.|..#..|.#...|#####",
    "3": "####.|....#|....#|.###.|....#|....#|####.",
    "4": "...#.|..##.|.#.#.|#..#.|#####|...#.|...#.",
    "5": "#####|#....|####.|....#|....#|#...#|.###.",
    "6": "..##.|.#...|#....|####.|#...#|#...#|.###.",
    "7": "#####|....#|...#.|..#..|.#...|.#...|.#...",
    "8": ".###.|#...#|#...#|.###.|#...#|#...#|.###.",
    "9": ".###.|#...#|#...#|.####|....#|...#.|.##..",
    "A": ".###.|#...#|#...#|#####|#...#|#...#|#...#",
    "B": "####.|#...#|#...#|####.|#...#|#...#|####.",
    "C": ".###.|#...#|#....|#....|#....|#...#|.###.",
    "D": "####.|#...#|#...#|#...#|#...#|#...#|####.",
    "E": "#####|#....|#....|####.|#....|#....|#####",
    "F": "#####|#....|#....|####.|#....|#....|#....",
    "G": ".###.|#...#|#....|#.###|#...#|#...#|.####",
    "H": "#...#|#...#|#...#|#####|#...#|#...#|#...#",
    "I": ".###.|..#..|..#..|..#..|..#..|..#..|.###.",
    "J": "..###|...#.|...#.|...#.|...#.|#..#.|.##..",
    "K": "#...#|#..#.|#.#..|##...|#.#..|#..#.|#...#",
    "L": "#....|#....|#....|#....|#....|#....|#####",
    "M": "#...#|##.##|#.#.#|#.#.#|#...#|#...#|#...#",
    "N": "#...#|#...#|##..#|#.#.#|#..##|#...#|#...#",
    "O": ".###.|#...#|#...#|#...#|#...#|#...#|.###.",
    "P": "####.|#...#|#...#|####.|#....|#....|#....",
    "Q": ".###.|#...#|#...#|#...#|#.#.#|#..#.|.##.#",
    "R": "####.|#...#|#...#|####.|#.#..|#..#.|#...#",
    "S": ".####|#....|#....|.###.|....#|....#|####.",
    "T": "#####|..#..|..#..|..#..|..#..|..#..|..#..",
    "U": "#...#|#...#|#...#|#...#|#...#|#...#|.###.",
    "V": "#...#|#...#|#...#|#...#|#...#|.#.#.|..#..",
    "W": "#...#|#...#|#...#|#.#.#|#.#.#|#.#.#|.#.#.",
    "X": "#...#|#...#|.#.#.|..#..|.#.#.|#...#|#...#",
    "Y": "#...#|#...#|.#.#.|..#..|..#..|..#..|..#..",
    "Z": "#####|....#|...#.|..#..|.#...|#....|#####",
    "a": ".....|.....|.###.|....#|.####|#...#|.####",
    "b": "#....|#....|#.##.|##..#|#...#|#...#|####.",
    "c": ".....|.....|.###.|#....|#....|#...#|.###.",
    "d": "....#|....#|.##.#|#..##|#...#|#...#|.####",
    "e": ".....|.....|.###.|#...#|#####|#....|.###.",
    "f": "..##.|.#..#|.#...|###..|.#...|.#...|.#...",
    "g": ".....|.####|#...#|#...#|.####|....#|.###.",
    "h": "#....|#....|#.##.|##..#|#...#|#...#|#...#",
    "i": "..#..|.....|.##..|..#..|..#..|..#..|.###.",
    "j": "...#.|.....|..##.|...#.|...#.|#..#.|.##..",
    "k": "#....|#....|#..#.|#.#..|##...|#.#..|#..#.",
    "l": ".##..|..#..|..#..|..#..|..#..|..#..|.###.",
    "m": ".....|.....|##.#.|#.#.#|#.#.#|#...#|#...#",
    "n": ".....|.....|#.##.|##..#|#...#|#...#|#...#",
    "o": ".....|.....|.###.|#...#|#...#|#...#|.###.",
    "p": ".....|.....|####.|#...#|####.|#....|#....",
    "q": ".....|.....|.##.#|#..##|.####|....#|....#",
    "r": ".....|.....|#.##.|##..#|#....|#....|#....",
    "s": ".....|.....|.###.|#....|.###.|....#|####.",
    "t": ".#...|.#...|###..|.#...|.#...|.#..#|..##.",
    "u": ".....|.....|#...#|#...#|#...#|#..##|.##.#",
    "v": ".....|.....|#...#|#...#|#...#|.#.#.|..#..",
    "w": ".....|.....|#...#|#...#|#.#.#|#.#.#|.#.#.",
    "x": ".....|.....|#...#|.#.#.|..#..|.#.#.|#...#",
    "y": ".....|.....|#...#|#...#|.####|....#|.###.",
    "z": ".....|.....|#####|...#.|..#..|.#...|#####",
    ".": ".....|.....|.....|.....|.....|.##..|.##..",
    ",": ".....|.....|.....|.....|.##..|..#..|.#...",
    "-": ".....|.....|.....|#####|.....|.....|.....",
    "+": ".....|..#..|..#..|#####|..#..|..#..|.....",
    "_": ".....|.....|.....|.....|.....|.....|#####",
    ":": ".....|.##..|.##..|.....|.##..|.##..|.....",
    ";": ".....|.##..|.##..|.....|.##..|..#..|.#...",
    "(": "...#.|..#..|.#...|.#...|.#...|..#..|...#.",
    ")": ".#...|..#..|...#.|...#.|...#.|..#..|.#...",
    "[": ".###.|.#...|.#...|.#...|.#...|.#...|.###.",
    "]": ".###.|...#.|...#.|...#.|...#.|...#.|.###.",
    "/": ".....|....#|...#.|..#..|.#...|#....|.....",
    "%": "##...|##..#|...#.|..#..|.#...|#..##|...##",
    "=": ".....|.....|#####|.....|#####|.....|.....",
    "!": "..#..|..#..|..#..|..#..|..#..|.....|..#..",
    "?": ".###.|#...#|....#|...#.|..#..|.....|..#..",
    "'": "..#..|..#..|.#...|.....|.....|.....|.....",
    '"': ".#.#.|.#.#.|.#.#.|.....|.....|.....|.....",
    "#": ".#.#.|.#.#.|#####|.#.#.|#####|.#.#.|.#.#.",
    "<": "...#.|..#..|.#...|#....|.#...|..#..|...#.",
    ">": ".#...|..#..|...#.|....#|...#.|..#..|.#...",
    "*": ".....|..#..|#.#.#|.###.|#.#.#|..#..|.....",
    "&": ".##..|#..#.|#.#..|.#...|#.#.#|#..#.|.##.#",
    "|": "..#..|..#..|..#..|..#..|..#..|..#..|..#..",
    "~": ".....|.....|.#...|#.#.#|...#.|.....|.....",
    "@": ".###.|#...#|#.###|#.#.#|#.###|#....|.###.",
    "$": "..#..|.####|#.#..|.###.|..#.#|####.|..#..",
    "^": "..#..|.#.#.|#...#|.....|.....|.....|.....",
}
_GLYPHS = {ch: np.array([[c == "#" for c in row] for row in src.split("|")], dtype=bool)
           for ch, src in _GLYPHS_SRC.items()}
_UNKNOWN = np.array([[c == "#" for c in row] for row in
                     "#####|#...#|#...#|#...#|#...#|#...#|#####".split("|")], dtype=bool)


def text_size(text: str, scale: int = 1) -> tuple[int, int]:
    """(width, height) in pixels of ``text`` drawn by :func:`draw_text` (one line)."""
    return (max(0, 6 * len(text) - 1) * scale, 7 * scale)


def draw_text(image: np.ndarray, text: str, xy: tuple[int, int], *, color=(0, 0, 0),
              scale: int = 1) -> np.ndarray:
    """Draw one line of text in place with the built-in 5x7 font (clipped to the image).

    Args:
        image: (H, W, 3) uint8 image, modified in place.
        text: the string; characters without a glyph are drawn as a box.
        xy: (x, y) of the top-left corner in pixels.
        color: RGB 0-255.
        scale: integer pixel size of a font dot.

    Returns:
        ``image``.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"draw_text: expected an (H, W, 3) uint8 image, got {image.shape} "
                         f"{image.dtype}")
    scale = max(1, int(scale))
    x, y = int(xy[0]), int(xy[1])
    col = np.asarray(color, dtype=np.uint8)
    h, w = image.shape[:2]
    for k, ch in enumerate(text):
        g = _GLYPHS.get(ch, _UNKNOWN)
        if scale > 1:
            g = np.kron(g, np.ones((scale, scale), dtype=bool))
        gx = x + k * 6 * scale
        gy = y
        x_lo, y_lo = max(gx, 0), max(gy, 0)
        x_hi, y_hi = min(gx + g.shape[1], w), min(gy + g.shape[0], h)
        if x_lo >= x_hi or y_lo >= y_hi:
            continue
        sub = g[y_lo - gy:y_hi - gy, x_lo - gx:x_hi - gx]
        image[y_lo:y_hi, x_lo:x_hi][sub] = col
    return image


def _fmt(value: float) -> str:
    a = abs(value)
    if a != 0 and (a >= 1e4 or a < 1e-2):
        return f"{value:.2e}"
    return f"{value:.3g}"


def add_colorbar(image, vmin: float, vmax: float, cmap: str = "viridis",
                 label: str | None = None) -> np.ndarray:
    """Append a vertical colour bar with min / max tick labels (and a label) to the image's right.

    Args:
        image: (H, W, 3) uint8 image.
        vmin, vmax: values at the bottom and top of the bar.
        cmap: colour map name.
        label: optional text written above the bar (e.g. "error (mm)").

    Returns:
        (H, W + extra, 3) uint8 image; the input is not modified.

    Raises:
        ValueError: bad image, non-finite bounds or ``vmax < vmin``, unknown map.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(
            f"add_colorbar: expected an (H, W, 3) uint8 image, got {img.shape} {img.dtype}")
    lo, hi = float(vmin), float(vmax)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
        raise ValueError(f"add_colorbar: bad range vmin={vmin}, vmax={vmax}")
    h = img.shape[0]
    scale = 2 if h >= 400 else 1
    labels = [_fmt(hi), _fmt(lo)]
    text_w = max(text_size(t, scale)[0] for t in labels)
    label_w = text_size(label, scale)[0] if label else 0
    bar_w = 12 * scale
    pad = 6 * scale
    extra = max(pad + bar_w + pad + text_w + pad, label_w + 2 * pad)
    out = np.empty((h, img.shape[1] + extra, 3), dtype=np.uint8)
    out[:, :img.shape[1]] = img
    out[:, img.shape[1]:] = 255
    top = (7 * scale + 8) if label else 4 * scale
    bottom = h - 4 * scale
    bar_h = max(2, bottom - top)
    t = np.linspace(1.0, 0.0, bar_h)
    ramp = colormap(t, cmap, 0.0, 1.0)
    x0 = img.shape[1] + pad
    out[top:top + bar_h, x0:x0 + bar_w] = np.round(ramp * 255).astype(np.uint8)[:, None, :]
    out[top:top + bar_h, [x0 - 1, x0 + bar_w]] = 60
    out[[top - 1, top + bar_h], x0 - 1:x0 + bar_w + 1] = 60
    tx = x0 + bar_w + pad
    draw_text(out, labels[0], (tx, top), color=(20, 20, 20), scale=scale)
    draw_text(out, labels[1], (tx, top + bar_h - 7 * scale), color=(20, 20, 20), scale=scale)
    if label:
        draw_text(out, label, (img.shape[1] + pad, 3), color=(20, 20, 20), scale=scale)
    return out


# ----------------------------------------------------------------------------- PNG


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def encode_png(image) -> bytes:
    """Encode an 8-bit image as PNG bytes (deterministic: the same pixels give the same bytes).

    Args:
        image: (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA uint8.

    Returns:
        The PNG file content (every row "Up"-filtered, zlib level 6).

    Raises:
        ValueError: wrong shape, dtype or an empty image.
    """
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"encode_png: expected a uint8 image, got dtype {img.dtype}")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(
            f"encode_png: expected (H, W), (H, W, 3) or (H, W, 4), got {np.shape(image)}")
    h, w, c = img.shape
    color_type = {1: 0, 3: 2, 4: 6}[c]
    rows = img.reshape(h, w * c).astype(np.int16)
    up = rows.copy()
    up[1:] -= rows[:-1]
    filtered = np.empty((h, w * c + 1), dtype=np.uint8)
    filtered[:, 0] = 2  # filter type Up for every row (row 0: Up against zeros == None)
    filtered[:, 1:] = (up % 256).astype(np.uint8)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr)
            + _chunk(b"IDAT", zlib.compress(filtered.tobytes(), 6)) + _chunk(b"IEND", b""))


def save_png(path: str | os.PathLike, image) -> None:
    """Write an 8-bit image as a PNG file, atomically (see :func:`encode_png`).

    Raises:
        ValueError: see :func:`encode_png`.
        OSError: the file cannot be written.
    """
    data = encode_png(image)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
