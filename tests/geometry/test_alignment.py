"""Tests for facefactor.geometry.alignment: rigid/similarity/affine fits, Procrustes, ICP."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from facefactor.geometry.alignment import (
    affine_fit,
    apply_transform,
    icp,
    procrustes_align,
    rigid_fit,
    similarity_fit,
)
from facefactor.geometry.sampling import sample_points


def random_rotation(seed):
    return Rotation.random(random_state=seed).as_matrix()


@pytest.fixture
def cloud():
    return np.random.default_rng(0).normal(size=(40, 3)) * np.array([30.0, 20.0, 10.0])


# ------------------------------------------------------------------------------ fits


def test_rigid_fit_recovers_motion(cloud):
    r, t = random_rotation(1), np.array([5.0, -3.0, 12.0])
    dst = cloud @ r.T + t
    r_hat, t_hat = rigid_fit(cloud, dst)
    np.testing.assert_allclose(r_hat, r, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    assert np.linalg.det(r_hat) == pytest.approx(1.0, abs=1e-12)


def test_rigid_fit_batched_equals_per_item(cloud):
    rs = np.stack([random_rotation(s) for s in range(4)])
    ts = np.random.default_rng(2).normal(size=(4, 3))
    src = np.stack([cloud + i for i in range(4)])
    dst = np.einsum("bij,bpj->bpi", rs, src) + ts[:, None]
    w = np.random.default_rng(3).uniform(0.1, 1, size=(4, 40))
    r_b, t_b = rigid_fit(src, dst, w)
    assert r_b.shape == (4, 3, 3) and t_b.shape == (4, 3)
    for i in range(4):
        r_i, t_i = rigid_fit(src[i], dst[i], w[i])
        np.testing.assert_allclose(r_b[i], r_i, atol=1e-12)
        np.testing.assert_allclose(t_b[i], t_i, atol=1e-10)
        np.testing.assert_allclose(r_i, rs[i], atol=1e-10)


def _rigid_cost(r, t, src, dst, w=None):
    res = ((src @ r.T + t - dst) ** 2).sum(1)
    return float(res.sum() if w is None else (w * res).sum())


def test_rigid_fit_reflection_gives_proper_rotation_and_is_optimal(cloud):
    dst = cloud * np.array([1.0, 1.0, -1.0])  # a mirror image: no rotation matches it
    r, t = rigid_fit(cloud, dst)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    ours = _rigid_cost(r, t, cloud, dst)

    def cost(x):
        return _rigid_cost(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:], cloud, dst)

    best = min(minimize(cost, np.r_[Rotation.random(random_state=s).as_rotvec(), 0, 0, 0],
                        method="BFGS").fun for s in range(6))
    assert ours <= best * (1 + 1e-8) + 1e-8


def test_weighted_fit_with_zero_weights_ignores_points(cloud):
    r, t = random_rotation(4), np.array([1.0, 2.0, 3.0])
    dst = cloud @ r.T + t
    garbage = np.random.default_rng(5).normal(size=(10, 3)) * 100
    src2 = np.concatenate([cloud, garbage])
    dst2 = np.concatenate([dst, -garbage])
    w = np.r_[np.ones(40), np.zeros(10)]
    for fit in (rigid_fit, similarity_fit, affine_fit):
        a = fit(cloud, dst)
        b = fit(src2, dst2, w)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=1e-10)


def test_integer_weights_equal_repeated_points(cloud):
    rng = np.random.default_rng(6)
    dst = cloud @ random_rotation(7).T + rng.normal(size=cloud.shape)
    w = rng.integers(1, 4, size=40)
    rep_s, rep_d = np.repeat(cloud, w, 0), np.repeat(dst, w, 0)
    for fit in (rigid_fit, similarity_fit, affine_fit):
        for x, y in zip(fit(cloud, dst, w), fit(rep_s, rep_d)):
            np.testing.assert_allclose(x, y, atol=1e-10)


def test_similarity_fit_recovers_scale(cloud):
    s, r, t = 1.7, random_rotation(8), np.array([0.5, 4.0, -2.0])
    dst = s * cloud @ r.T + t
    s_hat, r_hat, t_hat = similarity_fit(cloud, dst)
    assert s_hat == pytest.approx(s, abs=1e-10)
    np.testing.assert_allclose(r_hat, r, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    np.testing.assert_allclose(apply_transform(cloud, r_hat, t_hat, s_hat), dst, atol=1e-9)


def test_affine_fit_recovers_map(cloud):
    a = np.array([[1.2, 0.3, -0.1], [0.0, 0.8, 0.4], [0.2, -0.5, 1.5]])
    t = np.array([3.0, 1.0, -4.0])
    a_hat, t_hat = affine_fit(cloud, cloud @ a.T + t)
    np.testing.assert_allclose(a_hat, a, atol=1e-10)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)


def test_affine_fit_is_least_squares(cloud):
    rng = np.random.default_rng(9)
    dst = rng.normal(size=cloud.shape)
    w = rng.uniform(0.2, 2.0, size=40)
    a_hat, t_hat = affine_fit(cloud, dst, w)
    design = np.c_[cloud, np.ones(40)] * np.sqrt(w)[:, None]
    beta = np.linalg.lstsq(design, dst * np.sqrt(w)[:, None], rcond=None)[0]
    np.testing.assert_allclose(a_hat, beta[:3].T, atol=1e-10)
    np.testing.assert_allclose(t_hat, beta[3], atol=1e-10)


def test_apply_transform_numpy_and_torch_agree(cloud):
    r, t = random_rotation(10), np.array([1.0, 2.0, 3.0])
    ref = 2.0 * cloud @ r.T + t
    np.testing.assert_allclose(apply_transform(cloud, r, t, 2.0), ref, atol=1e-12)
    out = apply_transform(torch.tensor(cloud), torch.tensor(r), torch.tensor(t), 2.0)
    assert isinstance(out, torch.Tensor)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-12)


def test_fit_bad_input(cloud):
    with pytest.raises(ValueError, match="same shape"):
        rigid_fit(cloud, cloud[:-1])
    bad = cloud.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="dst: contains NaN"):
        rigid_fit(cloud, bad)
    with pytest.raises(ValueError, match="non-negative"):
        rigid_fit(cloud, cloud, -np.ones(40))
    with pytest.raises(ValueError, match="all weights are zero"):
        similarity_fit(cloud, cloud, np.zeros(40))
    with pytest.raises(ValueError, match=r"weights: expected shape \(40,\)"):
        rigid_fit(cloud, cloud, np.ones(39))
    flat = cloud.copy()
    flat[:, 2] = 0.0
    with pytest.raises(ValueError, match="coplanar"):
        affine_fit(flat, flat)
    with pytest.raises(ValueError, match="coincide"):
        similarity_fit(np.ones((5, 3)), cloud[:5])


# ------------------------------------------------------------------------------ Procrustes


def test_procrustes_aligns_rotated_copies(cloud):
    rng = np.random.default_rng(11)
    copies = np.stack([cloud @ random_rotation(s).T + rng.normal(size=3) * 10 for s in range(5)])
    copies[0] = cloud
    res = procrustes_align(copies)
    assert res.converged
    np.testing.assert_allclose(res.aligned, np.broadcast_to(cloud, copies.shape), atol=1e-9)
    np.testing.assert_allclose(res.reference, cloud, atol=1e-9)


def test_procrustes_with_scale_and_noise(cloud):
    rng = np.random.default_rng(12)
    scales = np.array([1.0, 0.5, 2.0, 1.3])
    copies = np.stack([s * (cloud + rng.normal(scale=0.01, size=cloud.shape)) @ random_rotation(i).T
                       + rng.normal(size=3) for i, s in enumerate(scales)])
    res = procrustes_align(copies, scale=True)
    assert res.converged
    # the scales undo the copies' scales relative to the first
    np.testing.assert_allclose(res.s * scales, res.s[0] * scales[0], rtol=1e-3)
    spread = np.linalg.norm(res.aligned - res.aligned.mean(0), axis=-1).max()
    assert spread < 0.1
    # rigid-only cannot undo the scale
    rigid = procrustes_align(copies)
    assert np.linalg.norm(rigid.aligned - rigid.aligned.mean(0), axis=-1).max() > 5


def test_procrustes_to_a_given_reference(cloud):
    r = random_rotation(13)
    res = procrustes_align(np.stack([cloud @ r.T + 1.0, cloud]), reference=cloud)
    np.testing.assert_allclose(res.aligned[0], cloud, atol=1e-10)
    np.testing.assert_allclose(res.R[0], r.T, atol=1e-10)
    with pytest.raises(ValueError, match=r"reference: expected shape \(40, 3\)"):
        procrustes_align(cloud[None], reference=cloud[:-1])
    with pytest.raises(ValueError, match=r"verts: expected shape \(B, P, 3\)"):
        procrustes_align(cloud)


# ------------------------------------------------------------------------------ ICP


def _scan_of(verts, faces, r, t, n=800, n_out=40, noise=0.1, seed=0):
    """Points on the mesh, moved by the inverse of (r, t), with noise and outliers."""
    rng = np.random.default_rng(seed)
    on = sample_points(verts, faces, n, seed=seed)
    scan = (on - t) @ r + rng.normal(scale=noise, size=on.shape)  # r @ scan + t ~ on
    out = rng.uniform(scan.min(0), scan.max(0), size=(n_out, 3)) + np.array([0, 0, 30.0])
    return np.concatenate([scan, out])


def _errors(res, r, t):
    ang = np.degrees(Rotation.from_matrix(res.R @ r.T).magnitude())
    return ang, np.linalg.norm(res.t - t)


def test_icp_recovers_rigid_motion_of_face(ict):
    r = Rotation.from_rotvec([0.10, -0.05, 0.08]).as_matrix()  # ~7.8 degrees
    t = np.array([3.0, -2.0, 1.5])
    scan = _scan_of(ict.neutral, ict.faces, r, t)
    res = icp(scan, ict.neutral, ict.faces, point_to_plane=True, loss="huber")
    ang, dt = _errors(res, r, t)
    assert res.converged and res.iterations < 50
    assert ang < 0.05 and dt < 0.05
    tukey = icp(scan, ict.neutral, ict.faces, point_to_plane=True, loss="tukey")
    ang, dt = _errors(tukey, r, t)
    assert ang < 0.05 and dt < 0.05
    far = tukey.distances > 3.0  # outliers away from the surface (some fall near it)
    assert far[-40:].sum() >= 20 and not far[:-40].any()
    assert np.all(tukey.weights[far] == 0.0)  # they are rejected
    # a plain least-squares loss is pulled off by the outliers
    l2 = icp(scan, ict.neutral, ict.faces, point_to_plane=True, loss="l2", max_iters=30)
    assert _errors(l2, r, t)[1] > 10 * dt


def test_icp_point_to_point_and_scale(ict):
    r = Rotation.from_rotvec([0.03, 0.02, -0.04]).as_matrix()
    t = np.array([1.0, 1.0, -1.0])
    scan = _scan_of(ict.neutral, ict.faces, r, t, n=250, n_out=12, seed=1)
    res = icp(scan, ict.neutral, ict.faces, loss="huber", max_iters=200)
    ang, dt = _errors(res, r, t)
    assert res.s == 1.0
    assert ang < 0.1 and dt < 0.1
    scaled = icp(scan / 1.05, ict.neutral, ict.faces, loss="tukey", scale=True, max_iters=200)
    assert scaled.s == pytest.approx(1.05, abs=2e-3)


def test_icp_noise_free_is_exact_on_a_bumpy_surface():
    xs, ys = np.meshgrid(np.linspace(-1, 1, 25), np.linspace(-1, 1, 25))
    z = 0.3 * np.sin(3 * xs) * np.cos(2 * ys) + 0.2 * xs**2
    v = np.stack([xs.ravel(), ys.ravel(), z.ravel()], 1) * 50
    faces = []
    for j in range(24):
        for i in range(24):
            a, b, c, d = i + 25 * j, i + 1 + 25 * j, i + 26 + 25 * j, i + 25 + 25 * j
            faces += [(a, b, c), (a, c, d)]
    f = np.array(faces)
    r = Rotation.from_rotvec([0.02, -0.03, 0.05]).as_matrix()
    t = np.array([0.5, -1.0, 0.8])
    inner = v[np.abs(v[:, :2]).max(1) < 35]  # away from the border
    scan = (inner - t) @ r
    res = icp(scan, v, f, point_to_plane=True, loss="l2", tol=1e-12, max_iters=100)
    ang, dt = _errors(res, r, t)
    assert ang < 1e-6 and dt < 1e-6
    assert res.rmse < 1e-6


def test_icp_bad_input(sphere_mesh):
    v, f = sphere_mesh
    with pytest.raises(ValueError, match="loss: expected one of"):
        icp(v, v, f, loss="cauchy")
    with pytest.raises(ValueError, match="delta: expected a positive"):
        icp(v, v, f, delta=-1.0)
    with pytest.raises(ValueError, match="point-to-point"):
        icp(v, v, f, scale=True, point_to_plane=True)
    with pytest.raises(ValueError, match=r"points: expected shape \(P, 3\)"):
        icp(v[:, :2], v, f)
    with pytest.raises(ValueError, match="out of range"):
        icp(v, v, f + len(v))
    with pytest.raises(ValueError, match="farther than delta"):
        icp(v + 100, v, f, loss="tukey", delta=1.0)
    with pytest.raises(TypeError, match="init"):
        icp(v, v, f, init="identity")
