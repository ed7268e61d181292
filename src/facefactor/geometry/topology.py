"""Mesh topology from a shared triangle list: edges, one-ring neighbours, degrees, boundary loops.

All functions take ``faces`` as an (F, 3) integer array of 0-based vertex indices (any integer
dtype; returned indices are int64). They depend on the faces only, so one call serves every mesh
of a topology.
"""

from __future__ import annotations

import numpy as np

from ._checks import check_faces, num_vertices_of

__all__ = [
    "check_faces",
    "edges",
    "vertex_neighbors",
    "vertex_degrees",
    "vertex_faces",
    "boundary_edges",
    "boundary_vertices",
    "boundary_loops",
    "isolated_vertices",
]


def _directed_half_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) half-edges (a -> b) of every triangle, in face order: (0,1), (1,2), (2,0)."""
    return np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1).reshape(-1, 2)


def edges(faces) -> np.ndarray:
    """Unique undirected edges of a triangle mesh.

    Args:
        faces: (F, 3) int.

    Returns:
        (2, E) int64, each column ``(i, j)`` with ``i < j``, sorted lexicographically by (i, j).
    """
    f = check_faces(faces)
    he = np.sort(_directed_half_edges(f), axis=1)
    if he.size == 0:
        return np.zeros((2, 0), dtype=np.int64)
    return np.unique(he, axis=0).T.copy()


def vertex_neighbors(faces, num_vertices: int | None = None) -> list[np.ndarray]:
    """One-ring neighbours of every vertex.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``); vertices in no face get an empty array.

    Returns:
        List of V sorted int64 arrays; entry i holds the vertices sharing an edge with i.
    """
    f = check_faces(faces, num_vertices)
    n = num_vertices_of(f, num_vertices)
    e = edges(f)
    src = np.concatenate([e[0], e[1]])
    dst = np.concatenate([e[1], e[0]])
    order = np.lexsort((dst, src))
    src, dst = src[order], dst[order]
    splits = np.searchsorted(src, np.arange(1, n))
    return np.split(dst, splits)


def vertex_degrees(faces, num_vertices: int | None = None) -> np.ndarray:
    """Number of distinct neighbours of each vertex.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``).

    Returns:
        (V,) int64.
    """
    f = check_faces(faces, num_vertices)
    n = num_vertices_of(f, num_vertices)
    e = edges(f)
    return np.bincount(e.ravel(), minlength=n).astype(np.int64)


def vertex_faces(faces, num_vertices: int | None = None) -> list[np.ndarray]:
    """Faces incident to each vertex.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``).

    Returns:
        List of V sorted int64 arrays of face indices.
    """
    f = check_faces(faces, num_vertices)
    n = num_vertices_of(f, num_vertices)
    v = f.ravel()
    fid = np.repeat(np.arange(len(f), dtype=np.int64), 3)
    order = np.lexsort((fid, v))
    v, fid = v[order], fid[order]
    return np.split(fid, np.searchsorted(v, np.arange(1, n)))


def isolated_vertices(faces, num_vertices: int) -> np.ndarray:
    """Indices of vertices that no face references.

    Args:
        faces: (F, 3) int.
        num_vertices: V.

    Returns:
        (K,) int64, sorted.
    """
    f = check_faces(faces, num_vertices)
    used = np.zeros(int(num_vertices), dtype=bool)
    used[f.ravel()] = True
    return np.flatnonzero(~used).astype(np.int64)


def boundary_edges(faces) -> np.ndarray:
    """Edges used by exactly one triangle, oriented as in that triangle.

    Args:
        faces: (F, 3) int.

    Returns:
        (2, Eb) int64 directed edges ``(a, b)``; for a consistently oriented mesh they run along
        each boundary loop. Sorted by ``a``, then ``b``.
    """
    f = check_faces(faces)
    he = _directed_half_edges(f)
    if he.size == 0:
        return np.zeros((2, 0), dtype=np.int64)
    und = np.sort(he, axis=1)
    _, inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
    once = counts[inv.ravel()] == 1
    out = he[once]
    out = out[np.lexsort((out[:, 1], out[:, 0]))]
    return out.T.copy()


def boundary_vertices(faces, num_vertices: int | None = None) -> np.ndarray:
    """Boolean mask of the vertices on a boundary edge.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``).

    Returns:
        (V,) bool.
    """
    f = check_faces(faces, num_vertices)
    n = num_vertices_of(f, num_vertices)
    mask = np.zeros(n, dtype=bool)
    mask[boundary_edges(f).ravel()] = True
    return mask


def boundary_loops(faces) -> list[np.ndarray]:
    """Boundary loops as ordered vertex cycles.

    Each loop follows the orientation of its boundary edges (a -> b as in the adjacent triangle)
    and starts at its smallest vertex index; loops are sorted by that start vertex. The closing
    edge (last -> first) is implied, not repeated. At a non-manifold ("bow-tie") boundary vertex,
    where two boundary cycles touch, the walk may join them into one loop that visits that vertex
    twice.

    Args:
        faces: (F, 3) int.

    Returns:
        List of int64 arrays (empty for a closed mesh).

    Raises:
        ValueError: if the boundary edges cannot be chained into cycles (inconsistently oriented
            faces).
    """
    be = boundary_edges(faces)
    if be.shape[1] == 0:
        return []
    nxt: dict[int, list[int]] = {}
    for a, b in be.T.tolist():
        nxt.setdefault(a, []).append(b)
    remaining = be.shape[1]
    loops = []
    for start in sorted(nxt):
        while nxt.get(start):
            loop = [start]
            cur = nxt[start].pop()
            remaining -= 1
            while cur != start:
                outs = nxt.get(cur)
                if not outs:
                    raise ValueError(
                        f"boundary edges do not form closed loops at vertex {cur}: "
                        "are the faces consistently oriented?")
                loop.append(cur)
                cur = outs.pop()
                remaining -= 1
            loops.append(np.asarray(loop, dtype=np.int64))
    if remaining:
        raise ValueError("boundary edges do not form closed loops: are the faces consistently oriented?")
    for i, lp in enumerate(loops):
        k = int(np.argmin(lp))
        loops[i] = np.roll(lp, -k)
    loops.sort(key=lambda lp: int(lp[0]))
    return loops
