"""E_id, E_exp, E_dis and AVD_neu against known answers and slow loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from facefactor.metrics import (
    centroid_distance,
    disentanglement_error,
    expression_error,
    identity_error,
    mesh_set_deviation,
    neutral_distance,
)


def _naive_sigma(meshes):
    k, v = len(meshes), len(meshes[0])
    total = 0.0
    for i in range(v):
        mean = [sum(m[i][c] for m in meshes) / k for c in range(3)]
        total += math.sqrt(sum(math.dist(m[i], mean) ** 2 for m in meshes) / k)
    return total / v


def _naive_centroid(meshes):
    k, v = len(meshes), len(meshes[0])
    mean = [[sum(m[i][c] for m in meshes) / k for c in range(3)] for i in range(v)]
    return sum(math.dist(m[i], mean[i]) for m in meshes for i in range(v)) / (k * v)


def test_identical_meshes_give_zero(grid_mesh):
    v, _ = grid_mesh
    same = np.stack([v] * 5)
    assert mesh_set_deviation(same) == 0.0
    assert centroid_distance(same) == 0.0
    r = identity_error(same, np.zeros(5, dtype=int))
    assert r.values.tolist() == [0.0]


def test_known_offsets(grid_mesh):
    # meshes x + d_k with constant per-mesh offsets: every vertex has the same spread,
    # sigma = sqrt(mean_k |d_k - mean d|^2), centroid distance = mean_k |d_k - mean d|.
    v, _ = grid_mesh
    d = np.array([[0.0, 0, 0], [2, 0, 0], [0, 4, 0], [0, 0, 6]])
    meshes = v[None] + d[:, None]
    dev = d - d.mean(axis=0)
    assert mesh_set_deviation(meshes) == pytest.approx(math.sqrt((dev**2).sum(1).mean()), rel=1e-12)
    assert centroid_distance(meshes) == pytest.approx(np.linalg.norm(dev, axis=1).mean(), rel=1e-12)
    # two meshes a distance L apart: both metrics are L / 2
    two = np.stack([v, v + [3.0, 4.0, 0.0]])
    assert mesh_set_deviation(two) == pytest.approx(2.5)
    assert centroid_distance(two) == pytest.approx(2.5)


def test_against_naive_loops(rng):
    x = rng.standard_normal((5, 12, 3))
    assert mesh_set_deviation(x) == pytest.approx(_naive_sigma(x), rel=1e-12)
    assert centroid_distance(x) == pytest.approx(_naive_centroid(x), rel=1e-12)
    assert centroid_distance(x) <= mesh_set_deviation(x)


def test_grouping_by_identity_and_expression(rng):
    # 3 identities x 4 expressions, shuffled; identity meshes of identity i spread by offsets
    # scaled by (i + 1), so E_id per identity is (i + 1) * base.
    base = rng.standard_normal((10, 3))
    offs = rng.standard_normal((4, 3))
    ids = np.repeat(["a", "b", "c"], 4)
    exps = np.tile(["e0", "e1", "e2", "e3"], 3)
    scale = np.repeat([1.0, 2.0, 3.0], 4)
    meshes = base[None] + (scale[:, None] * offs[np.tile(np.arange(4), 3)])[:, None]
    perm = rng.permutation(12)
    r = identity_error(meshes[perm], ids[perm])
    assert r.groups.tolist() == ["a", "b", "c"] and r.sizes.tolist() == [4, 4, 4]
    one = _naive_sigma(meshes[:4])
    np.testing.assert_allclose(r.values, [one, 2 * one, 3 * one], rtol=1e-12)
    assert r.mean == pytest.approx(2 * one) and r.median == pytest.approx(2 * one)
    assert r.summary()["n"] == 3
    # expression meshes: expression j of every identity the same mesh -> E_exp 0
    e = expression_error(np.repeat(base[None], 12, axis=0)[perm], exps[perm])
    assert e.groups.tolist() == ["e0", "e1", "e2", "e3"] and np.all(e.values == 0)
    dis = disentanglement_error(meshes[perm], ids[perm])
    np.testing.assert_allclose(dis.values, [_naive_centroid(meshes[4 * i:4 * i + 4]) for i in range(3)],
                               rtol=1e-12)


def test_small_groups_are_skipped_and_listed(rng):
    x = rng.standard_normal((4, 5, 3))
    r = identity_error(x, [7, 7, 7, 9])
    assert r.groups.tolist() == [7] and r.skipped == (9,)
    with pytest.raises(ValueError, match="no group has at least 2 meshes"):
        identity_error(x, [1, 2, 3, 4])


def test_neutral_distance(grid_mesh):
    v, _ = grid_mesh
    pred = np.stack([v + [1.0, 0, 0], v + [0, 0, -2.0]])
    np.testing.assert_allclose(neutral_distance(pred, np.stack([v, v])), [1.0, 2.0])
    assert neutral_distance(v, v) == 0.0


def test_bad_input(rng):
    x = rng.standard_normal((4, 5, 3))
    with pytest.raises(ValueError, match=r"labels: expected shape \(4,\)"):
        identity_error(x, [1, 2])
    with pytest.raises(ValueError, match=r"\(K, V, 3\)"):
        mesh_set_deviation(x[0])
    with pytest.raises(ValueError, match="same shape"):
        neutral_distance(x, x[:, :4])
