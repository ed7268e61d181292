"""Signed distances and SDF samples: exact answers on closed shapes, the zero level set of a face."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.geometry import boundary_edges, closest_points_on_mesh
from facefactor.geometry.sdf import (
    close_holes,
    sample_sdf,
    signed_distance,
    uniform_ball,
)

pytest.importorskip("igl")
trimesh = pytest.importorskip("trimesh")


def _box_sdf(p, half):
    """The analytic signed distance of the axis-aligned box [-half, half]^3."""
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def _grid_patch(n=12):
    """An open bump (a height field over a square, normals +z), (n*n, 3) and faces."""
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    z = 8.0 * np.exp(-2 * (u ** 2 + v ** 2))
    verts = np.stack([10 * u.ravel(), 10 * v.ravel(), z.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return verts, faces.astype(np.int64)


@pytest.mark.parametrize("sign", ["winding", "pseudonormal"])
def test_box_signed_distance_is_exact(sign):
    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    rng = np.random.default_rng(0)
    p = rng.uniform(-25, 25, (3000, 3))
    d = signed_distance(p, box.vertices, box.faces, sign=sign)
    want = _box_sdf(p, 10.0)
    np.testing.assert_allclose(d, want, atol=1e-9, rtol=0)
    assert np.array_equal(d < 0, want < 0)


def test_sphere_signs_exact():
    r = 10.0
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=r)
    rng = np.random.default_rng(1)
    p = uniform_ball(4000, [0, 0, 0], 2 * r, seed=rng)
    rad = np.linalg.norm(p, axis=1)
    # the polyhedron lies between the inscribed radius of its faces and r
    inner = np.abs(np.einsum("ij,ij->i", sphere.face_normals, sphere.triangles_center)).min()
    clear = (rad < inner) | (rad > r)
    d = signed_distance(p, sphere.vertices, sphere.faces)
    assert np.array_equal(d[clear] < 0, rad[clear] < inner)
    far = clear & (rad > r)
    np.testing.assert_allclose(d[far], rad[far] - r, atol=r - inner + 1e-9)


def test_close_holes_makes_a_closed_shape():
    v, f = _grid_patch()
    cv, cf = close_holes(v, f)
    np.testing.assert_array_equal(cv[: len(v)], v)
    np.testing.assert_array_equal(cf[: len(f)], f)
    assert boundary_edges(cf).shape[1] == 0
    assert cv.shape[0] == len(v) + 1 and cf.shape[0] == len(f) + 4 * 11
    mesh = trimesh.Trimesh(cv, cf, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # the rim's lid vertex is behind the surface, along -forward (the normals point to +z)
    assert cv[-1, 2] < v[:, 2].min()
    closed = trimesh.creation.box()
    bv, bf = close_holes(closed.vertices, closed.faces)
    np.testing.assert_array_equal(bf, closed.faces)


def test_open_mesh_and_bad_options_raise():
    v, f = _grid_patch()
    with pytest.raises(ValueError, match="not closed"):
        signed_distance(np.zeros((1, 3)), v, f)
    cv, cf = close_holes(v, f)
    with pytest.raises(ValueError, match="sign"):
        signed_distance(np.zeros((1, 3)), cv, cf, sign="parity")
    with pytest.raises(ValueError, match="lid_depth"):
        close_holes(v, f, lid_depth=-1)
    with pytest.raises(ValueError, match="near_sigma"):
        sample_sdf(v, f, surface=1, near=1, uniform=1, center=[0, 0, 0], radius=1, near_sigma=[0])


def test_sample_sdf():
    v, f = _grid_patch()
    kw = dict(surface=500, near=400, uniform=300, center=[0, 0, 2], radius=20.0, seed=5)
    s = sample_sdf(v, f, **kw)
    assert s.surface_points.shape == (500, 3) and s.near_sdf.shape == (400,)
    assert s.uniform_points.shape == (300, 3)
    # surface points lie on the face, their normals are unit and face +z here
    assert closest_points_on_mesh(s.surface_points, v, f).distance.max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(s.surface_normals, axis=1), 1.0)
    assert (s.surface_normals[:, 2] > 0).all()
    assert (np.linalg.norm(s.uniform_points - [0, 0, 2], axis=1) <= 20.0).all()
    cv, cf = close_holes(v, f)
    np.testing.assert_allclose(s.near_sdf, signed_distance(s.near_points, cv, cf), atol=1e-12)
    np.testing.assert_allclose(np.abs(s.uniform_sdf),
                               closest_points_on_mesh(s.uniform_points, cv, cf).distance, atol=1e-9)
    # points straight above the bump are outside, straight below it inside
    above = s.near_points[:, 2] > 8.5
    assert (s.near_sdf[above] > 0).all()
    again = sample_sdf(v, f, **kw)
    np.testing.assert_array_equal(again.near_points, s.near_points)
    np.testing.assert_array_equal(again.uniform_sdf, s.uniform_sdf)


def test_zero_level_set_of_a_small_face():
    measure = pytest.importorskip("skimage.measure")
    from facefactor.data.procedural import ProceduralFace

    face = ProceduralFace(resolution=24, seed=0)
    v = np.asarray(face.template, dtype=np.float64)
    f = np.asarray(face.faces, dtype=np.int64)
    v = 0.25 * (v - v.mean(axis=0))  # a face about 36 mm wide (with its eyeballs)
    cv, cf = close_holes(v, f)
    h = 1.0  # mm; the full-size ICT face at h = 1 mm is in bench/bench_sdf.py
    lo, hi = cv.min(axis=0) - 2 * h, cv.max(axis=0) + 2 * h
    axes = [np.arange(lo[k], hi[k] + h, h) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    sdf = signed_distance(grid.reshape(-1, 3), cv, cf).reshape(grid.shape[:3])
    verts, _, _, _ = measure.marching_cubes(sdf, level=0.0, spacing=(h, h, h))
    verts += lo
    dist = closest_points_on_mesh(verts, cv, cf).distance
    assert len(verts) > 1000
    assert dist.mean() < 0.1, dist.mean()


def test_missing_libigl_names_the_extra(monkeypatch):
    import sys

    box = trimesh.creation.box()
    monkeypatch.setitem(sys.modules, "igl", None)  # `import igl` now raises ImportError
    with pytest.raises(ImportError, match=r"facefactor\[sdf\]"):
        signed_distance(np.zeros((1, 3)), box.vertices, box.faces)
