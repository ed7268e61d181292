"""Spiral sequences: exact answers on the octahedron and a regular lattice, boundaries, errors."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.geometry import one_ring_fans, spiral_sequences, vertex_neighbors

# vertices +x, -x, +y, -y, +z, -z; faces counter-clockwise seen from outside
OCTAHEDRON = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def _lattice(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A regular triangular lattice (every interior vertex has six neighbours), faces CCW in +z."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    xy = np.stack([i + 0.5 * j, j * np.sqrt(3) / 2], -1).reshape(-1, 2).astype(float)
    a = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return np.c_[xy, np.zeros(len(xy))], faces


def _bfs_rings(faces: np.ndarray, v: int, depth: int) -> list[set[int]]:
    nbrs = vertex_neighbors(faces)
    rings, seen = [{v}], {v}
    for _ in range(depth):
        nxt = {int(w) for u in rings[-1] for w in nbrs[u]} - seen
        seen |= nxt
        rings.append(nxt)
    return rings


def test_octahedron_spirals_are_known() -> None:
    # vertex +x seen from outside: +y -> +z -> -y -> -z counter-clockwise, then the antipode -x
    fans = one_ring_fans(OCTAHEDRON)
    assert fans[0].tolist() == [2, 4, 3, 5]
    table = spiral_sequences(OCTAHEDRON, 7)
    assert table[0].tolist() == [0, 2, 4, 3, 5, 1, -1]  # 6 vertices in all: one pad
    assert table[4].tolist() == [4, 0, 2, 1, 3, 5, -1]
    assert (table[:, 0] == np.arange(6)).all()


def test_lattice_rings_are_bfs_rings_in_counter_clockwise_order() -> None:
    verts, faces = _lattice(9)
    c = 4 * 9 + 4  # an interior vertex, two full rings around it
    length = 1 + 6 + 12
    seq = spiral_sequences(faces, length)[c]
    rings = _bfs_rings(faces, c, 2)
    assert seq[0] == c
    assert set(seq[1:7].tolist()) == rings[1] and set(seq[7:19].tolist()) == rings[2]
    ang = np.arctan2(*(verts[seq, :2] - verts[c, :2]).T[::-1])
    for ring in (ang[1:7], ang[7:19]):
        # counter-clockwise: the polar angle only increases (mod 2 pi), one turn per ring
        steps = np.mod(np.diff(ring), 2 * np.pi)
        assert np.all(steps > 0) and np.all(steps < np.pi) and steps.sum() < 2 * np.pi
    # ring 1 starts at the neighbour of lowest index; ring 2 begins next to where ring 1 began
    assert seq[1] == min(rings[1])
    assert abs(np.mod(ang[7] - ang[1] + np.pi, 2 * np.pi) - np.pi) < np.pi / 3 + 1e-9


def test_boundary_vertex_fan_covers_every_neighbour_from_the_boundary() -> None:
    verts, faces = _lattice(5)
    nbrs = vertex_neighbors(faces)
    for v, fan in enumerate(one_ring_fans(faces)):
        assert sorted(fan.tolist()) == sorted(nbrs[v].tolist())
    corner = 0  # a corner of the lattice: two faces, three neighbours, an open fan
    fan = one_ring_fans(faces)[corner]
    ang = np.arctan2(*(verts[fan, :2] - verts[corner, :2]).T[::-1])
    assert len(fan) == len(nbrs[corner]) and np.all(np.diff(ang) > 0)  # counter-clockwise, not wrapped


def test_dilation_and_padding() -> None:
    _, faces = _lattice(9)
    full = spiral_sequences(faces, 19)
    dilated = spiral_sequences(faces, 7, dilation=3)
    np.testing.assert_array_equal(dilated[:, 0], np.arange(81))
    c = 40
    np.testing.assert_array_equal(dilated[c, 1:], full[c, 1::3][:6])
    small = spiral_sequences(OCTAHEDRON, 10)
    assert (small[:, 6:] == -1).all() and (small[:, :6] >= 0).all()
    isolated = spiral_sequences(OCTAHEDRON, 3, num_vertices=7)
    assert isolated[6].tolist() == [6, -1, -1]


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="length: expected >= 1"):
        spiral_sequences(OCTAHEDRON, 0)
    with pytest.raises(ValueError, match="dilation: expected >= 1"):
        spiral_sequences(OCTAHEDRON, 3, dilation=0)
    flipped = OCTAHEDRON.copy()
    flipped[0] = flipped[0, ::-1]  # one face of the other orientation
    with pytest.raises(ValueError, match="vertex 0 has two faces with the same counter-clockwise edge"):
        one_ring_fans(flipped)
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])  # two fans meeting at vertex 0
    with pytest.raises(ValueError, match="vertex 0 form 2 separate fans"):
        one_ring_fans(bowtie)


def test_non_manifold_vertices_are_ordered_fan_by_fan_when_not_strict() -> None:
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])
    assert one_ring_fans(bowtie, strict=False)[0].tolist() == [1, 2, 3, 4]
    flipped = OCTAHEDRON.copy()
    flipped[0] = flipped[0, ::-1]
    nbrs = vertex_neighbors(flipped)
    for v, fan in enumerate(one_ring_fans(flipped, strict=False)):
        assert sorted(fan.tolist()) == sorted(nbrs[v].tolist())  # every neighbour once
    table = spiral_sequences(flipped, 6, strict=False)
    assert all(sorted(row.tolist()) == list(range(6)) for row in table)
