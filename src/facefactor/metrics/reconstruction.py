"""Reconstruction errors between corresponded meshes: E_avd and E_sed (Jiang et al. 2019, §4.2.1).

Both meshes share one topology and vertex order; ``pred`` is the reconstruction M', ``gt`` the
original M. Distances are in the units of the input (millimetres in facefactor). Every function
takes one mesh (V, 3) or a batch (B, V, 3) (numpy or torch), computes in float64 and returns
numpy: the batch axis is dropped for unbatched input.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from facefactor.metrics._common import as_edges, as_faces, vertex_pair

__all__ = [
    "per_vertex_error",
    "average_vertex_distance",
    "relative_edge_differences",
    "edge_difference_deviation",
    "spatial_edge_difference",
]


def per_vertex_error(pred: Any, gt: Any) -> np.ndarray:
    """Euclidean distance of every vertex to its counterpart, ``||v_i - v'_i||_2``.

    Args:
        pred: (V, 3) or (B, V, 3) float reconstructed vertices.
        gt: same shape, ground-truth vertices.

    Returns:
        (V,) or (B, V) float64 distances.

    Raises:
        ValueError: shapes differ or are not (V, 3) / (B, V, 3); NaN or inf.
    """
    p, g, batched = vertex_pair(pred, gt)
    d = np.linalg.norm(p - g, axis=-1)
    return d if batched else d[0]


def average_vertex_distance(pred: Any, gt: Any) -> np.ndarray | float:
    """E_avd, the average vertex distance (Jiang et al. 2019, §4.2.1; Gu's E_rec, eq. 3.9).

    ``E_avd(M, M') = (1 / |V|) sum_i ||v_i - v'_i||_2``.

    Args:
        pred: (V, 3) or (B, V, 3) float reconstructed vertices.
        gt: same shape, ground-truth vertices.

    Returns:
        A float for one mesh, or (B,) float64 for a batch.

    Raises:
        ValueError: as :func:`per_vertex_error`.
    """
    d = per_vertex_error(pred, gt).mean(axis=-1)
    return float(d) if np.ndim(d) == 0 else d


def _edge_list(faces: Any, edges: Any, num_vertices: int) -> np.ndarray:
    if (faces is None) == (edges is None):
        raise ValueError("give exactly one of faces (F, 3) and edges (2, E)")
    if edges is not None:
        e = as_edges(edges, num_vertices)
        # one column per undirected edge: duplicates would count an edge twice
        key = np.sort(e, axis=0)
        if np.unique(key, axis=1).shape[1] != key.shape[1]:
            raise ValueError("edges: contains a repeated undirected edge")
        return e
    from facefactor.geometry.topology import edges as topology_edges

    return topology_edges(as_faces(faces, num_vertices))


def relative_edge_differences(pred: Any, gt: Any, faces: Any = None, *, edges: Any = None
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative edge-length differences ``ed(e_ij, e'_ij) = | (||e_ij|| - ||e'_ij||) / ||e_ij|| |``.

    ``e_ij`` is the edge of the original mesh ``gt``, ``e'_ij`` the same edge of ``pred``
    (Jiang et al. 2019, §4.2.1, after Vasa and Skala 2011).

    Args:
        pred: (V, 3) or (B, V, 3) float reconstructed vertices.
        gt: same shape, original vertices.
        faces: (F, 3) int triangles; their unique undirected edges are used.
        edges: (2, E) int undirected edges instead of ``faces`` (each edge once).

    Returns:
        ``(ed, gt_lengths, edges)``: ``ed`` and ``gt_lengths`` (E,) or (B, E) float64, and the
        (2, E) int64 edge list they refer to.

    Raises:
        ValueError: bad shapes or indices, both or neither of faces/edges, or an edge of zero
            length in ``gt`` (the relative difference is undefined there).
    """
    ed, lg, e, batched, _ = _relative(pred, gt, faces, edges)
    if not batched:
        return ed[0], lg[0], e
    return ed, lg, e


def _relative(pred: Any, gt: Any, faces: Any, edges: Any
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, int]:
    """(ed (B, E), gt lengths (B, E), edges (2, E), batched, V)."""
    p, g, batched = vertex_pair(pred, gt)
    e = _edge_list(faces, edges, g.shape[1])
    lg = _lengths(g, e)  # (B, E)
    lp = _lengths(p, e)
    if e.shape[1] and not np.all(lg > 0):
        b, k = (int(i) for i in np.argwhere(~(lg > 0))[0])
        raise ValueError(f"gt: edge {k} ({int(e[0, k])}, {int(e[1, k])}) has zero length"
                         + (f" in mesh {b}" if batched else "")
                         + "; the relative edge difference is undefined")
    ed = np.abs(lg - lp) / np.where(lg > 0, lg, 1.0)
    return ed, lg, e, batched, g.shape[1]


def _lengths(x: np.ndarray, e: np.ndarray) -> np.ndarray:
    d = np.take(x, e[0], axis=1)
    d -= np.take(x, e[1], axis=1)
    return np.sqrt(np.einsum("bec,bec->be", d, d))


def _incidence(e: np.ndarray, num_vertices: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(V, E) matrices scattering an edge value to its first / second endpoint."""
    ne = e.shape[1]
    cols = np.arange(ne)
    ones = np.ones(ne)
    a0 = sp.csr_matrix((ones, (e[0], cols)), shape=(num_vertices, ne))
    a1 = sp.csr_matrix((ones, (e[1], cols)), shape=(num_vertices, ne))
    return a0, a1


def edge_difference_deviation(pred: Any, gt: Any, faces: Any = None, *, edges: Any = None
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Local deviation ``sigma(v_i)`` of the relative edge differences around each vertex.

    Jiang et al. 2019, eq. (7), with N_i the one-ring of v_i (the edges incident on it) and
    ``l_ij = ||e_ij||`` the edge length in the *original* mesh ``gt``::

        ed_bar(v_i) = sum_j l_ij ed_ij / sum_j l_ij
        sigma(v_i)  = sqrt( sum_j l_ij (ed_ij - ed_bar(v_i))^2 / sum_j l_ij )

    i.e. the edge-length weighted (population) standard deviation of ``ed`` over the edges at
    v_i. Computed in two passes (weighted mean first, then the weighted squared deviations), so a
    constant ``ed`` around a vertex gives exactly 0.

    Args:
        pred: (V, 3) or (B, V, 3) float reconstructed vertices.
        gt: same shape, original vertices.
        faces: (F, 3) int triangles, or
        edges: (2, E) int undirected edges.

    Returns:
        ``(sigma, has_edges)``: sigma (V,) or (B, V) float64, 0 at a vertex without edges;
        has_edges (V,) bool, True where a vertex has at least one edge.

    Raises:
        ValueError: as :func:`relative_edge_differences`.
    """
    ed2, lg2, e, batched, nv = _relative(pred, gt, faces, edges)
    a0, a1 = _incidence(e, nv)
    a = a0 + a1
    wsum = (a @ lg2.T).T  # (B, V) sum of l_ij
    has = np.asarray((a @ np.ones(e.shape[1])) > 0)
    safe = np.where(wsum > 0, wsum, 1.0)
    mean = (a @ (lg2 * ed2).T).T / safe  # (B, V)
    dev0 = lg2 * (ed2 - mean[:, e[0]]) ** 2  # (B, E) deviation as seen from endpoint 0
    dev1 = lg2 * (ed2 - mean[:, e[1]]) ** 2
    var = (a0 @ dev0.T + a1 @ dev1.T).T / safe
    sigma = np.sqrt(np.maximum(var, 0.0))
    sigma[:, ~has] = 0.0
    return (sigma if batched else sigma[0]), has


def spatial_edge_difference(pred: Any, gt: Any, faces: Any = None, *, edges: Any = None
                            ) -> np.ndarray | float:
    """E_sed, the spatial edge difference error (Jiang et al. 2019, eq. 8, after Vasa and Skala).

    ``E_sed = (1 / |V|) sum_i sigma(v_i)`` with ``sigma`` from :func:`edge_difference_deviation`:
    the mean over vertices of the edge-length weighted standard deviation of the relative
    edge-length differences ``|(||e|| - ||e'||) / ||e||||`` on the vertex's incident edges.

    What exactly is computed:

    * edges are the unique undirected edges of ``faces`` (or the given ``edges``); the
      neighbourhood of a vertex is its one-ring (Jiang's N_i), not Vasa and Skala's
      topological-distance neighbourhood, and there is no temporal term;
    * weights and the denominator of ``ed`` use edge lengths of ``gt`` (the original mesh);
    * the standard deviation is the population one (divide by the weight sum);
    * the mean runs over vertices with at least one edge (all of them on a mesh without
      isolated vertices, where it is Jiang's 1/|V|).

    Consequences worth knowing: E_sed is dimensionless (not mm); it is 0 for any rigid motion and
    also for a uniform scaling (every ``ed`` equals ``|s - 1|``, whose deviation is 0); it
    measures how *unevenly* edges stretch around each vertex.

    Args: as :func:`edge_difference_deviation` (``pred`` and ``gt`` (V, 3) or (B, V, 3), ``faces``
    or ``edges``).

    Returns:
        A float for one mesh, or (B,) float64 for a batch.

    Raises:
        ValueError: as :func:`relative_edge_differences`, or if no vertex has an edge.
    """
    sigma, has = edge_difference_deviation(pred, gt, faces, edges=edges)
    if not has.any():
        raise ValueError("spatial_edge_difference: the mesh has no edges")
    out = sigma[..., has].mean(axis=-1)
    return float(out) if np.ndim(out) == 0 else out
