"""Tests for facefactor.geometry.sampling: surface samples, closest points, Chamfer, F-score."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.geometry.sampling import (
    MeshProjector,
    barycentric_interpolate,
    chamfer_distance,
    closest_points_on_mesh,
    closest_points_on_triangles,
    face_areas,
    fscore,
    sample_points,
    sample_surface,
)


def two_triangles(big: float = 3.0):
    """Two triangles in z=0 with areas 0.5 and 0.5 * big**2."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                  [2, 0, 0], [2 + big, 0, 0], [2, big, 0]], dtype=np.float64)
    f = np.array([[0, 1, 2], [3, 4, 5]], dtype=np.int64)
    return v, f


# ------------------------------------------------------------------------------ sampling


def test_sample_surface_shapes_and_barycentric_validity(sphere_mesh):
    v, f = sphere_mesh
    fi, bary = sample_surface(v, f, 1000, seed=0)
    assert fi.shape == (1000,) and fi.dtype == np.int64
    assert bary.shape == (1000, 3)
    assert fi.min() >= 0 and fi.max() < len(f)
    assert np.all(bary >= 0) and np.all(bary <= 1)
    np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-12)


def test_sample_surface_is_reproducible():
    v, f = two_triangles()
    a = sample_surface(v, f, 50, seed=3)
    b = sample_surface(v, f, 50, seed=3)
    c = sample_surface(v, f, 50, seed=np.random.default_rng(3))
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    d = sample_surface(v, f, 50, seed=4)
    assert not np.array_equal(a[1], d[1])


def test_sample_surface_is_area_weighted():
    v, f = two_triangles(big=3.0)  # areas 0.5 and 4.5: p = 0.1 and 0.9
    n = 40000
    fi, _ = sample_surface(v, f, n, seed=1)
    count = np.bincount(fi, minlength=2)
    p = np.array([0.1, 0.9])
    expected = n * p
    chi2 = ((count - expected) ** 2 / expected).sum()
    assert chi2 < 15.0  # chi-square with 1 dof: P(chi2 > 15) ~ 1e-4
    np.testing.assert_allclose(face_areas(v, f), [0.5, 4.5])


def test_samples_are_uniform_within_a_triangle():
    v, f = two_triangles()
    fi, bary = sample_surface(v, f[:1], 40000, seed=2)
    # mean of a uniform distribution on a triangle is its centroid
    np.testing.assert_allclose(bary.mean(0), [1 / 3, 1 / 3, 1 / 3], atol=0.01)
    # the corner sub-triangle {b0 > 1/2} has a quarter of the area
    assert abs((bary[:, 0] > 0.5).mean() - 0.25) < 0.01
    assert abs((bary[:, 2] > 0.5).mean() - 0.25) < 0.01


def test_sample_points_lie_on_the_surface(grid_mesh):
    v, f = grid_mesh
    p = sample_points(v, f, 500, seed=0)
    assert p.shape == (500, 3)
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-12)
    assert p[:, 0].min() >= 0 and p[:, 0].max() <= v[:, 0].max()
    assert p[:, 1].min() >= 0 and p[:, 1].max() <= v[:, 1].max()


def test_barycentric_interpolate_matches_loop_and_batches(sphere_mesh):
    v, f = sphere_mesh
    rng = np.random.default_rng(0)
    fi, bary = sample_surface(v, f, 64, seed=5)
    batch = v[None] + rng.normal(size=(3,) + v.shape)
    out = barycentric_interpolate(batch, f, fi, bary)
    assert out.shape == (3, 64, 3)
    for b in range(3):
        ref = np.array([sum(bary[i, k] * batch[b, f[fi[i], k]] for k in range(3))
                        for i in range(64)])
        np.testing.assert_allclose(out[b], ref, atol=1e-12)
        np.testing.assert_allclose(barycentric_interpolate(batch[b], f, fi, bary), ref, atol=1e-12)


def test_barycentric_interpolate_one_hot_gives_vertices(sphere_mesh):
    v, f = sphere_mesh
    fi = np.arange(len(f))
    bary = np.zeros((len(f), 3))
    bary[:, 1] = 1.0
    np.testing.assert_array_equal(barycentric_interpolate(v, f, fi, bary), v[f[:, 1]])


def test_barycentric_interpolate_torch_matches_and_is_differentiable():
    v, f = two_triangles()
    fi, bary = sample_surface(v, f, 7, seed=0)
    ref = barycentric_interpolate(v, f, fi, bary)
    vt = torch.tensor(v, dtype=torch.float64, requires_grad=True)
    out = barycentric_interpolate(vt, f, fi, bary)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    np.testing.assert_allclose(out.detach().numpy(), ref, atol=1e-12)
    batched = barycentric_interpolate(torch.stack([vt, 2 * vt]), f, fi, bary)
    assert batched.shape == (2, 7, 3)
    assert torch.autograd.gradcheck(lambda x: barycentric_interpolate(x, f, fi, bary), (vt,))
    bt = torch.tensor(bary, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda w: barycentric_interpolate(vt.detach(), f, fi, w), (bt,))


def test_sampling_bad_input():
    v, f = two_triangles()
    with pytest.raises(ValueError, match="verts: contains NaN"):
        sample_surface(np.where(np.eye(6, 3) == 1, np.nan, v), f, 3)
    with pytest.raises(ValueError, match=r"verts: expected shape \(P, 3\)"):
        sample_surface(v[:, :2], f, 3)
    with pytest.raises(ValueError, match="out of range"):
        sample_surface(v, f + 10, 3)
    with pytest.raises(ValueError, match="non-negative integer"):
        sample_surface(v, f, -1)
    with pytest.raises(ValueError, match="zero total area"):
        sample_surface(np.zeros((3, 3)), f[:1], 3)
    with pytest.raises(TypeError, match="seed"):
        sample_surface(v, f, 3, seed="x")
    with pytest.raises(ValueError, match=r"bary: expected shape \(2, 3\)"):
        barycentric_interpolate(v, f, np.array([0, 1]), np.ones((3, 3)) / 3)
    with pytest.raises(ValueError, match="face_index: index out of range"):
        barycentric_interpolate(v, f, np.array([0, 2]), np.ones((2, 3)) / 3)


# ------------------------------------------------------------------------------ closest points


def _dense_triangle_min(p, a, b, c, n=300):
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    u, w = i[keep] / n, j[keep] / n
    q = (1 - u - w)[:, None] * a + u[:, None] * b + w[:, None] * c
    return np.linalg.norm(q - p, axis=1).min()


def test_closest_points_on_triangles_against_dense_search():
    rng = np.random.default_rng(0)
    n = 40
    tri = rng.normal(size=(n, 3, 3))
    tri[0, 2] = tri[0, 0] + 1e-9 * rng.normal(size=3)  # near-degenerate: a needle
    tri[1, 1] = tri[1, 0]  # degenerate edge
    p = rng.normal(size=(n, 3)) * 2
    bary, dist = closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    assert np.all(bary >= 0)
    np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-12)
    q = np.einsum("nk,nkc->nc", bary, tri)
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), dist, atol=1e-12)
    for i in range(n):
        dense = _dense_triangle_min(p[i], *tri[i])
        assert dist[i] <= dense + 1e-12
        edge = max(np.linalg.norm(tri[i, 1] - tri[i, 0]), np.linalg.norm(tri[i, 2] - tri[i, 0]))
        assert dense - dist[i] <= 2 * edge / 300


def test_closest_point_above_a_triangle_is_its_projection():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[4.0, 0, 0]]), np.array([[0.0, 4, 0]])
    p = np.array([[1.0, 1.0, 2.5]])
    bary, dist = closest_points_on_triangles(p, a, b, c)
    np.testing.assert_allclose(dist, [2.5], atol=1e-14)
    np.testing.assert_allclose(bary, [[0.5, 0.25, 0.25]], atol=1e-14)


def test_closest_points_on_mesh_is_exact_against_brute_force():
    rng = np.random.default_rng(1)
    # a mesh of very different triangle sizes: a fine grid plus one huge triangle
    xs, ys = np.meshgrid(np.arange(8.0), np.arange(8.0))
    grid = np.stack([xs.ravel(), ys.ravel(), 0.1 * np.sin(xs.ravel() + ys.ravel())], 1)
    faces = []
    for j in range(7):
        for i in range(7):
            a, b, c, d = i + 8 * j, i + 1 + 8 * j, i + 9 + 8 * j, i + 8 + 8 * j
            faces += [(a, b, c), (a, c, d)]
    v = np.concatenate([grid, [[-30.0, -5, 3], [-5, -30, 3], [-20, -20, -10]]])
    f = np.array(faces + [(64, 65, 66)], dtype=np.int64)
    p = rng.uniform(-25, 10, size=(300, 3))
    m = closest_points_on_mesh(p, v, f)
    tri = v[f]
    for i in range(0, 300, 3):
        _, d = closest_points_on_triangles(np.repeat(p[i:i + 1], len(f), 0),
                                           tri[:, 0], tri[:, 1], tri[:, 2])
        assert abs(d.min() - m.distance[i]) < 1e-12
    np.testing.assert_allclose(np.linalg.norm(m.points - p, axis=1), m.distance, atol=1e-12)
    approx = MeshProjector(v, f).project(p, exact=False)
    assert np.all(approx.distance >= m.distance - 1e-12)


def test_projection_of_vertices_is_themselves(sphere_mesh):
    v, f = sphere_mesh
    m = closest_points_on_mesh(v, v, f)
    np.testing.assert_allclose(m.distance, 0.0, atol=1e-12)
    np.testing.assert_allclose(m.points, v, atol=1e-12)


# ------------------------------------------------------------------------------ Chamfer / F-score


def _grid_points(n=10):
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    return np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)


def test_chamfer_identical_sets_is_zero():
    a = _grid_points()
    r = chamfer_distance(a, a.copy())
    assert r.a_to_b == 0.0 and r.b_to_a == 0.0 and r.symmetric == 0.0


def test_chamfer_of_translated_grid_is_known():
    a = _grid_points()
    b = a + np.array([0.0, 0.0, 0.3])
    r = chamfer_distance(a, b)
    assert r.a_to_b == pytest.approx(0.3, abs=1e-12)
    assert r.b_to_a == pytest.approx(0.3, abs=1e-12)
    assert r.symmetric == pytest.approx(0.6, abs=1e-12)  # Gu eq. 4.13: the sum
    r2 = chamfer_distance(a, b, squared=True)
    assert r2.symmetric == pytest.approx(2 * 0.09, abs=1e-12)


def test_chamfer_matches_naive_and_batches():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 50, 3))
    b = rng.normal(size=(3, 70, 3))
    r = chamfer_distance(a, b)
    for i in range(3):
        d = np.linalg.norm(a[i][:, None] - b[i][None], axis=-1)
        assert r.a_to_b[i] == pytest.approx(d.min(1).mean(), abs=1e-12)
        assert r.b_to_a[i] == pytest.approx(d.min(0).mean(), abs=1e-12)
        single = chamfer_distance(a[i], b[i])
        assert single.symmetric == pytest.approx(r.symmetric[i], abs=1e-12)
    # directed: a subset of b is at distance 0 from it
    assert chamfer_distance(b[0][:10], b[0]).a_to_b == 0.0


def test_fscore_thresholds():
    a = _grid_points()
    b = a + np.array([0.0, 0.0, 0.3])
    hi = fscore(b, a, 0.31)
    assert (hi.precision, hi.recall, hi.f) == (1.0, 1.0, 1.0)
    lo = fscore(b, a, 0.29)
    assert (lo.precision, lo.recall, lo.f) == (0.0, 0.0, 0.0)
    many = fscore(b, a, [0.1, 0.29, 0.31, 2.0])
    np.testing.assert_array_equal(many.f, [0, 0, 1, 1])
    np.testing.assert_array_equal(many.tau, [0.1, 0.29, 0.31, 2.0])


def test_fscore_matches_naive_and_batches():
    rng = np.random.default_rng(1)
    pred = rng.normal(size=(2, 40, 3))
    target = rng.normal(size=(2, 60, 3)) * 1.3
    taus = [0.2, 0.5, 1.0]
    r = fscore(pred, target, taus)
    assert r.f.shape == (2, 3)
    for i in range(2):
        d = np.linalg.norm(pred[i][:, None] - target[i][None], axis=-1)
        for k, t in enumerate(taus):
            p = (d.min(1) < t).mean()
            q = (d.min(0) < t).mean()
            f = 0.0 if p + q == 0 else 2 * p * q / (p + q)
            assert r.precision[i, k] == pytest.approx(p)
            assert r.recall[i, k] == pytest.approx(q)
            assert r.f[i, k] == pytest.approx(f)


def test_chamfer_and_fscore_bad_input():
    a = _grid_points()
    with pytest.raises(ValueError, match=r"b: expected shape"):
        chamfer_distance(a, a[:, :2])
    with pytest.raises(ValueError, match="both"):
        chamfer_distance(a, a[None])
    with pytest.raises(ValueError, match="batch sizes differ"):
        chamfer_distance(np.stack([a, a]), a[None])
    with pytest.raises(ValueError, match="a: expected at least one point"):
        chamfer_distance(np.zeros((0, 3)), a)
    bad = a.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"a: contains NaN .*\(3, 1\)"):
        chamfer_distance(bad, a)
    with pytest.raises(ValueError, match="tau: expected positive"):
        fscore(a, a, 0.0)
    with pytest.raises(ValueError, match="tau: expected positive"):
        fscore(a, a, [0.1, -1])
