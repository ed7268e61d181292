"""Tests of the numpy software renderer (facefactor.viz.render)."""

from __future__ import annotations

import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from facefactor.viz import (
    COLORMAPS,
    PART_PALETTE,
    add_colorbar,
    colormap,
    draw_text,
    encode_png,
    part_colors,
    render_grid,
    render_mesh,
    save_png,
    text_size,
    view_rotation,
)

WHITE = np.array([255, 255, 255])
HEAD_ON = (0.0, 0.0, 1.0)     # light along the view axis: a camera-facing triangle gets 1.0


def _square(z=0.0, half=1.0, center=(0.0, 0.0)):
    cx, cy = center
    v = np.array([[cx - half, cy - half, z], [cx + half, cy - half, z],
                  [cx + half, cy + half, z], [cx - half, cy + half, z]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f


def _box(lo, hi):
    return np.array([lo, hi], dtype=np.float64)


def _projection(fit, h, w):
    """The documented orthographic fit: bounds centred, 6 % margin, aspect kept."""
    lo, hi = fit[:, :2].min(0), fit[:, :2].max(0)
    scale = min(w * 0.88 / (hi[0] - lo[0]), h * 0.88 / (hi[1] - lo[1]))
    return (lo + hi) / 2, scale


def _naive_coverage(verts, faces, fit, h, w):
    """Slow reference: for every pixel centre and triangle, a point-in-triangle test."""
    center, scale = _projection(fit, h, w)
    sx = (verts[:, 0] - center[0]) * scale + w / 2
    sy = h / 2 - (verts[:, 1] - center[1]) * scale
    depth = np.full((h, w), -np.inf)
    owner = np.full((h, w), -1)
    for i in range(h):
        for j in range(w):
            px, py = j + 0.5, i + 0.5
            for k, (a, b, c) in enumerate(faces):
                x0, y0, x1, y1, x2, y2 = sx[a], sy[a], sx[b], sy[b], sx[c], sy[c]
                den = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
                if abs(den) < 1e-12:
                    continue
                l0 = ((y1 - y2) * (px - x2) + (x2 - x1) * (py - y2)) / den
                l1 = ((y2 - y0) * (px - x2) + (x0 - x2) * (py - y2)) / den
                l2 = 1 - l0 - l1
                if min(l0, l1, l2) >= -1e-9:
                    z = l0 * verts[a, 2] + l1 * verts[b, 2] + l2 * verts[c, 2]
                    if z > depth[i, j]:
                        depth[i, j] = z
                        owner[i, j] = k
    return owner


def _decode_png(data: bytes) -> np.ndarray:
    """Minimal PNG reader for what encode_png writes (8-bit, filter types 0 and 2)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    w, h, depth, color_type = header[:4]
    assert depth == 8
    c = {0: 1, 2: 3, 6: 4}[color_type]
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, w * c + 1)
    out = np.zeros((h, w * c), dtype=np.uint8)
    prev = np.zeros(w * c, dtype=np.uint8)
    for i in range(h):
        ftype, row = raw[i, 0], raw[i, 1:]
        assert ftype in (0, 2)
        out[i] = row if ftype == 0 else (row.astype(np.int16) + prev) % 256
        prev = out[i]
    return out.reshape(h, w, c).squeeze()


# ----------------------------------------------------------------------------- rasteriser


def test_output_shape_and_dtype():
    v, f = _square()
    img = render_mesh(v, f, size=(50, 80))
    assert img.shape == (50, 80, 3) and img.dtype == np.uint8
    assert np.array_equal(render_mesh(v, f, size=(50, 80)), img)          # deterministic


def test_flat_square_fills_the_expected_pixels():
    v, f = _square()
    fit = _box([-2, -2, 0], [2, 2, 0])
    img = render_mesh(v, f, size=(100, 100), fit_to=fit, light=HEAD_ON)
    covered = np.any(img != 255, axis=-1)
    center, scale = _projection(fit, 100, 100)
    jj, ii = np.meshgrid(np.arange(100) + 0.5, np.arange(100) + 0.5)
    x = (jj - 50) / scale + center[0]
    y = (50 - ii) / scale + center[1]
    expected = (np.abs(x) <= 1) & (np.abs(y) <= 1)
    assert np.array_equal(covered, expected)
    assert expected.sum() == 44 * 44
    # Head-on light on a camera-facing square: ambient + diffuse = 1, plus the specular 0.12.
    expected_rgb = np.round(np.clip((np.array([0.80, 0.74, 0.68]) + 0.12), 0, 1) * 255)
    np.testing.assert_array_equal(img[covered], np.broadcast_to(expected_rgb, (covered.sum(), 3)))


def test_coverage_and_depth_match_a_naive_loop():
    rng = np.random.default_rng(0)
    tri = rng.uniform(-1, 1, (12, 3, 3))
    verts = tri.reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    owner = _naive_coverage(verts, faces, verts, 24, 24)
    # One flat colour per triangle (same at its three vertices), head-on light, no shading
    # variation: the pixel colour names the winning triangle.
    palette = rng.uniform(0.05, 0.8, (12, 3))
    colors = np.repeat(palette, 3, axis=0)
    img = render_mesh(verts, faces, colors=colors, size=(24, 24), back_shade=1.0,
                      light=HEAD_ON)
    covered = np.any(img != 255, axis=-1)
    assert np.array_equal(covered, owner >= 0)
    # Identify triangles by the nearest palette colour (the shading only scales colours).
    got = img[covered].astype(float) / 255
    want = palette[owner[covered]]
    cos = np.sum(got * want, 1) / np.linalg.norm(got, axis=1) / np.linalg.norm(want, axis=1)
    assert np.mean(cos > 0.999) > 0.97


def test_z_buffer_keeps_the_nearer_triangle():
    far_v, far_f = _square(z=0.0, half=1.0)
    near_v, near_f = _square(z=1.0, half=0.5)
    red = np.tile([0.8, 0.0, 0.0], (4, 1))
    green = np.tile([0.0, 0.8, 0.0], (4, 1))
    for order in (0, 1):
        parts = [(far_v, far_f, red), (near_v, near_f, green)]
        if order:
            parts = parts[::-1]
        v = np.concatenate([p[0] for p in parts])
        f = np.concatenate([parts[0][1], parts[1][1] + 4])
        c = np.concatenate([p[2] for p in parts])
        img = render_mesh(v, f, colors=c, size=(64, 64), light=HEAD_ON)
        assert img[32, 32, 1] > 150 and img[32, 32, 0] < 60      # centre: the near green one
        assert img[32, 6, 0] > 150 and img[32, 6, 1] < 60        # edge: only the far red one


def test_colours_interpolate_barycentrically():
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2]])
    c = np.eye(3) * 0.8
    img = render_mesh(v, f, colors=c, size=(101, 101), light=HEAD_ON)
    center, scale = _projection(v, 101, 101)
    for i, j in ((60, 50), (80, 30), (80, 70), (40, 50)):
        x = (j + 0.5 - 50.5) / scale + center[0]
        y = (50.5 - (i + 0.5)) / scale + center[1]
        a = np.array([[v[0, 0], v[1, 0], v[2, 0]], [v[0, 1], v[1, 1], v[2, 1]], [1, 1, 1]])
        bary = np.linalg.solve(a, [x, y, 1.0])
        expected = np.clip(bary @ c + 0.12, 0, 1) * 255
        np.testing.assert_allclose(img[i, j], expected, atol=1.0)


def test_scalar_colours_use_the_colour_map():
    v, f = _square()
    img = render_mesh(v, f, colors=np.full(4, 2.0), vmin=0.0, vmax=4.0, cmap="jet",
                      size=(40, 40), light=HEAD_ON)
    expected = np.round(np.clip(colormap([0.5], "jet", 0, 1)[0] + 0.12, 0, 1) * 255)
    np.testing.assert_array_equal(img[20, 20], expected)


def test_back_faces_are_lit_two_sided_and_darkened():
    v, f = _square()
    front = render_mesh(v, f, size=(40, 40), light=HEAD_ON)
    back = render_mesh(v, f[:, ::-1], size=(40, 40), light=HEAD_ON)
    assert np.any(back[20, 20] != 255)                                # not culled
    np.testing.assert_allclose(back[20, 20], front[20, 20] * 0.6, atol=1.0)


def test_views():
    np.testing.assert_array_equal(view_rotation("front"), np.eye(3))
    for name in ("side", "three_quarter"):
        r = view_rotation(name)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    # Side view: the camera on the subject's left (+x), so +z (the nose) points to image left.
    np.testing.assert_allclose(np.array([0, 0, 1.0]) @ view_rotation("side").T, [-1, 0, 0],
                               atol=1e-12)
    np.testing.assert_allclose(np.array([1.0, 0, 0]) @ view_rotation("side").T, [0, 0, 1],
                               atol=1e-12)
    # A small square facing +x (towards the side camera), in front of the face (z = 5).
    v = np.array([[0.0, -0.2, 5.2], [0.0, -0.2, 4.8], [0.0, 0.2, 4.8], [0.0, 0.2, 5.2]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    fit = _box([-5, -5, -5], [5, 5, 5])
    img = render_mesh(v, f, view="side", fit_to=fit, size=(64, 64))
    cols = np.flatnonzero(np.any(img != 255, axis=(0, 2)))
    assert cols.max() < 32
    # A rotation matrix is accepted as a view.
    np.testing.assert_array_equal(render_mesh(v, f, view=view_rotation("side"), fit_to=fit,
                                              size=(64, 64)), img)


def test_supersampling_keeps_shape():
    v, f = _square()
    img = render_mesh(v, f, size=(30, 40), supersample=3)
    assert img.shape == (30, 40, 3) and img.dtype == np.uint8


def test_speed_of_a_6706_vertex_face():
    # A wavy sheet with the narrow ICT face's 6,706 vertices (83 x 81 grid, ~13k triangles).
    n0, n1 = 83, 81
    x, y = np.meshgrid(np.linspace(-70, 70, n0), np.linspace(-80, 80, n1))
    z = 20 * np.cos(x / 40) * np.cos(y / 50)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange(n0 * n1).reshape(n1, n0)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1)
                        .reshape(-1, 3)])
    assert len(v) == 6723
    best = np.inf
    for _ in range(3):
        t0 = time.process_time()
        img = render_mesh(v, f, size=(256, 256), view="three_quarter")
        best = min(best, time.process_time() - t0)
    assert np.any(img != 255)
    assert best < 0.5, f"render took {best:.2f} s of CPU time"


def test_bad_input_raises():
    v, f = _square()
    with pytest.raises(ValueError, match="NaN or inf"):
        render_mesh(np.where(np.arange(12).reshape(4, 3) == 4, np.nan, v), f)
    with pytest.raises(ValueError, match="out of range"):
        render_mesh(v, np.array([[0, 1, 7]]))
    with pytest.raises(ValueError, match="out of range"):
        render_mesh(v, np.array([[0, -1, 2]]))
    with pytest.raises(ValueError, match=r"vertices of shape \(V, 3\)"):
        render_mesh(v[:, :2], f)
    with pytest.raises(ValueError, match=r"faces of shape \(F, 3\)"):
        render_mesh(v, f[:, :2])
    with pytest.raises(TypeError, match="integer faces"):
        render_mesh(v, f.astype(float))
    with pytest.raises(ValueError, match="colors of shape"):
        render_mesh(v, f, colors=np.zeros(3))
    with pytest.raises(ValueError, match="RGB colors"):
        render_mesh(v, f, colors=np.full((4, 3), 2.0))
    with pytest.raises(ValueError, match="unknown view"):
        render_mesh(v, f, view="top")
    with pytest.raises(ValueError, match="not a rotation"):
        render_mesh(v, f, view=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="size"):
        render_mesh(v, f, size=(0, 10))
    with pytest.raises(ValueError, match="unknown colour map"):
        render_mesh(v, f, colors=np.arange(4.0), cmap="rainbow")


# ----------------------------------------------------------------------------- colours


def test_colormap_anchors_interpolation_and_clamping():
    for name, lut in COLORMAPS.items():
        np.testing.assert_allclose(colormap(lut[:, 0], name, 0.0, 1.0), lut[:, 1:], atol=1e-12)
        mid = (lut[0, 0] + lut[1, 0]) / 2
        np.testing.assert_allclose(colormap([mid], name, 0, 1)[0], (lut[0, 1:] + lut[1, 1:]) / 2)
        np.testing.assert_allclose(colormap([-5.0, 7.0], name, 0, 1), lut[[0, -1], 1:])
    out = colormap(np.array([10.0, 20.0, 30.0]), "viridis")         # default bounds: min / max
    np.testing.assert_allclose(out[[0, 2]], COLORMAPS["viridis"][[0, -1], 1:])
    np.testing.assert_allclose(colormap([3.0, 3.0], "coolwarm"), colormap([0.5], "coolwarm", 0, 1)
                               .repeat(2, axis=0))
    assert colormap(np.linspace(0, 1, 7), "jet").shape == (7, 3)
    with pytest.raises(ValueError, match="unknown colour map"):
        colormap([0.0], "hot")
    with pytest.raises(ValueError, match="NaN"):
        colormap([np.nan])
    with pytest.raises(ValueError, match="vmin <= vmax"):
        colormap([0.0], "jet", 1.0, 0.0)


def test_part_colors():
    reg = np.array([0, 1, 2, 3, 3, 9], dtype=np.int16)
    out = part_colors(reg)
    np.testing.assert_array_equal(out[:4], PART_PALETTE[:4])
    np.testing.assert_array_equal(out[5], PART_PALETTE[9 % len(PART_PALETTE)])
    assert len({tuple(c) for c in PART_PALETTE[:4]}) == 4
    with pytest.raises(ValueError, match=">= 0"):
        part_colors(np.array([0, -1]))
    with pytest.raises(TypeError, match="integer"):
        part_colors(np.array([0.5]))


# ----------------------------------------------------------------------------- grids and text


def test_render_grid_layout_and_titles():
    v, f = _square()
    meshes = [v, v * 2, v + [0.5, 0, 0]]
    img = render_grid(meshes, f, views=("front", "side"), titles=["a", "b", "c"], cell=(40, 30),
                      ncols=2)
    title_h = 7 + 6
    assert img.shape == (2 * (title_h + 40), 2 * 2 * 30, 3) and img.dtype == np.uint8
    assert np.any(img[:title_h, :60] != 255)                          # title "a" drawn
    assert np.all(img[title_h + 40:, 60:] == 255)                     # empty fourth block
    # Same scale: the doubled square is drawn twice as large as the first one.
    a = np.any(img[title_h:title_h + 40, :30] != 255, axis=-1).sum()
    b = np.any(img[title_h:title_h + 40, 60:90] != 255, axis=-1).sum()
    assert 3.0 < b / a < 5.0
    # A title longer than its block is shortened and stays above its own block.
    long = render_grid(meshes[:2], f, views=("front",), titles=["x" * 40, ""], cell=(40, 30))
    assert np.any(long[:title_h, :30] != 255) and np.all(long[:title_h, 30:] == 255)
    per_mesh = render_grid(meshes, f, views=("front",), colors=[None, np.arange(4.0), None],
                           cell=(20, 20))
    assert per_mesh.shape == (20, 60, 3)
    with pytest.raises(ValueError, match="titles"):
        render_grid(meshes, f, titles=["a"])
    with pytest.raises(ValueError, match="colour specs"):
        render_grid(meshes, f, colors=[None, None])
    with pytest.raises(ValueError, match="at least one mesh"):
        render_grid([], f)


def test_draw_text_and_size():
    img = np.full((20, 60, 3), 255, dtype=np.uint8)
    draw_text(img, "Ab1", (2, 3), color=(0, 0, 0))
    ink = np.argwhere(np.all(img == 0, axis=-1))
    w, h = text_size("Ab1")
    assert (w, h) == (17, 7)
    assert ink[:, 0].min() >= 3 and ink[:, 0].max() < 3 + h
    assert ink[:, 1].min() >= 2 and ink[:, 1].max() < 2 + w
    big = np.full((30, 80, 3), 255, dtype=np.uint8)
    draw_text(big, "Ab1", (0, 0), scale=2)
    assert np.all(big == 0, axis=-1).sum() == 4 * len(ink)
    draw_text(img, "clipped", (55, 15))                                # partly outside: no error


def test_add_colorbar():
    img = np.full((120, 100, 3), 200, dtype=np.uint8)
    out = add_colorbar(img, 0.0, 2.5, "viridis", label="mm")
    assert out.shape[0] == 120 and out.shape[1] > 100 and out.dtype == np.uint8
    np.testing.assert_array_equal(out[:, :100], img)
    bar = out[:, 100:]
    top = np.round(COLORMAPS["viridis"][-1, 1:] * 255)
    bottom = np.round(COLORMAPS["viridis"][0, 1:] * 255)
    flat = bar.reshape(-1, 3).astype(int)
    assert np.any(np.all(np.abs(flat - top) <= 1, axis=1))
    assert np.any(np.all(np.abs(flat - bottom) <= 1, axis=1))
    assert np.any(np.all(bar < 60, axis=-1))                           # tick labels drawn
    with pytest.raises(ValueError, match="bad range"):
        add_colorbar(img, 1.0, 0.0)


# ----------------------------------------------------------------------------- PNG


@pytest.mark.parametrize("channels", [0, 3, 4])
def test_png_round_trip(channels, tmp_path: Path):
    rng = np.random.default_rng(channels)
    shape = (17, 23) if channels == 0 else (17, 23, channels)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    data = encode_png(img)
    assert data == encode_png(img)                                     # deterministic bytes
    np.testing.assert_array_equal(_decode_png(data), img)
    path = tmp_path / "sub" / "img.png"
    save_png(path, img)
    assert path.read_bytes() == data
    assert sorted(p.name for p in path.parent.iterdir()) == ["img.png"]    # no temporary left


def test_png_rejects_bad_images(tmp_path: Path):
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="expected"):
        encode_png(np.zeros((4, 4, 2), dtype=np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        save_png(tmp_path / "x.png", np.zeros((4, 4)))
    assert not (tmp_path / "x.png").exists()
