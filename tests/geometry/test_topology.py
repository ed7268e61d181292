import numpy as np
import pytest

from facefactor.geometry import (
    boundary_edges,
    boundary_loops,
    boundary_vertices,
    check_faces,
    edges,
    isolated_vertices,
    vertex_degrees,
    vertex_faces,
    vertex_neighbors,
)


def _naive_edges(faces):
    out = set()
    for tri in faces.tolist():
        for k in range(3):
            a, b = tri[k], tri[(k + 1) % 3]
            out.add((min(a, b), max(a, b)))
    return sorted(out)


def test_edges_match_naive_loop(sphere_mesh, grid_mesh):
    for _, faces in (sphere_mesh, grid_mesh):
        e = edges(faces)
        assert e.dtype == np.int64 and e.shape[0] == 2
        assert [tuple(c) for c in e.T.tolist()] == _naive_edges(faces)


def test_sphere_euler_characteristic(sphere_mesh):
    verts, faces = sphere_mesh
    assert len(verts) - edges(faces).shape[1] + len(faces) == 2
    assert boundary_loops(faces) == []
    assert not boundary_vertices(faces).any()


def test_neighbors_degrees_faces_match_naive(grid_mesh):
    verts, faces = grid_mesh
    n = len(verts) + 2  # two isolated vertices at the end
    nb = vertex_neighbors(faces, n)
    deg = vertex_degrees(faces, n)
    vf = vertex_faces(faces, n)
    assert len(nb) == n and len(vf) == n
    for i in range(n):
        want = sorted({v for tri in faces.tolist() if i in tri for v in tri if v != i})
        assert nb[i].tolist() == want
        assert deg[i] == len(want)
        assert vf[i].tolist() == [k for k, tri in enumerate(faces.tolist()) if i in tri]
    assert isolated_vertices(faces, n).tolist() == [n - 2, n - 1]


def test_boundary_loop_of_grid(grid_mesh):
    verts, faces = grid_mesh
    loops = boundary_loops(faces)
    assert len(loops) == 1
    loop = loops[0]
    # the outer ring of a 6 x 5 grid, counter-clockwise from vertex 0
    ring = [0, 1, 2, 3, 4, 5, 11, 17, 23, 29, 28, 27, 26, 25, 24, 18, 12, 6]
    assert loop.tolist() == ring
    be = boundary_edges(faces)
    assert be.shape == (2, len(ring))
    # consecutive loop vertices are boundary edges
    pairs = {tuple(c) for c in be.T.tolist()}
    assert all((a, b) in pairs for a, b in zip(ring, ring[1:] + ring[:1]))


def test_boundary_loops_with_a_hole(grid_mesh):
    verts, faces = grid_mesh
    # remove the two triangles of one interior cell -> a second loop around the hole
    keep = [k for k, tri in enumerate(faces.tolist()) if not set(tri) <= {7, 8, 13, 14}]
    loops = boundary_loops(faces[keep])
    assert len(loops) == 2
    assert sorted(loops[1].tolist()) == [7, 8, 13, 14]
    assert loops[1][0] == 7


def test_ict_boundary(ict):
    loops = boundary_loops(ict.faces)
    # outer rim, two eyes and the mouth
    assert len(loops) == 4
    assert isolated_vertices(ict.faces, len(ict.neutral)).size == 0


def test_bad_faces_rejected():
    with pytest.raises(ValueError, match=r"shape \(F, 3\)"):
        check_faces(np.zeros((4, 4), dtype=np.int64))
    with pytest.raises(TypeError, match="integer faces"):
        edges(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="negative vertex index"):
        edges(np.array([[0, 1, -1]]))
    with pytest.raises(ValueError, match="out of range for 3 vertices"):
        vertex_degrees(np.array([[0, 1, 3]]), 3)
    with pytest.raises(ValueError, match="repeats a vertex"):
        edges(np.array([[0, 1, 2], [2, 2, 1]]))


def test_empty_faces():
    f = np.zeros((0, 3), dtype=np.int64)
    assert edges(f).shape == (2, 0)
    assert boundary_loops(f) == []
    assert vertex_degrees(f, 3).tolist() == [0, 0, 0]
