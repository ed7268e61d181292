"""Non-rigid ICP (Amberg et al. 2007): facefactor.geometry.nonrigid."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from facefactor.geometry.nonrigid import _solve, nonrigid_icp, point_normals


def _grid(n: int = 15, size: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    verts = np.stack([size * u.ravel(), size * v.ravel(), np.zeros(n * n)], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return verts, faces.astype(np.int64)


def test_translation_is_recovered_exactly() -> None:
    """A copy moved along its normal (tangential motion of a plane is unobservable) is reached."""
    v, f = _grid()
    target = v + np.array([0.0, 0.0, 1.0])
    res = nonrigid_icp(v, f, target, f, stiffness=(10.0, 1.0), max_iters=20, tol=1e-9)
    np.testing.assert_allclose(res.vertices, target, atol=1e-3)
    from facefactor.geometry import boundary_vertices

    border = np.zeros(len(v), dtype=bool)
    border[boundary_vertices(f, len(v))] = True
    # the template's border lands on the scan's border: rejected there (Amberg et al. §3.3)
    assert res.matched[~border].all() and res.matched[border].mean() < 0.5


def test_bump_on_point_cloud_and_hole_unmatched() -> None:
    v, f = _grid(21)
    bump = 4.0 * np.exp(-(v[:, 0] ** 2 + v[:, 1] ** 2) / 200.0)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-40, 40, size=(6000, 2))
    z = 4.0 * np.exp(-(pts ** 2).sum(1) / 200.0)
    cloud = np.column_stack([pts, z])
    hole = np.linalg.norm(cloud[:, :2] - [25.0, 25.0], axis=1) < 10.0
    res = nonrigid_icp(v, f, cloud[~hole], None, max_distance=3.0)
    in_hole = np.linalg.norm(v[:, :2] - [25.0, 25.0], axis=1) < 6.0
    assert (~res.matched[in_hole]).all()
    err = np.abs(res.vertices[:, 2] - bump)[res.matched]
    assert np.median(err) < 0.15, np.median(err)


def test_template_beyond_a_point_clouds_edge_is_not_dragged_onto_it() -> None:
    """A cloud covering half the template, which starts at the truth: the other half finds its
    closest points on the cloud's edge, offset tangentially; those are border correspondences and
    rejected, so the registration stays at its start (point-to-point matching to the edge pulled
    the uncovered half onto it: 17 mm mean error)."""
    v, f = _grid(21)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-40, 0, 4000), rng.uniform(-40, 40, 4000), np.zeros(4000)])
    res = nonrigid_icp(v, f, pts, None, max_distance=10.0)
    np.testing.assert_allclose(res.vertices, v, atol=1e-3)
    inside = (v[:, 0] < -4.0) & (v[:, 0] > -36.0) & (np.abs(v[:, 1]) < 36.0)
    assert not res.matched[v[:, 0] > 4.0].any() and res.matched[inside].all()


def test_noisy_cloud_is_matched_on_its_local_planes() -> None:
    """0.5 mm noise per coordinate on a plane: targets on the planes fitted to the closest points'
    neighbours keep the registered sheet near the plane (point-to-point: 0.60 mm mean error)."""
    v, f = _grid(21)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-40, 40, size=(8000, 2)), np.zeros(8000)])
    pts += rng.normal(scale=0.5, size=pts.shape)
    res = nonrigid_icp(v, f, pts, None, max_distance=10.0)
    assert np.linalg.norm(res.vertices - v, axis=1).mean() < 0.35
    assert np.abs(res.vertices[:, 2]).mean() < 0.1


def test_layers_behind_the_scanned_surface_are_not_matched() -> None:
    """A template of three sheets (2 mm edges), only the front one scanned: a sheet 5 mm behind it
    facing the same way (a cavity wall behind the lips) and one 8 mm behind facing away (the lips'
    inside) are rejected (reciprocal test, oriented normals) and stay where they are."""
    g, gf = _grid(21, 20.0)
    n = len(g)
    front, mid, back = g, g - [0.0, 0.0, 5.0], g - [0.0, 0.0, 8.0]
    v = np.concatenate([front, mid, back])
    f = np.concatenate([gf, gf + n, gf[:, ::-1] + 2 * n])
    from facefactor.geometry import vertex_normals

    vn = vertex_normals(v, f)
    assert np.sign(vn[0, 2]) == np.sign(vn[n, 2]) == -np.sign(vn[2 * n, 2])
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-20, 20, size=(6000, 2)), np.zeros(6000)])
    res = nonrigid_icp(v, f, pts, None, max_distance=10.0)
    np.testing.assert_allclose(res.vertices, v, atol=1e-3)
    assert res.matched[:n].mean() > 0.9 and not res.matched[n:].any()


def test_hold_unmatched_keeps_unmatched_vertices_at_their_start() -> None:
    """A cloud over half a sheet 2 mm above it: with ``hold_unmatched`` the uncovered half stays
    near its start instead of following the covered half up by the stiffness term alone."""
    v, f = _grid(21)
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-40, 0, 4000), rng.uniform(-40, 40, 4000), np.full(4000, 2.0)])
    free = nonrigid_icp(v, f, pts, None, max_distance=10.0)
    held = nonrigid_icp(v, f, pts, None, max_distance=10.0, hold_unmatched=1.0)
    far = v[:, 0] > 20.0
    assert np.abs(held.vertices[far, 2]).mean() < 0.5 < np.abs(free.vertices[far, 2]).mean()
    covered = (v[:, 0] < -20.0) & (v[:, 0] > -36.0) & (np.abs(v[:, 1]) < 36.0)
    assert np.abs(held.vertices[covered, 2] - 2.0).max() < 0.2


def test_landmarks_pull_their_vertices() -> None:
    v, f = _grid()
    target = v.copy()
    lm = np.array([0, 7, 100])
    pos = v[lm] + np.array([0.0, 0.0, 2.0])
    res = nonrigid_icp(v, f, target, f, landmarks=lm, landmark_targets=pos, landmark_weight=50.0,
                       stiffness=(5.0,), max_iters=3)
    assert np.all(res.vertices[lm, 2] > 0.5)


def test_conjugate_gradients_match_a_direct_solve() -> None:
    rng = np.random.default_rng(1)
    a = sp.random(60, 60, density=0.1, random_state=1)
    lhs = (a @ a.T + 5 * sp.identity(60)).tocsr()
    rhs = rng.normal(size=(60, 3))
    want = np.linalg.solve(lhs.toarray(), rhs)
    np.testing.assert_allclose(_solve(lhs, rhs, np.zeros((60, 3)), 500, rtol=1e-12), want, atol=1e-8)


def test_point_normals_of_a_plane() -> None:
    pts = np.column_stack([np.random.default_rng(2).uniform(size=(200, 2)), np.zeros(200)])
    np.testing.assert_allclose(np.abs(point_normals(pts)[:, 2]), 1.0, atol=1e-9)


def test_bad_input() -> None:
    v, f = _grid(5)
    with pytest.raises(ValueError, match="non-increasing"):
        nonrigid_icp(v, f, v, f, stiffness=(1.0, 2.0))
    with pytest.raises(ValueError, match="give both or neither"):
        nonrigid_icp(v, f, v, f, landmarks=[0])
    with pytest.raises(ValueError, match="border_ratio"):
        nonrigid_icp(v, f, v, f, border_ratio=0.0)
    with pytest.raises(ValueError, match="hold_unmatched"):
        nonrigid_icp(v, f, v, f, hold_unmatched=-1.0)
    with pytest.raises(ValueError, match="no correspondence accepted"):
        nonrigid_icp(v, f, v + 100.0, f, max_distance=1.0)
