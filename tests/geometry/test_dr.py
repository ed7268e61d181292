import numpy as np
import pytest
import torch

from facefactor.geometry import (
    IDENTITY_FEATURE,
    DRSolver,
    dr_features,
    dr_features_torch,
    dr_to_vertices,
    dr_to_vertices_torch,
    edges,
    polar_decomposition,
    rotation_exp,
    rotation_log,
)
from facefactor.geometry.deformation import deformation_gradients


def _rot(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    return rotation_exp(axis / np.linalg.norm(axis) * angle)


def _bumpy(sphere_mesh, seed=0):
    verts, faces = sphere_mesh
    rng = np.random.default_rng(seed)
    return verts * (1 + 0.05 * rng.normal(size=(len(verts), 1))), faces


def _strip(nx=41, ny=4):
    xs, ys = np.meshgrid(np.arange(nx, dtype=np.float64), np.arange(ny, dtype=np.float64))
    verts = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=1)
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = i + nx * j, i + 1 + nx * j, i + 1 + nx * (j + 1), i + nx * (j + 1)
            faces += [(a, b, c), (a, c, d)] if (i + j) % 2 == 0 else [(a, b, d), (b, c, d)]
    return verts, np.asarray(faces, dtype=np.int64)


def _bend(verts, total_angle):
    """Bend the strip along x into a circular arc of ``total_angle`` (isometric)."""
    length = verts[:, 0].max()
    r = length / total_angle
    phi = verts[:, 0] / r
    return np.stack([r * np.sin(phi), verts[:, 1], r * (1 - np.cos(phi))], axis=1)


def test_features_of_reference_and_rigid_motion(sphere_mesh):
    ref, faces = _bumpy(sphere_mesh)
    solver = DRSolver(ref, faces)
    np.testing.assert_allclose(solver.features(ref), np.broadcast_to(IDENTITY_FEATURE, (len(ref), 9)),
                               atol=1e-12)
    rot = _rot([1, -2, 0.5], 1.2)
    moved = 2.0 * ref @ rot.T + np.array([5.0, 1.0, -2.0])
    feats = solver.features(moved)
    np.testing.assert_allclose(feats[:, :3], np.broadcast_to(rotation_log(rot), (len(ref), 3)), atol=1e-12)
    np.testing.assert_allclose(feats[:, 3:], np.broadcast_to(2.0 * IDENTITY_FEATURE[3:], (len(ref), 6)),
                               atol=1e-12)
    back = solver.vertices(feats, centroid=moved.mean(0))
    np.testing.assert_allclose(back, moved, atol=1e-10)
    # default translation: the reference's centroid
    np.testing.assert_allclose(solver.vertices(feats).mean(0), ref.mean(0), atol=1e-12)


def test_features_decompose_the_gradients(sphere_mesh):
    ref, faces = _bumpy(sphere_mesh)
    rng = np.random.default_rng(1)
    deformed = ref + 0.1 * rng.normal(size=ref.shape)
    feats = dr_features(ref, faces, deformed)
    t = deformation_gradients(ref, faces, deformed)
    r, s = polar_decomposition(t)
    np.testing.assert_allclose(feats[:, :3], rotation_log(r), atol=1e-10)
    iu = np.triu_indices(3)
    np.testing.assert_allclose(feats[:, 3:], s[:, iu[0], iu[1]], atol=1e-10)


@pytest.mark.parametrize("inverse,gao_weight,tol", [("consistent", 0.0, 1e-9), ("consistent", 1.0, 5e-3),
                                                    ("gao", 1.0, 2e-2)])
def test_round_trip(sphere_mesh, inverse, gao_weight, tol):
    ref, faces = _bumpy(sphere_mesh)
    rng = np.random.default_rng(2)
    smooth = np.stack([np.sin(2 * ref[:, 0]), np.cos(3 * ref[:, 1]), ref[:, 2] ** 2], axis=1)
    deformed = np.stack([ref + 0.1 * smooth, ref * 1.2 + 0.05 * smooth[:, ::-1]])
    solver = DRSolver(ref, faces, inverse=inverse, gao_weight=gao_weight)
    back = solver.vertices(solver.features(deformed), centroid=deformed.mean(1))
    err = np.linalg.norm(back - deformed, axis=-1).mean()
    assert err < tol
    if inverse == "gao":
        assert err > 1e-6  # the averaged-gradient solve is not exact


def test_batched_equals_per_item(sphere_mesh):
    ref, faces = _bumpy(sphere_mesh)
    rng = np.random.default_rng(3)
    batch = ref[None] + 0.05 * rng.normal(size=(3,) + ref.shape)
    solver = DRSolver(ref, faces)
    feats = solver.features(batch)
    assert feats.shape == (3, len(ref), 9) and feats.dtype == np.float64
    verts = solver.vertices(feats)
    for k in range(3):
        np.testing.assert_allclose(feats[k], solver.features(batch[k]), atol=1e-13)
        np.testing.assert_allclose(verts[k], solver.vertices(feats[k]), atol=1e-11)
    np.testing.assert_allclose(dr_to_vertices(ref, faces, feats), verts, atol=1e-11)
    f32 = solver.features(batch.astype(np.float32))
    assert f32.dtype == np.float64
    np.testing.assert_allclose(f32, feats, atol=1e-4)


def test_branch_consistency_on_a_bent_strip():
    ref, faces = _strip()
    bent = _bend(ref, np.radians(300))
    solver = DRSolver(ref, faces)
    feats = solver.features(bent)
    e = edges(faces)
    jump = np.linalg.norm(feats[e[0], :3] - feats[e[1], :3], axis=1)
    assert jump.max() < 0.5  # continuous across theta = pi
    assert feats[:, 1].min() < -np.radians(290)  # angles past pi on the lifted branch
    raw = solver.features(bent, consistent=False)
    assert np.linalg.norm(raw[e[0], :3] - raw[e[1], :3], axis=1).max() > 5.0
    # halfway between the flat reference and the bent strip: the strip bent by 150 degrees
    half = 0.5 * (solver.features(ref) + feats)
    want = _bend(ref, np.radians(150))
    err = np.linalg.norm(solver.vertices(half, centroid=want.mean(0)) - want, axis=1).mean()
    half_raw = 0.5 * (solver.features(ref) + raw)
    err_raw = np.linalg.norm(solver.vertices(half_raw, centroid=want.mean(0)) - want, axis=1).mean()
    assert err < 0.05 and err_raw > 10 * err


def test_interpolating_large_rotations_stays_rigid(sphere_mesh):
    ref, faces = _bumpy(sphere_mesh)
    solver = DRSolver(ref, faces)
    axis = np.array([0.3, -1.0, 0.4])
    m170 = ref @ _rot(axis, np.radians(170)).T
    m190 = ref @ _rot(axis, np.radians(190)).T
    f170 = solver.features(m170)
    f190 = solver.features(m190, align_to=f170)
    np.testing.assert_allclose(np.linalg.norm(f190[:, :3], axis=1), np.radians(190), atol=1e-9)
    for t in (0.25, 0.5, 0.75):
        mid = solver.vertices((1 - t) * f170 + t * f190)
        want = ref @ _rot(axis, np.radians(170 + 20 * t)).T
        np.testing.assert_allclose(mid, want - want.mean(0) + ref.mean(0), atol=1e-9)
    # without align_to, 190 degrees comes back as 170 about the flipped axis; the halfway mesh is
    # then the unrotated one, still rigid
    f190_raw = solver.features(m190)
    np.testing.assert_allclose(np.linalg.norm(f190_raw[:, :3], axis=1), np.radians(170), atol=1e-9)
    np.testing.assert_allclose(solver.vertices(0.5 * (f170 + f190_raw)), ref, atol=1e-9)


def test_ict_round_trip(ict):
    solver = DRSolver(ict.neutral, ict.faces)
    ex = ict.expressions()
    back = solver.vertices(solver.features(ex), centroid=ex.mean(1))
    err = np.linalg.norm(back - ex, axis=-1)
    assert err.mean() < 0.01  # millimetres, the DR round-trip target
    exact = DRSolver(ict.neutral, ict.faces, gao_weight=0.0)
    sub = ex[[24, 0, 40]]
    back = exact.vertices(exact.features(sub), centroid=sub.mean(1))
    assert np.abs(back - sub).max() < 1e-6


def _small_mesh():
    v = np.array([[x, y, 0.1 * np.sin(x + 2 * y)] for y in range(4) for x in range(4)], dtype=np.float64)
    f = []
    for j in range(3):
        for i in range(3):
            a, b, c, d = i + 4 * j, i + 1 + 4 * j, i + 1 + 4 * (j + 1), i + 4 * (j + 1)
            f += [(a, b, c), (a, c, d)]
    return v, np.array(f, dtype=np.int64)


def test_torch_forward_and_inverse_match_numpy_and_gradcheck():
    ref, faces = _small_mesh()
    rng = np.random.default_rng(4)
    deformed = np.stack([ref + 0.1 * rng.normal(size=ref.shape), ref @ _rot([1, 1, 0], 0.5).T])
    solver = DRSolver(ref, faces)
    feats = solver.features(deformed)
    ft = dr_features_torch(solver, torch.from_numpy(deformed))
    np.testing.assert_allclose(ft.numpy(), feats, atol=1e-10)
    vt = dr_to_vertices_torch(solver, torch.from_numpy(feats))
    np.testing.assert_allclose(vt.numpy(), solver.vertices(feats), atol=1e-10)
    x = torch.from_numpy(deformed[:1]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: dr_features_torch(solver, v), (x,), fast_mode=True)
    tiny = DRSolver(ref[:8], np.array([[0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6]]))
    xt = torch.from_numpy(deformed[:1, :8]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: dr_features_torch(tiny, v), (xt,))  # full Jacobian
    f = torch.from_numpy(feats[:1]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: dr_to_vertices_torch(solver, q), (f,))
    s2 = DRSolver(ref, faces, inverse="gao")
    assert torch.autograd.gradcheck(lambda q: dr_to_vertices_torch(s2, q), (f,), fast_mode=True)
    # a vertex-space loss on top of DR outputs trains: gradients reach the features
    f2 = torch.from_numpy(feats).clone().requires_grad_(True)
    loss = (dr_to_vertices_torch(solver, f2) - torch.from_numpy(ref)).pow(2).sum()
    loss.backward()
    assert torch.isfinite(f2.grad).all() and f2.grad.abs().max() > 0


def test_bad_input(sphere_mesh):
    ref, faces = sphere_mesh
    solver = DRSolver(ref, faces)
    with pytest.raises(ValueError, match=r"DR features of shape \(B, 162, 9\)"):
        solver.vertices(np.zeros((2, 162, 8)))
    with pytest.raises(ValueError, match="non-finite"):
        solver.vertices(np.full((162, 9), np.nan))
    with pytest.raises(ValueError, match="V=162"):
        solver.features(ref[:100])
    with pytest.raises(ValueError, match="centroid of shape"):
        solver.vertices(solver.features(ref), centroid=np.zeros(2))
    with pytest.raises(ValueError, match="method 'consistent' or 'gao'"):
        DRSolver(ref, faces, inverse="exact")
    with pytest.raises(TypeError, match="torch.Tensor"):
        dr_to_vertices_torch(solver, np.zeros((1, 162, 9)))
    with pytest.raises(ValueError, match="isolated vertices"):
        DRSolver(np.vstack([ref, [[9.0, 9, 9]]]), faces)


def test_poisson_solver_from_gradients(sphere_mesh):
    from facefactor.geometry import PoissonSolver, deformation_gradients

    ref, faces = _bumpy(sphere_mesh)
    moved = ref @ _rot([0, 0, 1], 0.4).T * 1.1
    grads = deformation_gradients(ref, faces, moved)
    for method in ("consistent", "gao"):
        solver = PoissonSolver(ref, faces, method=method)
        np.testing.assert_allclose(solver.solve(grads, centroid=moved.mean(0)), moved, atol=1e-10)
        np.testing.assert_allclose(solver.solve(grads[None])[0].mean(0), ref.mean(0), atol=1e-12)
    with pytest.raises(ValueError, match=r"gradients of shape \(B, 162, 3, 3\)"):
        solver.solve(grads[:5])


@pytest.mark.parametrize("backend, tol", [("dense64", 1e-9), ("dense32", 1e-4)])
def test_dense_backends_match_the_sparse_solve(backend, tol):
    ref, faces = _small_mesh()
    rng = np.random.default_rng(7)
    deformed = ref + 0.05 * rng.normal(size=(3,) + ref.shape)
    sparse = DRSolver(ref, faces)
    dense = DRSolver(ref, faces, backend=backend)
    feats = sparse.features(deformed)
    np.testing.assert_allclose(dense.vertices(feats), sparse.vertices(feats), atol=tol)
    with pytest.raises(ValueError, match="expected backend one of"):
        DRSolver(ref, faces, backend="gpu")


def test_several_components_round_trip_and_keep_their_offsets(sphere_mesh):
    """A mesh of three spheres (a face and two eyeballs): each component rotates and deforms with
    its features and sits at its reference offset from the whole mesh's centroid."""
    import torch
    from scipy.spatial.transform import Rotation

    ref1, f1 = sphere_mesh
    n1 = len(ref1)
    ref = np.vstack([ref1 * 10.0, ref1 * 2.0 + [12.0, 4.0, 0.0], ref1 * 2.0 + [-12.0, 4.0, 0.0]])
    faces = np.vstack([f1, f1 + n1, f1 + 2 * n1])
    solver = DRSolver(ref, faces)
    assert solver.poisson.num_components == 3
    rot = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    deformed = ref.copy()
    deformed[:n1] = ref[:n1] * [1.1, 0.9, 1.0]  # the "face" squashed in place
    for k in (1, 2):  # each "eyeball" rotated about its own centre (centre unchanged)
        sl = slice(k * n1, (k + 1) * n1)
        c = ref[sl].mean(0)
        deformed[sl] = (ref[sl] - c) @ rot.T + c
    feats = solver.features(deformed)
    back = solver.vertices(feats)
    # (the default inverse is a regularised least squares, not exact; gao_weight=0 is exact on
    # irregular meshes but ill-posed on a regular icosphere, so it is not used here)
    np.testing.assert_allclose(back, deformed, atol=0.05)
    for k in range(3):  # every component's centroid where the reference puts it
        sl = slice(k * n1, (k + 1) * n1)
        np.testing.assert_allclose(back[sl].mean(0), ref[sl].mean(0), atol=1e-9)
    # the torch inverse agrees with numpy, and gradients flow
    ft = torch.tensor(feats[None], dtype=torch.float64, requires_grad=True)
    out = dr_to_vertices_torch(solver, ft)
    np.testing.assert_allclose(out.detach().numpy()[0], back, atol=1e-9)
    out.square().sum().backward()
    assert torch.isfinite(ft.grad).all()
    # large rotations of one component: branches stay consistent within each component
    big = ref.copy()
    sl = slice(n1, 2 * n1)
    c = ref[sl].mean(0)
    big[sl] = (ref[sl] - c) @ Rotation.from_rotvec([0.0, 0.0, 3.0]).as_matrix().T + c
    np.testing.assert_allclose(solver.vertices(solver.features(big)), big, atol=0.05)
    # the rotation moved that component by centimetres, so the round trip above is not trivial
    assert np.abs(big - ref).max() > 3.0
