"""Tests for facefactor.geometry.editing: Laplacian editing with hard or soft constraints."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.geometry.editing import LaplacianEditor, laplacian_edit
from facefactor.geometry.topology import boundary_vertices, vertex_neighbors


def bumpy_grid(n=9):
    """An n x n grid with a bump, boundary vertices and a few interior handles."""
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    z = np.exp(-((xs - 4.2) ** 2 + (ys - 3.7) ** 2) / 4.0) + 0.05 * np.sin(xs * ys)
    v = np.stack([xs.ravel(), ys.ravel(), z.ravel()], 1)
    faces = []
    for j in range(n - 1):
        for i in range(n - 1):
            a, b, c, d = i + n * j, i + 1 + n * j, i + 1 + n * (j + 1), i + n * (j + 1)
            faces += [(a, b, c), (a, c, d)] if (i + j) % 2 else [(a, b, d), (b, c, d)]
    return v, np.array(faces, dtype=np.int64)


LAPS = ["uniform", "cotangent"]
CONS = ["hard", "soft"]


@pytest.mark.parametrize("lap", LAPS)
@pytest.mark.parametrize("con", CONS)
def test_no_handle_moved_returns_input(lap, con):
    v, f = bumpy_grid()
    handles = np.array([30, 40, 41])
    fixed = boundary_vertices(f, len(v))
    out = laplacian_edit(v, f, handles, v[handles], fixed_idx=fixed, laplacian=lap,
                         constraints=con)
    np.testing.assert_allclose(out, v, atol=1e-8)


@pytest.mark.parametrize("lap", LAPS)
def test_no_handle_moved_on_ict_face(ict, lap):
    handles = np.arange(0, 6706, 97)
    ed = LaplacianEditor(ict.neutral, ict.faces, handles, laplacian=lap)
    np.testing.assert_allclose(ed.solve(ict.neutral[handles]), ict.neutral, atol=1e-8)
    # the editor can be reused: a different face of the topology, its own handle positions
    other = ict.neutral + ict.expression_modes[0]
    np.testing.assert_allclose(ed.solve(other[handles], source=other), other, atol=1e-8)
    # and moving the handles moves the surface smoothly toward them
    moved = ed.solve(ict.neutral[handles] + np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(moved[handles, 2], ict.neutral[handles, 2] + 2.0, atol=1e-9)


@pytest.mark.parametrize("lap", LAPS)
@pytest.mark.parametrize("con", CONS)
def test_translating_all_handles_translates_the_mesh(lap, con):
    v, f = bumpy_grid()
    handles = np.array([0, 8, 40, 72, 80])
    shift = np.array([1.5, -2.0, 0.7])
    out = laplacian_edit(v, f, handles, v[handles] + shift, laplacian=lap, constraints=con)
    np.testing.assert_allclose(out, v + shift, atol=1e-8)


def _dense_reference(lap_matrix, v, con, target, weight=None):
    """min |L x - L v|^2 with x_C = target (dense elimination) or + weight |x_C - target|^2."""
    lap = lap_matrix.toarray()
    n = len(v)
    delta = lap @ v
    if weight is None:
        free = np.setdiff1d(np.arange(n), con)
        x = np.zeros_like(v)
        x[con] = target
        x[free] = np.linalg.lstsq(lap[:, free], delta - lap[:, con] @ target, rcond=None)[0]
        return x
    sel = np.zeros((len(con), n))
    sel[np.arange(len(con)), con] = 1.0
    a = np.vstack([lap, np.sqrt(weight) * sel])
    return np.linalg.lstsq(a, np.vstack([delta, np.sqrt(weight) * target]), rcond=None)[0]


@pytest.mark.parametrize("lap", LAPS)
@pytest.mark.parametrize("con", CONS)
def test_matches_dense_least_squares(lap, con):
    v, f = bumpy_grid()
    rng = np.random.default_rng(0)
    handles = np.array([30, 40, 50])
    fixed = np.flatnonzero(boundary_vertices(f, len(v)))
    ed = LaplacianEditor(v, f, handles, fixed_idx=fixed, laplacian=lap, constraints=con,
                         weight=10.0)
    target = v[handles] + rng.normal(size=(3, 3))
    out = ed.solve(target)
    all_con = np.concatenate([handles, fixed])
    all_target = np.concatenate([target, v[fixed]])
    ref = _dense_reference(ed.laplacian, v, all_con, all_target,
                           weight=None if con == "hard" else 10.0)
    np.testing.assert_allclose(out, ref, atol=1e-9)
    if con == "hard":
        np.testing.assert_array_equal(out[handles], target)
        np.testing.assert_array_equal(out[fixed], v[fixed])


def test_uniform_laplacian_coordinates_are_the_thesis_ones():
    v, f = bumpy_grid()
    ed = LaplacianEditor(v, f, [0])
    delta = ed.laplacian @ v
    for i, nb in enumerate(vertex_neighbors(f, len(v))):
        np.testing.assert_allclose(delta[i], v[i] - v[nb].mean(0), atol=1e-12)


def test_soft_approaches_hard_for_large_weight():
    v, f = bumpy_grid()
    handles = np.array([20, 40, 60])
    target = v[handles] + np.array([[0.0, 0.0, 1.0], [0.5, 0.0, -1.0], [0.0, 0.3, 0.0]])
    hard = laplacian_edit(v, f, handles, target)
    errs = [np.abs(laplacian_edit(v, f, handles, target, constraints="soft", weight=w) - hard).max()
            for w in (1e1, 1e3, 1e5)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-3


def test_batched_equals_per_item():
    v, f = bumpy_grid()
    handles = np.array([20, 40, 60])
    rng = np.random.default_rng(1)
    targets = v[handles][None] + rng.normal(size=(4, 3, 3))
    sources = v[None] + 0.1 * rng.normal(size=(4,) + v.shape)
    for con in CONS:
        ed = LaplacianEditor(v, f, handles, fixed_idx=[0, 80], constraints=con)
        out = ed.solve(targets, source=sources)
        assert out.shape == (4,) + v.shape
        for b in range(4):
            np.testing.assert_allclose(out[b], ed.solve(targets[b], source=sources[b]),
                                       atol=1e-12)
        # one source broadcast over a batch of targets
        out1 = ed.solve(targets)
        np.testing.assert_allclose(out1[2], ed.solve(targets[2]), atol=1e-12)


def test_isolated_vertex_stays_in_place():
    v, f = bumpy_grid()
    v2 = np.concatenate([v, [[100.0, 100.0, 100.0]]])
    out = laplacian_edit(v2, f, [40], v[[40]] + 1.0, fixed_idx=[0])
    np.testing.assert_array_equal(out[-1], v2[-1])


def test_bad_input():
    v, f = bumpy_grid()
    with pytest.raises(ValueError, match="handle_idx: vertex index 81 at position 1 is out of"):
        LaplacianEditor(v, f, [3, 81])
    with pytest.raises(ValueError, match="handle_idx: vertex index -1"):
        LaplacianEditor(v, f, [-1])
    with pytest.raises(ValueError, match="vertex 3 is listed more than once"):
        LaplacianEditor(v, f, [3, 4, 3])
    with pytest.raises(TypeError, match="handle_idx: expected integer vertex indices"):
        LaplacianEditor(v, f, [1.5])
    with pytest.raises(ValueError, match="vertex 4 is in both"):
        LaplacianEditor(v, f, [3, 4], fixed_idx=[4, 5])
    with pytest.raises(ValueError, match="laplacian: expected one of"):
        LaplacianEditor(v, f, [3], laplacian="mean")
    with pytest.raises(ValueError, match="constraints: expected one of"):
        LaplacianEditor(v, f, [3], constraints="medium")
    with pytest.raises(ValueError, match="weight: expected a positive"):
        LaplacianEditor(v, f, [3], constraints="soft", weight=0)
    with pytest.raises(ValueError, match="no handle or fixed vertex"):
        LaplacianEditor(v, f, [])
    # two separate pieces, a handle on one only
    f2 = np.concatenate([f, np.array([[81, 82, 83]])])
    v2 = np.concatenate([v, np.eye(3) + 20])
    with pytest.raises(ValueError, match="containing vertex 81 has no handle"):
        LaplacianEditor(v2, f2, [3])
    ed = LaplacianEditor(v, f, [3, 4])
    with pytest.raises(ValueError, match="handle_pos: expected 2 positions"):
        ed.solve(v[[3]])
    with pytest.raises(ValueError, match="handle_pos: contains NaN"):
        ed.solve(np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="source: expected 81 vertices"):
        ed.solve(v[[3, 4]], source=v[:-1])
    with pytest.raises(ValueError, match="batch sizes differ"):
        ed.solve(np.stack([v[[3, 4]]] * 2), source=np.stack([v] * 3))
