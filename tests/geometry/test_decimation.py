"""Tests for facefactor.geometry.decimation: decimation and CoMA-style sampling matrices."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.geometry.decimation import decimate, mesh_hierarchy, sampling_matrices
from facefactor.geometry.sampling import closest_points_on_mesh
from facefactor.geometry import check_faces


def flat_grid(n=21):
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    faces = []
    for j in range(n - 1):
        for i in range(n - 1):
            a, b, c, d = i + n * j, i + 1 + n * j, i + 1 + n * (j + 1), i + n * (j + 1)
            faces += [(a, b, c), (a, c, d)]
    return v, np.array(faces, dtype=np.int64)


def _normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def test_decimate_keeps_a_subset_of_vertices(sphere_mesh):
    v, f = sphere_mesh
    vc, fc, kept = decimate(v, f, 42, return_index=True)
    assert abs(len(vc) - 42) <= 2
    np.testing.assert_array_equal(vc, v[kept])
    assert np.all(np.diff(kept) > 0)  # ordered by input index
    check_faces(fc, len(vc))  # valid, no repeated vertex
    assert len(np.unique(np.sort(fc, 1), axis=0)) == len(fc)
    assert np.array_equal(np.unique(fc), np.arange(len(vc)))  # every vertex used
    # orientation kept: outward normals on the sphere
    centre = vc[fc].mean(1)
    assert np.all(np.einsum("ij,ij->i", _normals(vc, fc), centre) > 0)
    # a closed surface stays closed: V - E + F = 2
    e = np.unique(np.sort(np.concatenate([fc[:, [0, 1]], fc[:, [1, 2]], fc[:, [2, 0]]]), 1), axis=0)
    assert len(vc) - len(e) + len(fc) == 2


def test_decimate_is_deterministic(sphere_mesh):
    v, f = sphere_mesh
    a = decimate(v, f, 60, return_index=True)
    b = decimate(v.copy(), f.copy(), 60, return_index=True)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_sampling_matrices_map_template_to_itself(sphere_mesh):
    v, f = sphere_mesh
    vc, fc = decimate(v, f, 50)
    down, up = sampling_matrices(v, f, vc, fc)
    assert down.shape == (len(vc), len(v)) and up.shape == (len(v), len(vc))
    np.testing.assert_array_equal(down @ v, vc)
    np.testing.assert_allclose((down @ up).toarray(), np.eye(len(vc)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(down.sum(1)).ravel(), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(up.sum(1)).ravel(), 1.0, atol=1e-12)
    assert up.min() >= 0 and np.diff(up.indptr).max() <= 3
    # the round trip moves each vertex onto the coarse surface: error = distance to it
    err = np.linalg.norm(up @ (down @ v) - v, axis=1)
    dist = closest_points_on_mesh(v, vc, fc).distance
    np.testing.assert_allclose(err, dist, atol=1e-12)
    # vertices on the unit sphere lie at most a sagitta 1 - sqrt(1 - rho^2) off the coarse
    # surface, rho the largest circumradius of a coarse triangle (all corners on the sphere)
    a, b, c = (np.linalg.norm(vc[fc[:, (k + 1) % 3]] - vc[fc[:, (k + 2) % 3]], axis=1)
               for k in range(3))
    rho = a * b * c / (2 * np.linalg.norm(_normals(vc, fc), axis=1))
    assert err.max() <= 1 - np.sqrt(1 - rho.max() ** 2) + 1e-12


def test_sampling_matrices_reproduce_a_flat_grid_exactly():
    v, f = flat_grid()
    vc, fc = decimate(v, f, 110, preserve_border=True)
    down, up = sampling_matrices(v, f, vc, fc)
    np.testing.assert_allclose(up @ (down @ v), v, atol=1e-10)
    # any affine function of the positions is reproduced too
    g = v @ np.array([[1.0, 2.0], [0.5, -1.0], [3.0, 0.0]]) + 7.0
    np.testing.assert_allclose(up @ (down @ g), g, atol=1e-9)


def test_sampling_matrices_project_down():
    v, f = flat_grid(11)  # the square [0, 10]^2
    vc = v[[0, 10, 120, 110]] + np.array([0.5, 0.0, 0.0])  # a shifted coarse square
    fc = np.array([[0, 1, 2], [0, 2, 3]])
    down, _ = sampling_matrices(v, f, vc, fc, down="project")
    # barycentric projection onto the fine surface: the closest point of the square
    np.testing.assert_allclose(down @ v, np.clip(vc, 0.0, 10.0), atol=1e-12)
    nearest, _ = sampling_matrices(v, f, vc, fc)
    # (0.5, 0, 0) is equidistant from fine vertices 0 and 1: the lower index wins
    np.testing.assert_array_equal(nearest[0].indices, [0])
    np.testing.assert_array_equal(nearest @ v, v[[0, 10, 120, 110]])


def test_mesh_hierarchy_on_ict_face(ict):
    h = mesh_hierarchy(ict.neutral, ict.faces, factors=(4, 4, 4, 4))
    assert len(h) == 5
    counts = h.num_vertices
    assert counts[0] == 6706
    for k in range(1, 5):
        assert abs(counts[k] - -(-counts[k - 1] // 4)) <= max(2, 0.02 * counts[k])
        lv, prev = h[k], h[k - 1]
        assert lv.down.shape == (counts[k], counts[k - 1])
        assert lv.up.shape == (counts[k - 1], counts[k])
        np.testing.assert_array_equal(lv.down @ prev.verts, lv.verts)
        np.testing.assert_array_equal(ict.neutral[lv.kept_in_input], lv.verts)
        np.testing.assert_allclose((lv.down @ lv.up).toarray(), np.eye(counts[k]), atol=1e-12)
    # the first level loses little: well under a millimetre on average
    err = np.linalg.norm(h[1].up @ (h[1].down @ ict.neutral) - ict.neutral, axis=1)
    assert err.mean() < 0.25
    assert len(h.down_matrices) == len(h.up_matrices) == 4
    # deterministic
    h2 = mesh_hierarchy(ict.neutral, ict.faces, factors=(4, 4, 4, 4))
    for a, b in zip(h.levels[1:], h2.levels[1:]):
        np.testing.assert_array_equal(a.faces, b.faces)
        assert (a.down != b.down).nnz == 0 and (a.up != b.up).nnz == 0


def test_mesh_hierarchy_factor_one_is_identity(sphere_mesh):
    v, f = sphere_mesh
    h = mesh_hierarchy(v, f, factors=(1, 3))
    np.testing.assert_array_equal(h[1].verts, v)
    assert (h[1].down != h[1].down.T).nnz == 0
    assert abs(h.num_vertices[2] - 54) <= 2


def test_decimation_bad_input(sphere_mesh):
    v, f = sphere_mesh
    with pytest.raises(ValueError, match=r"target_vertices: expected an integer in \[3, 162\)"):
        decimate(v, f, 162)
    with pytest.raises(ValueError, match="target_vertices"):
        decimate(v, f, 2)
    with pytest.raises(ValueError, match="out of range"):
        decimate(v, f + 1, 40)
    with pytest.raises(ValueError, match=r"factors\[1\]: expected an integer >= 1"):
        mesh_hierarchy(v, f, factors=(2, 0))
    with pytest.raises(ValueError, match=r"factors\[0\]=100: level 1 would have 2 vertices"):
        mesh_hierarchy(v, f, factors=(100,))
    with pytest.raises(ValueError, match="down: expected 'nearest' or 'project'"):
        sampling_matrices(v, f, v, f, down="mean")
    with pytest.raises(ValueError, match="faces_coarse"):
        sampling_matrices(v, f, v[:10], f)


def test_decimate_accepts_read_only_arrays(sphere_mesh):
    verts, faces = (np.array(a) for a in sphere_mesh)
    verts.setflags(write=False)
    faces.setflags(write=False)
    cv, cf = decimate(verts, faces, len(verts) // 4)
    assert 0 < len(cv) < len(verts) and cf.max() < len(cv)
