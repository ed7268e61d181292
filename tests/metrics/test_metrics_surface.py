"""SCD and F-score (Gu eq. 4.13) against known answers and a brute-force loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from facefactor.metrics import point_set_metrics, surface_metrics, surface_points


def _naive_chamfer(a, b):
    ab = sum(min(math.dist(p, q) for q in b) for p in a) / len(a)
    ba = sum(min(math.dist(q, p) for p in a) for q in b) / len(b)
    return ab + ba


def _naive_fscore(pred, gt, tau):
    prec = sum(min(math.dist(p, q) for q in gt) < tau for p in pred) / len(pred)
    rec = sum(min(math.dist(q, p) for p in pred) < tau for q in gt) / len(gt)
    return 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)


def test_identical_meshes_give_zero(sphere_mesh):
    v, f = sphere_mesh
    r = surface_metrics(v, f, v, f, n=3000)
    assert r.scd == 0.0 and r.fscore.tolist() == [1.0, 1.0]
    assert r.taus.tolist() == [1.0, 5.0]


def test_translated_point_grid(make_grid):
    # a planar grid of spacing 1 and its copy shifted by h < 1 along the normal: every nearest
    # neighbour is the shifted twin, so each direction averages h and SCD = 2 h (a sum, eq. 4.13).
    v, _ = make_grid(8, 7)
    h = 0.4
    r = point_set_metrics(v + [0, 0, h], v, taus=[0.3, 0.5])
    assert r.pred_to_gt == pytest.approx(h) and r.gt_to_pred == pytest.approx(h)
    assert r.scd == pytest.approx(2 * h)
    assert r.fscore.tolist() == [0.0, 1.0]


def test_against_brute_force(rng):
    a = rng.standard_normal((60, 3))
    b = rng.standard_normal((45, 3)) + 0.3
    r = point_set_metrics(a, b, taus=[0.5, 1.0])
    assert r.scd == pytest.approx(_naive_chamfer(a, b), rel=1e-12)
    for k, tau in enumerate((0.5, 1.0)):
        assert r.fscore[k] == pytest.approx(_naive_fscore(a, b, tau), rel=1e-12)


def test_parallel_planes_of_different_topologies(make_grid):
    # two unit squares 0.5 mm apart, meshed differently: SCD close to 2 * 0.5
    v1, f1 = make_grid(3, 3, 0.5)
    v2, f2 = make_grid(6, 6, 0.2)
    r = surface_metrics(v1 + [0, 0, 0.5], f1, v2, f2, n=20000, taus=[0.4, 0.6])
    assert r.scd == pytest.approx(1.0, abs=0.01)
    assert r.fscore.tolist() == [0.0, 1.0]


def test_spheres_of_different_resolution(make_sphere):
    v2, f2 = make_sphere(2, 10.0)
    v4, f4 = make_sphere(4, 10.0)
    # with n samples the point-to-point SCD has a sampling floor (two independent samplings of
    # one surface); the coarse sphere's faceting (< 0.12 mm at radius 10) adds little to it
    r = surface_metrics(v2, f2, v4, f4, n=5000)
    floor = point_set_metrics(surface_points(v4, f4, 5000, seed=1), surface_points(v4, f4, 5000, seed=2)).scd
    assert floor < r.scd < floor + 0.15
    assert r.fscore[1] == 1.0


def test_batched_equals_per_item(sphere_mesh, rng):
    v, f = sphere_mesh
    g = np.stack([v, v * 1.1, v + 0.2])
    p = g + 0.02 * rng.standard_normal(g.shape)
    r = surface_metrics(p, f, g, f, n=1000, seed=5)
    assert r.scd.shape == (3,) and r.fscore.shape == (3, 2)
    for b in range(3):
        one = surface_metrics(p[b], f, g[b], f, n=1000, seed=5, first_index=b)
        assert one.scd == pytest.approx(r.scd[b], rel=1e-14)
        np.testing.assert_array_equal(one.fscore, r.fscore[b])


def test_surface_points_lie_on_the_plane(make_grid):
    v, f = make_grid(4, 4)
    pts = surface_points(v, f, 500, seed=1)
    assert pts.shape == (500, 3) and np.all(pts[:, 2] == 0)
    assert pts[:, :2].min() >= 0 and pts[:, :2].max() <= 3


def test_bad_input(sphere_mesh):
    v, f = sphere_mesh
    with pytest.raises(ValueError, match="same B"):
        surface_metrics(np.stack([v, v]), f, v, f, n=10)
    with pytest.raises(ValueError, match="taus"):
        surface_metrics(v, f, v, f, n=10, taus=[0.0])
    with pytest.raises(ValueError, match="out of range"):
        surface_metrics(v, f + 500, v, f, n=10)
    with pytest.raises(ValueError, match="n: expected an integer >= 1"):
        surface_metrics(v, f, v, f, n=0)
