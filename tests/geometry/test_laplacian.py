import numpy as np
import pytest
import torch

from facefactor.geometry import (
    adjacency_matrix,
    chebyshev_laplacian,
    cotangent_laplacian,
    cotangents,
    mass_matrix,
    normalized_laplacian,
    to_torch_sparse,
    uniform_laplacian,
)


def _naive_cot_laplacian(verts, faces):
    n = len(verts)
    lap = np.zeros((n, n))
    for tri in faces.tolist():
        for k in range(3):
            o, a, b = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            u, w = verts[a] - verts[o], verts[b] - verts[o]
            ang = np.arccos(np.dot(u, w) / np.linalg.norm(u) / np.linalg.norm(w))
            c = 0.5 / np.tan(ang)
            lap[a, b] -= c
            lap[b, a] -= c
            lap[a, a] += c
            lap[b, b] += c
    return lap


def _jittered_grid(grid_mesh, seed=0):
    verts, faces = grid_mesh
    rng = np.random.default_rng(seed)
    v = verts.copy()
    v[:, :2] += rng.uniform(-0.3, 0.3, size=(len(v), 2))
    return v, faces


def test_uniform_laplacian_matches_naive(sphere_mesh):
    verts, faces = sphere_mesh
    n = len(verts)
    want = np.zeros((n, n))
    for tri in faces.tolist():
        for k in range(3):
            a, b = tri[k], tri[(k + 1) % 3]
            want[a, b] = want[b, a] = -1
    want[np.arange(n), np.arange(n)] = -want.sum(axis=1)
    lap = uniform_laplacian(faces, n)
    np.testing.assert_array_equal(lap.toarray(), want)
    np.testing.assert_array_equal(adjacency_matrix(faces, n).toarray(), -want * (1 - np.eye(n)))


def test_cotangent_laplacian_matches_naive(sphere_mesh, grid_mesh):
    for verts, faces in (sphere_mesh, _jittered_grid(grid_mesh)):
        lap = cotangent_laplacian(verts, faces)
        np.testing.assert_allclose(lap.toarray(), _naive_cot_laplacian(verts, faces), atol=1e-12)
        assert abs(lap - lap.T).max() == 0
        ev = np.linalg.eigvalsh(lap.toarray())
        assert ev.min() > -1e-10  # positive semi-definite convention


def test_cotangent_laplacian_annihilates_linear_functions_on_flat_grid(grid_mesh):
    verts, faces = _jittered_grid(grid_mesh, seed=3)
    lap = cotangent_laplacian(verts, faces)
    interior = np.ones(len(verts), dtype=bool)
    interior[[0, 1, 2, 3, 4, 5, 11, 17, 23, 29, 28, 27, 26, 25, 24, 18, 12, 6]] = False
    f = 2.0 * verts[:, 0] - 3.0 * verts[:, 1] + 5.0
    np.testing.assert_allclose((lap @ f)[interior], 0.0, atol=1e-12)
    assert np.abs(lap @ f)[~interior].max() > 1e-3  # not trivially zero on the boundary
    np.testing.assert_allclose(lap @ np.ones(len(verts)), 0.0, atol=1e-12)


def test_sphere_cotangent_laplacian_of_coordinates_points_along_normals(sphere_mesh):
    verts, faces = sphere_mesh
    lap = cotangent_laplacian(verts, faces)
    m = mass_matrix(verts, faces, "voronoi").diagonal()
    hn = (lap @ verts) / m[:, None]  # mean curvature normal 2H n with H = 1 on the unit sphere
    cos = np.sum(hn * verts, axis=1) / np.linalg.norm(hn, axis=1)
    assert cos.min() > 0.999
    np.testing.assert_allclose(np.linalg.norm(hn, axis=1), 2.0, rtol=0.05)


def test_obtuse_triangle_gives_negative_weight_and_clamp():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 0.1, 0], [0.5, -0.1, 0]])
    faces = np.array([[0, 1, 2], [1, 0, 3]])
    lap = cotangent_laplacian(verts, faces)
    assert lap[0, 1] > 0  # w_01 < 0: both opposite angles are obtuse
    lap_pos = cotangent_laplacian(verts, faces, nonnegative=True)
    assert lap_pos[0, 1] == 0 and (lap_pos.toarray() - np.diag(lap_pos.diagonal()) <= 0).all()


def test_degenerate_triangle_is_clipped():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 1, 0]])  # triangle 0,1,2 is a line
    faces = np.array([[0, 1, 3], [1, 2, 3], [0, 2, 1]])
    cot = cotangents(verts, faces, cot_max=1e3)
    assert np.isfinite(cot).all()
    np.testing.assert_allclose(cot[2], [1e3, 1e3, -1e3])
    assert np.isfinite(cotangent_laplacian(verts, faces).toarray()).all()
    m = mass_matrix(verts, faces, "voronoi").diagonal()
    np.testing.assert_allclose(m.sum(), 1.0)  # zero-area triangle adds nothing


def test_mass_matrices(sphere_mesh, grid_mesh):
    for verts, faces in (sphere_mesh, _jittered_grid(grid_mesh)):
        p = verts[faces]
        area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        want = np.zeros(len(verts))
        for k, tri in enumerate(faces.tolist()):
            for v in tri:
                want[v] += area[k] / 3
        mb = mass_matrix(verts, faces)
        np.testing.assert_allclose(mb.diagonal(), want, rtol=1e-12)
        mv = mass_matrix(verts, faces, kind="voronoi")
        np.testing.assert_allclose(mv.diagonal().sum(), area.sum(), rtol=1e-12)
        assert (mv.diagonal() > 0).all()
        assert mv.nnz == len(verts)
    # a right triangle: the Voronoi region splits it as 1/4, 3/8, 3/8 with the right angle at 0
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    mv = mass_matrix(verts, np.array([[0, 1, 2]]), kind="voronoi").diagonal()
    np.testing.assert_allclose(mv, [0.25, 0.125, 0.125])
    with pytest.raises(ValueError, match="kind 'barycentric' or 'voronoi'"):
        mass_matrix(verts, np.array([[0, 1, 2]]), kind="cotan")


def test_normalized_and_chebyshev_laplacian(sphere_mesh, ict):
    _, faces = sphere_mesh
    n = faces.max() + 1
    a = adjacency_matrix(faces, n).toarray()
    d = a.sum(axis=1)
    want = np.eye(n) - a / np.sqrt(d[:, None] * d[None, :])
    np.testing.assert_allclose(normalized_laplacian(faces, n).toarray(), want, atol=1e-15)
    scaled, lmax = chebyshev_laplacian(faces, n)
    np.testing.assert_allclose(lmax, np.linalg.eigvalsh(want)[-1], rtol=1e-10)
    ev = np.linalg.eigvalsh(scaled.toarray())
    np.testing.assert_allclose([ev[0], ev[-1]], [-1.0, 1.0], atol=1e-8)
    scaled2, l2 = chebyshev_laplacian(faces, n, lambda_max=2.0)
    assert l2 == 2.0
    np.testing.assert_allclose(scaled2.toarray(), want - np.eye(n), atol=1e-15)
    # the Lanczos path on a real mesh agrees with a power-iteration bound
    big, lbig = chebyshev_laplacian(ict.faces, len(ict.neutral))
    x = np.random.default_rng(0).normal(size=len(ict.neutral))
    lap = normalized_laplacian(ict.faces, len(ict.neutral))
    for _ in range(50):
        x = lap @ x
        x /= np.linalg.norm(x)
    assert x @ (lap @ x) <= lbig + 1e-9 and lbig < 2.0 and lbig > 1.0
    with pytest.raises(ValueError, match="positive lambda_max"):
        chebyshev_laplacian(faces, n, lambda_max=0.0)


def test_isolated_vertex_rows():
    faces = np.array([[0, 1, 2]])
    assert uniform_laplacian(faces, 4).toarray()[3].tolist() == [0, 0, 0, 0]
    nl = normalized_laplacian(faces, 4).toarray()
    assert nl[3].tolist() == [0, 0, 0, 1]


def test_to_torch_sparse(sphere_mesh):
    verts, faces = sphere_mesh
    lap = cotangent_laplacian(verts, faces)
    x = np.random.default_rng(1).normal(size=(len(verts), 3))
    t = to_torch_sparse(lap)
    assert t.dtype == torch.float64 and t.is_coalesced() and t.shape == lap.shape
    np.testing.assert_allclose(torch.sparse.mm(t, torch.from_numpy(x)).numpy(), lap @ x, atol=1e-12)
    t32 = to_torch_sparse(lap, dtype=torch.float32, layout="csr")
    assert t32.layout == torch.sparse_csr and t32.dtype == torch.float32
    np.testing.assert_allclose((t32 @ torch.from_numpy(x).float()).numpy(), lap @ x, atol=1e-4)
    with pytest.raises(TypeError, match="scipy.sparse"):
        to_torch_sparse(lap.toarray())
    with pytest.raises(ValueError, match="layout"):
        to_torch_sparse(lap, layout="bsr")


def test_float32_input_promoted(grid_mesh):
    verts, faces = grid_mesh
    l32 = cotangent_laplacian(verts.astype(np.float32), faces)
    assert l32.dtype == np.float64
    with pytest.raises(ValueError, match=r"shape \(V, 3\)"):
        cotangent_laplacian(verts[:, :2], faces)
    with pytest.raises(ValueError, match="out of range"):
        cotangent_laplacian(verts[:10], faces)
