"""E_avd and E_sed against known answers and slow loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from facefactor.metrics import (
    average_vertex_distance,
    edge_difference_deviation,
    per_vertex_error,
    relative_edge_differences,
    spatial_edge_difference,
)


def _naive_avd(p, g):
    return sum(math.dist(p[i], g[i]) for i in range(len(p))) / len(p)


def _naive_sed(p, g, faces):
    """Jiang eq. (7)-(8) with plain loops over each vertex's one-ring."""
    nbrs = [set() for _ in range(len(g))]
    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            nbrs[a].add(b)
            nbrs[b].add(a)
    sig = []
    for i in range(len(g)):
        if not nbrs[i]:
            continue
        ls, eds = [], []
        for j in nbrs[i]:
            l0 = math.dist(g[i], g[j])
            l1 = math.dist(p[i], p[j])
            ls.append(l0)
            eds.append(abs((l0 - l1) / l0))
        w = sum(ls)
        m = sum(l * e for l, e in zip(ls, eds)) / w
        sig.append(math.sqrt(sum(l * (e - m) ** 2 for l, e in zip(ls, eds)) / w))
    return sum(sig) / len(sig)


def test_identical_meshes_give_zero(sphere_mesh):
    v, f = sphere_mesh
    assert average_vertex_distance(v, v) == 0.0
    assert spatial_edge_difference(v, v, f) == 0.0
    np.testing.assert_array_equal(per_vertex_error(v, v), np.zeros(len(v)))


def test_constant_offset_gives_its_length_and_no_edge_change(sphere_mesh):
    v, f = sphere_mesh
    d = np.array([0.3, -1.2, 2.0])
    assert average_vertex_distance(v + d, v) == pytest.approx(np.linalg.norm(d), rel=1e-12)
    assert spatial_edge_difference(v + d, v, f) == pytest.approx(0.0, abs=1e-12)


def test_rigid_rotation_gives_zero_esed(sphere_mesh):
    v, f = sphere_mesh
    c, s = math.cos(0.7), math.sin(0.7)
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert spatial_edge_difference(v @ r.T + 5.0, v, f) == pytest.approx(0.0, abs=1e-12)


def test_uniform_scaling_gives_constant_relative_change_and_zero_deviation(sphere_mesh):
    # ed = |s - 1| on every edge; sigma is a standard deviation of a constant, so 0 everywhere.
    v, f = sphere_mesh
    s = 1.7
    ed, lengths, e = relative_edge_differences(v * s, v, f)
    np.testing.assert_allclose(ed, abs(s - 1), rtol=1e-12)
    assert e.shape == (2, 480) and lengths.shape == (480,)
    sigma, has = edge_difference_deviation(v * s, v, f)
    assert has.all()
    np.testing.assert_allclose(sigma, 0.0, atol=1e-12)
    assert spatial_edge_difference(v * s, v, f) == pytest.approx(0.0, abs=1e-12)
    # E_avd of a scaling about the origin of a unit sphere: |s - 1| * radius
    assert average_vertex_distance(v * s, v) == pytest.approx(s - 1, rel=1e-12)


def test_one_scaled_edge_on_a_path():
    # path 0 - 1 - 2 with both edges of length 1; vertex 2 moves so edge (1, 2) scales by s.
    # vertex 1 sees ed = 0 (weight 1) and d = |s - 1| (weight 1): sigma = d / 2; ends have one
    # edge each, sigma 0; E_sed = d / 6.
    g = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    s = 1.6
    p = g.copy()
    p[2, 0] = 1 + s
    e = np.array([[0, 1], [1, 2]])
    sigma, has = edge_difference_deviation(p, g, edges=e)
    np.testing.assert_allclose(sigma, [0, 0.3, 0], atol=1e-15)
    assert spatial_edge_difference(p, g, edges=e) == pytest.approx(0.6 / 6, rel=1e-12)


def test_one_scaled_edge_with_unequal_weights():
    # two edges at vertex 1 of lengths a and b, the second scaled by s: weights p = a/(a+b),
    # q = b/(a+b); the weighted std of {0, d} is d * sqrt(p q).
    a, b, s = 1.0, 3.0, 0.5
    g = np.array([[-a, 0, 0], [0.0, 0, 0], [b, 0, 0]])
    p = g.copy()
    p[2, 0] = b * s
    e = np.array([[0, 1], [1, 2]])
    sigma, _ = edge_difference_deviation(p, g, edges=e)
    w = a / (a + b)
    assert sigma[1] == pytest.approx(abs(s - 1) * math.sqrt(w * (1 - w)), rel=1e-12)


def test_single_triangle_by_hand():
    # (0,0,0), (1,0,0), (0,1,0); vertex 1 moves to (2,0,0).
    # e01: 1 -> 2, ed 1; e02: 1 -> 1, ed 0; e12: sqrt2 -> sqrt5, ed c = sqrt(5/2) - 1.
    g = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    p = g.copy()
    p[1] = [2, 0, 0]
    f = np.array([[0, 1, 2]])
    c = math.sqrt(2.5) - 1
    w = 1 / (1 + math.sqrt(2))  # share of the unit edge next to the sqrt2 edge
    pq = math.sqrt(w * (1 - w))
    expect_sigma = [0.5, abs(1 - c) * pq, c * pq]
    sigma, _ = edge_difference_deviation(p, g, f)
    np.testing.assert_allclose(sigma, expect_sigma, rtol=1e-12)
    assert spatial_edge_difference(p, g, f) == pytest.approx(sum(expect_sigma) / 3, rel=1e-12)
    assert spatial_edge_difference(p, g, f) == pytest.approx(_naive_sed(p, g, f), rel=1e-12)


def test_against_naive_loops(sphere_mesh, rng):
    v, f = sphere_mesh
    p = v + 0.05 * rng.standard_normal(v.shape)
    assert average_vertex_distance(p, v) == pytest.approx(_naive_avd(p, v), rel=1e-12)
    assert spatial_edge_difference(p, v, f) == pytest.approx(_naive_sed(p, v, f), rel=1e-10)


def test_isolated_vertex_is_left_out_of_the_mean(grid_mesh, rng):
    v, f = grid_mesh
    g = np.concatenate([v, [[50.0, 50, 50]]])
    p = g + 0.1 * rng.standard_normal(g.shape)
    sigma, has = edge_difference_deviation(p, g, f)
    assert not has[-1] and has[:-1].all() and sigma[-1] == 0
    assert spatial_edge_difference(p, g, f) == pytest.approx(_naive_sed(p, g, f), rel=1e-10)


def test_batched_equals_per_item_and_torch(sphere_mesh, rng):
    v, f = sphere_mesh
    g = v[None] + 0.1 * rng.standard_normal((4, *v.shape))
    p = g + 0.05 * rng.standard_normal(g.shape)
    avd = average_vertex_distance(p, g)
    sed = spatial_edge_difference(p, g, f)
    assert avd.shape == (4,) and sed.shape == (4,)
    for b in range(4):
        assert avd[b] == pytest.approx(average_vertex_distance(p[b], g[b]), rel=1e-14)
        assert sed[b] == pytest.approx(spatial_edge_difference(p[b], g[b], f), rel=1e-14)
    t = spatial_edge_difference(torch.tensor(p, dtype=torch.float32), torch.tensor(g), torch.tensor(f))
    np.testing.assert_allclose(t, sed, rtol=1e-4)
    assert average_vertex_distance(p.astype(np.float32), g).dtype == np.float64


def test_bad_input(sphere_mesh):
    v, f = sphere_mesh
    with pytest.raises(ValueError, match="same shape"):
        average_vertex_distance(v[:-1], v)
    with pytest.raises(ValueError, match=r"\(V, 3\) or \(B, V, 3\)"):
        average_vertex_distance(v[:, :2], v[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        average_vertex_distance(np.where(np.arange(len(v))[:, None] == 3, np.nan, v), v)
    with pytest.raises(ValueError, match="exactly one of faces"):
        spatial_edge_difference(v, v)
    with pytest.raises(ValueError, match="exactly one of faces"):
        spatial_edge_difference(v, v, f, edges=np.array([[0], [1]]))
    with pytest.raises(ValueError, match="out of range"):
        spatial_edge_difference(v, v, f + 1000)
    with pytest.raises(ValueError, match="repeated undirected edge"):
        spatial_edge_difference(v, v, edges=np.array([[0, 1], [1, 0]]))
    g = v.copy()
    g[1] = g[0]
    with pytest.raises(ValueError, match="zero length"):
        spatial_edge_difference(v, g, edges=np.array([[0], [1]]))
