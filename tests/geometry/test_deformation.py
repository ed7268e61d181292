import math

import numpy as np
import pytest
import torch

from facefactor.geometry import (
    DeformationGradients,
    deformation_gradients,
    polar_decomposition,
    polar_decomposition_torch,
    rotation_exp,
    rotation_exp_torch,
    rotation_log,
    rotation_log_torch,
    vertex_normals,
)


def _rot(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    return rotation_exp(axis / np.linalg.norm(axis) * angle)


def _naive_weights(verts, faces, kind):
    w = {}
    for tri in faces.tolist():
        for k in range(3):
            o, a, b = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            u, v = verts[a] - verts[o], verts[b] - verts[o]
            ang = np.arccos(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v))
            key = (min(a, b), max(a, b))
            w[key] = w.get(key, 0.0) + 0.5 / np.tan(ang)
    if kind == "cotangent_clamped":
        floor = 0.05 * np.mean(np.abs(list(w.values())))
        w = {k: max(x, floor) for k, x in w.items()}
    elif kind == "uniform":
        w = {k: 1.0 for k in w}
    return w


def _naive_gradients(ref, faces, verts, kind="cotangent_clamped", normal_weight=1.0):
    """Per-vertex least squares with np.linalg.lstsq over the one-ring plus the normal row."""
    w = _naive_weights(ref, faces, kind)

    def nu(p):
        n = np.zeros_like(p)
        for tri in faces.tolist():
            c = np.cross(p[tri[1]] - p[tri[0]], p[tri[2]] - p[tri[0]])
            for v in tri:
                n[v] += c
        length = np.sqrt(np.linalg.norm(n, axis=1))
        return n / length[:, None]

    nu_ref, nu_def = nu(ref), nu(verts)
    out = np.zeros((len(ref), 3, 3))
    for i in range(len(ref)):
        rows, rhs = [], []
        for (a, b), c in w.items():
            if i in (a, b):
                j = b if a == i else a
                rows.append(np.sqrt(c) * (ref[i] - ref[j]))
                rhs.append(np.sqrt(c) * (verts[i] - verts[j]))
        rows.append(np.sqrt(normal_weight) * nu_ref[i])
        rhs.append(np.sqrt(normal_weight) * nu_def[i])
        tt, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)  # rows @ T^T = rhs
        out[i] = tt.T
    return out


def _bumpy(sphere_mesh, seed=0):
    verts, faces = sphere_mesh
    rng = np.random.default_rng(seed)
    return verts * (1 + 0.05 * rng.normal(size=(len(verts), 1))), faces


@pytest.mark.parametrize("kind", ["cotangent_clamped", "cotangent", "uniform"])
def test_gradients_match_naive_least_squares(sphere_mesh, grid_mesh, kind):
    ref, faces = _bumpy(sphere_mesh)
    rng = np.random.default_rng(1)
    deformed = ref @ rng.normal(size=(3, 3)).T * 0.3 + ref + 0.02 * rng.normal(size=ref.shape)
    got = deformation_gradients(ref, faces, deformed, weights=kind)
    np.testing.assert_allclose(got, _naive_gradients(ref, faces, deformed, kind), atol=1e-9)
    # a flat grid (planar one-rings: the normal term makes the problem well posed)
    gv, gf = grid_mesh
    gd = gv + 0.1 * rng.normal(size=gv.shape)
    np.testing.assert_allclose(deformation_gradients(gv, gf, gd, weights=kind),
                               _naive_gradients(gv, gf, gd, kind), atol=1e-9)


def test_rigid_motion_and_scaling_are_exact(sphere_mesh, grid_mesh):
    rot = _rot([1, 2, 3], 2.5)
    for ref, faces in (_bumpy(sphere_mesh), grid_mesh):
        moved = ref @ rot.T + np.array([10.0, -3.0, 7.0])
        t = deformation_gradients(ref, faces, moved)
        np.testing.assert_allclose(t, np.broadcast_to(rot, t.shape), atol=1e-12)
        r, s = polar_decomposition(t)
        np.testing.assert_allclose(r, np.broadcast_to(rot, r.shape), atol=1e-12)
        np.testing.assert_allclose(s, np.broadcast_to(np.eye(3), s.shape), atol=1e-12)
        scaled = 1.7 * moved
        r, s = polar_decomposition(deformation_gradients(ref, faces, scaled))
        np.testing.assert_allclose(s, np.broadcast_to(1.7 * np.eye(3), s.shape), atol=1e-12)
        np.testing.assert_allclose(r, np.broadcast_to(rot, r.shape), atol=1e-12)


def test_batched_equals_per_item_and_float32(sphere_mesh):
    ref, faces = _bumpy(sphere_mesh)
    rng = np.random.default_rng(2)
    batch = ref[None] + 0.05 * rng.normal(size=(4,) + ref.shape)
    op = DeformationGradients(ref, faces)
    t = op(batch)
    assert t.shape == (4, len(ref), 3, 3) and t.dtype == np.float64
    for k in range(4):
        np.testing.assert_allclose(t[k], op(batch[k]), atol=1e-13)
    t32 = op(batch.astype(np.float32))
    assert t32.dtype == np.float64
    np.testing.assert_allclose(t32, t, atol=1e-4)


def test_polar_decomposition_matches_svd():
    rng = np.random.default_rng(3)
    mats = np.concatenate([
        rng.normal(size=(500, 3, 3)),  # generic, about half with det < 0
        rotation_exp(rng.normal(size=(100, 3))) @ (np.eye(3) + 1e-9 * rng.normal(size=(100, 3, 3))),
        rotation_exp(rng.normal(size=(50, 3))) * 3.0,  # repeated singular values
        np.broadcast_to(np.diag([1.0, 1.0, 1e-7]), (5, 3, 3)),  # nearly singular
        np.zeros((2, 3, 3)),  # singular
    ])
    r, s = polar_decomposition(mats)
    np.testing.assert_allclose(r @ s, mats, atol=1e-10)
    np.testing.assert_allclose(np.swapaxes(r, -1, -2) @ r, np.broadcast_to(np.eye(3), r.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-10)
    np.testing.assert_allclose(s, np.swapaxes(s, -1, -2), atol=1e-12)
    for k in range(len(mats)):  # the naive reference: one SVD per matrix
        u, sig, vt = np.linalg.svd(mats[k])
        if np.linalg.det(u @ vt) < 0:
            u[:, 2] *= -1
            sig[2] *= -1
        if abs(sig[1] - abs(sig[2])) > 1e-6 and sig[1] > 1e-6:  # R unique
            np.testing.assert_allclose(r[k], u @ vt, atol=1e-8)
        np.testing.assert_allclose(s[k], vt.T @ np.diag(sig) @ vt, atol=1e-8)
    assert polar_decomposition(np.eye(3))[0].shape == (3, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        polar_decomposition(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        polar_decomposition(np.full((3, 3), np.nan))


def test_rotation_log_exp_round_trip_including_near_zero_and_pi():
    rng = np.random.default_rng(4)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 100), np.full(100, 1e-9), np.full(100, np.pi - 1e-7),
                             rng.uniform(np.pi - 1e-3, np.pi, 100)])
    w = axes * angles[:, None]
    rot = rotation_exp(w)
    np.testing.assert_allclose(np.swapaxes(rot, -1, -2) @ rot, np.broadcast_to(np.eye(3), rot.shape), atol=1e-14)
    np.testing.assert_allclose(rotation_log(rot), w, atol=1e-9)
    # naive: exp by the matrix exponential series, log angle by arccos
    for k in (0, 150, 250):
        kx = np.array([[0, -w[k, 2], w[k, 1]], [w[k, 2], 0, -w[k, 0]], [-w[k, 1], w[k, 0], 0]])
        series = sum(np.linalg.matrix_power(kx, n) / math.factorial(n) for n in range(40))
        np.testing.assert_allclose(rot[k], series, atol=1e-12)
    assert np.all(rotation_log(np.eye(3)) == 0)
    w_pi = rotation_log(np.diag([1.0, -1.0, -1.0]))  # exactly pi about x: either sign
    np.testing.assert_allclose(np.abs(w_pi), [np.pi, 0, 0], atol=1e-12)


def test_torch_versions_match_numpy():
    rng = np.random.default_rng(5)
    mats = rotation_exp(rng.normal(size=(50, 3))) @ (np.eye(3) + 0.3 * rng.normal(size=(50, 3, 3)))
    r, s = polar_decomposition(mats)
    rt, st = polar_decomposition_torch(torch.from_numpy(mats))
    np.testing.assert_allclose(rt.numpy(), r, atol=1e-10)
    np.testing.assert_allclose(st.numpy(), s, atol=1e-10)
    w = rotation_log(r)
    np.testing.assert_allclose(rotation_log_torch(torch.from_numpy(r)).numpy(), w, atol=1e-10)
    np.testing.assert_allclose(rotation_exp_torch(torch.from_numpy(w)).numpy(), r, atol=1e-12)
    # finite gradients at the identity (the series branches)
    x = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    rotation_log_torch(rotation_exp_torch(x)).sum().backward()
    np.testing.assert_allclose(x.grad.numpy(), 1.0)
    m = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1).requires_grad_(True)
    rr, ss = polar_decomposition_torch(m)
    (rr.sum() + ss.sum()).backward()
    assert torch.isfinite(m.grad).all()


def test_torch_gradcheck_of_rotation_and_polar():
    rng = np.random.default_rng(6)
    w = torch.from_numpy(rng.normal(size=(3, 3))).requires_grad_(True)
    assert torch.autograd.gradcheck(rotation_exp_torch, (w,))
    assert torch.autograd.gradcheck(lambda x: rotation_log_torch(rotation_exp_torch(x)), (w,))
    m = torch.from_numpy(np.eye(3) + 0.3 * rng.normal(size=(1, 3, 3))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: polar_decomposition_torch(x), (m,))


def test_degenerate_and_isolated_vertices(sphere_mesh):
    verts, faces = sphere_mesh
    with pytest.raises(ValueError, match="isolated vertices .* first 162"):
        DeformationGradients(np.vstack([verts, [[0, 0, 5.0]]]), faces)
    # a zero-area (needle) triangle inside a mesh is handled: weights clipped, rigid motion exact
    gv = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0], [1, -1, 0]])
    gf = np.array([[0, 1, 3], [1, 2, 3], [0, 4, 1], [1, 4, 2], [0, 2, 1]])
    gv = gv + np.array([[0, 0, 0], [0, 0, 0.1], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    rot = _rot([0, 1, 1], 0.7)
    t = deformation_gradients(gv, gf[:4], gv @ rot.T)
    np.testing.assert_allclose(t, np.broadcast_to(rot, t.shape), atol=1e-12)
    # a vertex whose only triangle has zero area has no usable one-ring: rejected, named
    bad = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0]])
    bad_faces = np.array([[0, 1, 2], [1, 3, 4]])
    with pytest.raises(ValueError, match="singular, first vertex 3"):
        DeformationGradients(bad, bad_faces)
    with pytest.raises(ValueError, match="weights in"):
        DeformationGradients(verts, faces, weights="mean_value")
    op = DeformationGradients(verts, faces)
    with pytest.raises(ValueError, match="V=162"):
        op(verts[:10])


def test_vertex_normals(sphere_mesh):
    verts, faces = sphere_mesh
    n = vertex_normals(verts, faces)
    cos = np.sum(n * verts, axis=1) / np.linalg.norm(verts, axis=1)
    assert cos.min() > 0.99
    nb = vertex_normals(np.stack([verts, 2 * verts]), faces, normalize=False)
    np.testing.assert_allclose(nb[1], 4 * nb[0], rtol=1e-12)
