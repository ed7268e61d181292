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
    with pytest.raises(ValueError, match="no correspondence accepted"):
        nonrigid_icp(v, f, v + 100.0, f, max_distance=1.0)
