"""Graph and cotangent Laplacians, mass matrices, and the scaled Laplacian for Chebyshev filters.

Sign convention (every Laplacian here): ``L = D - W`` with ``W`` the symmetric non-negative (or,
for cotangents, signed) edge weights and ``D = diag(W 1)``. So ``L`` is symmetric positive
semi-definite, ``L @ 1 = 0``, and ``(L f)_i = sum_j w_ij (f_i - f_j)``: the *negative* of the
usual discrete Laplace-Beltrami operator (``Delta f ~ -M^-1 L f``). The Dirichlet energy of a
function ``f`` on the vertices is ``f^T L f / 2`` (cotangent weights) per coordinate.

Geometry is computed in float64: float32 vertices are accepted and promoted; matrices come back
as float64 ``scipy.sparse.csr_matrix`` with sorted indices.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ._checks import check_faces, check_vertices, num_vertices_of
from .topology import edges

__all__ = [
    "adjacency_matrix",
    "uniform_laplacian",
    "cotangents",
    "cotangent_weights",
    "cotangent_laplacian",
    "mass_matrix",
    "normalized_laplacian",
    "chebyshev_laplacian",
    "to_torch_sparse",
    "DEFAULT_COT_MAX",
]

#: Cotangents are clipped to ``[-DEFAULT_COT_MAX, DEFAULT_COT_MAX]`` (angles below ~0.057 degrees
#: or above ~179.94 degrees), so near-degenerate triangles give large but finite weights.
DEFAULT_COT_MAX = 1e3


def adjacency_matrix(faces, num_vertices: int | None = None) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency matrix.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``).

    Returns:
        (V, V) float64 csr with ``A_ij = 1`` for every edge (i, j), zero diagonal.
    """
    f = check_faces(faces, num_vertices)
    n = num_vertices_of(f, num_vertices)
    e = edges(f)
    rows = np.concatenate([e[0], e[1]])
    cols = np.concatenate([e[1], e[0]])
    a = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    a.sort_indices()
    return a


def _laplacian_from_weights(e: np.ndarray, w: np.ndarray, n: int) -> sp.csr_matrix:
    rows = np.concatenate([e[0], e[1], np.arange(n)])
    cols = np.concatenate([e[1], e[0], np.arange(n)])
    deg = np.bincount(e[0], weights=w, minlength=n) + np.bincount(e[1], weights=w, minlength=n)
    vals = np.concatenate([-w, -w, deg])
    lap = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    lap.sum_duplicates()
    lap.sort_indices()
    return lap


def uniform_laplacian(faces, num_vertices: int | None = None) -> sp.csr_matrix:
    """Uniform (graph, combinatorial) Laplacian ``L = D - A``.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``); isolated vertices get a zero row.

    Returns:
        (V, V) float64 csr, symmetric PSD: ``L_ii = degree(i)``, ``L_ij = -1`` for edges.
    """
    f = check_faces(faces, num_vertices)
    n = num_vertices_of(f, num_vertices)
    e = edges(f)
    return _laplacian_from_weights(e, np.ones(e.shape[1]), n)


def cotangents(verts, faces, *, cot_max: float | None = DEFAULT_COT_MAX) -> np.ndarray:
    """Cotangent of each triangle's three corner angles.

    ``cot = (u . v) / |u x v|`` for the two edge vectors leaving the corner, so it is exact for
    regular triangles and needs no arccos. Near-degenerate triangles (``|u x v|`` ~ 0) give huge
    cotangents; they are clipped to ``[-cot_max, cot_max]``. A corner whose two edges both have
    zero length (coincident vertices) gets 0.

    Args:
        verts: (V, 3) float (or (B, V, 3) for a batch).
        faces: (F, 3) int.
        cot_max: clip bound (None: no clipping; then zero-area triangles give +-inf).

    Returns:
        (F, 3) float64 (or (B, F, 3)); column k is the angle at ``faces[:, k]``, opposite the edge
        ``(faces[:, k+1], faces[:, k+2])``.
    """
    v = check_vertices(verts, batched=None)
    f = check_faces(faces, v.shape[-2])
    p = v[..., f, :]  # (..., F, 3, 3)
    u = np.roll(p, -1, axis=-2) - p  # edge to the next corner
    w = np.roll(p, 1, axis=-2) - p  # edge to the previous corner
    dot = np.einsum("...i,...i->...", u, w)
    cross = np.linalg.norm(np.cross(u, w), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cot = dot / cross
    cot = np.where((cross == 0) & (dot == 0), 0.0, cot)
    if cot_max is not None:
        cot = np.clip(cot, -cot_max, cot_max)
    return cot


def cotangent_weights(verts, faces, *, cot_max: float | None = DEFAULT_COT_MAX,
                      nonnegative: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Cotangent edge weights ``w_ij = (cot a_ij + cot b_ij) / 2``.

    ``a_ij``, ``b_ij`` are the angles opposite edge (i, j) in its one or two triangles (a
    boundary edge has only one term).

    Args:
        verts: (V, 3) float.
        faces: (F, 3) int.
        cot_max: cotangent clip bound, see :func:`cotangents`.
        nonnegative: clamp the edge weights at 0. Obtuse triangles make ``w_ij < 0`` where
            ``a_ij + b_ij > pi``; the default keeps the signed weights, which give the
            exact FEM stiffness matrix (linear precision on flat meshes). Clamping gives an
            M-matrix (maximum principle) at the cost of that precision.

    Returns:
        ``(edges, weights)``: (2, E) int64 as :func:`~facefactor.geometry.topology.edges`, and
        (E,) float64.
    """
    v = check_vertices(verts)
    f = check_faces(faces, len(v))
    e = edges(f)
    if e.shape[1] == 0:
        return e, np.zeros(0)
    cot = cotangents(v, f, cot_max=cot_max)
    # the corner k is opposite edge (f[:, k+1], f[:, k+2])
    a = np.roll(f, -1, axis=1).ravel()
    b = np.roll(f, -2, axis=1).ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = len(v)
    key = lo * n + hi
    ekey = e[0] * n + e[1]
    idx = np.searchsorted(ekey, key)
    w = np.bincount(idx, weights=cot.ravel() * 0.5, minlength=e.shape[1])
    if nonnegative:
        w = np.maximum(w, 0.0)
    return e, w


def cotangent_laplacian(verts, faces, *, cot_max: float | None = DEFAULT_COT_MAX,
                        nonnegative: bool = False) -> sp.csr_matrix:
    """Cotangent Laplacian ``L = D - W`` with ``w_ij = (cot a_ij + cot b_ij) / 2``.

    The FEM stiffness matrix of piecewise-linear functions: ``f^T L f`` is the Dirichlet energy
    ``integral |grad f|^2`` of the interpolant. Symmetric PSD for non-degenerate triangles
    (with ``nonnegative=True`` always). See :func:`cotangent_weights` for ``cot_max`` (clipping of
    near-degenerate triangles) and ``nonnegative`` (clamping of obtuse-triangle weights).

    Args:
        verts: (V, 3) float.
        faces: (F, 3) int.
        cot_max: cotangent clip bound.
        nonnegative: clamp edge weights at 0.

    Returns:
        (V, V) float64 csr.
    """
    v = check_vertices(verts)
    e, w = cotangent_weights(v, faces, cot_max=cot_max, nonnegative=nonnegative)
    return _laplacian_from_weights(e, w, len(v))


def _triangle_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    p = v[f]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=-1)


def mass_matrix(verts, faces, kind: str = "barycentric") -> sp.csr_matrix:
    """Lumped (diagonal) mass matrix: the surface area attributed to each vertex.

    Args:
        verts: (V, 3) float.
        faces: (F, 3) int.
        kind: ``"barycentric"`` (a third of each incident triangle's area) or ``"voronoi"`` (the
            mixed Voronoi area of Meyer et al. 2003: the Voronoi region for non-obtuse triangles;
            for an obtuse triangle half its area to the obtuse corner and a quarter to each
            other corner, so the areas stay positive). Either way the masses sum to the total
            area. Zero-area triangles contribute nothing; isolated vertices get mass 0.

    Returns:
        (V, V) float64 diagonal csr.

    Raises:
        ValueError: for an unknown ``kind``.
    """
    if kind not in ("barycentric", "voronoi"):
        raise ValueError(f"expected kind 'barycentric' or 'voronoi', got {kind!r}")
    v = check_vertices(verts)
    f = check_faces(faces, len(v))
    n = len(v)
    area = _triangle_areas(v, f)
    if kind == "barycentric":
        m = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
    else:
        p = v[f]  # (F, 3, 3)
        u = np.roll(p, -1, axis=1) - p
        w = np.roll(p, 1, axis=1) - p
        dot = np.einsum("fki,fki->fk", u, w)  # (F, 3): sign of cos of each corner
        obtuse = dot < 0
        any_obtuse = obtuse.any(axis=1)
        sq = np.einsum("fki,fki->fk", u, u)  # |edge k -> k+1|^2
        sq_prev = np.roll(sq, 1, axis=1)  # |edge k-1 -> k|^2 = |e_{k,k-1}|^2
        with np.errstate(divide="ignore", invalid="ignore"):
            cot = dot / (2.0 * area[:, None])
            # Voronoi area at corner k: (|e_{k,k+1}|^2 cot(k+2) + |e_{k,k-1}|^2 cot(k+1)) / 8
            vor = (sq * np.roll(cot, -2, axis=1) + sq_prev * np.roll(cot, -1, axis=1)) / 8.0
        frac = np.where(obtuse, 0.5, 0.25) * area[:, None]
        flat = area <= 0
        vor = np.where(any_obtuse[:, None], frac, vor)
        vor = np.where(flat[:, None], 0.0, vor)
        m = np.bincount(f.ravel(), weights=vor.ravel(), minlength=n)
    mat = sp.diags(m).tocsr()
    mat.sort_indices()
    return mat


def normalized_laplacian(faces, num_vertices: int | None = None) -> sp.csr_matrix:
    """Symmetric normalised graph Laplacian ``I - D^-1/2 A D^-1/2``.

    Eigenvalues lie in [0, 2]. An isolated vertex (degree 0) gets the row of the identity.

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``).

    Returns:
        (V, V) float64 csr.
    """
    a = adjacency_matrix(faces, num_vertices)
    n = a.shape[0]
    deg = np.asarray(a.sum(axis=1)).ravel()
    with np.errstate(divide="ignore"):
        dinv = np.where(deg > 0, 1.0 / np.sqrt(deg), 0.0)
    d = sp.diags(dinv)
    lap = (sp.identity(n, format="csr") - d @ a @ d).tocsr()
    lap.sort_indices()
    return lap


def _largest_eigenvalue(mat: sp.csr_matrix) -> float:
    n = mat.shape[0]
    if n == 0:
        raise ValueError("cannot take the largest eigenvalue of an empty (0 vertex) Laplacian")
    if n <= 128:
        return float(np.linalg.eigvalsh(mat.toarray())[-1])
    from scipy.sparse.linalg import eigsh
    val = eigsh(mat, k=1, which="LA", return_eigenvectors=False, tol=1e-8, ncv=min(n, 32))
    return float(val[0])


def chebyshev_laplacian(faces, num_vertices: int | None = None,
                        lambda_max: float | None = None) -> tuple[sp.csr_matrix, float]:
    """The normalised Laplacian rescaled to spectrum [-1, 1] for Chebyshev filters (ChebNet).

    ``L_scaled = 2 L / lambda_max - I`` with ``L = I - D^-1/2 A D^-1/2`` (see
    :func:`normalized_laplacian`) and ``lambda_max`` its largest eigenvalue (computed with
    Lanczos, ``eigsh``, unless given; at most 2).

    Args:
        faces: (F, 3) int.
        num_vertices: V (default ``faces.max() + 1``).
        lambda_max: use this instead of computing it (e.g. 2.0, as many ChebNet codes do).

    Returns:
        ``(L_scaled, lambda_max)``: (V, V) float64 csr and the float used.

    Raises:
        ValueError: if ``lambda_max`` is not positive.
    """
    lap = normalized_laplacian(faces, num_vertices)
    lmax = _largest_eigenvalue(lap) if lambda_max is None else float(lambda_max)
    if not lmax > 0:
        raise ValueError(f"expected a positive lambda_max, got {lmax} (a graph with no edges?)")
    n = lap.shape[0]
    scaled = ((2.0 / lmax) * lap - sp.identity(n, format="csr")).tocsr()
    scaled.sort_indices()
    return scaled, lmax


def to_torch_sparse(mat, dtype=None, device=None, layout: str = "coo"):
    """A scipy sparse matrix as a coalesced torch sparse tensor.

    Args:
        mat: any scipy.sparse matrix (M, N).
        dtype: torch dtype (default: torch.float64, matching the float64 geometry).
        device: torch device (default CPU).
        layout: ``"coo"`` (``torch.sparse_coo``, coalesced; works with ``torch.sparse.mm`` and
            autograd) or ``"csr"`` (``torch.sparse_csr``).

    Returns:
        torch sparse tensor of shape (M, N).

    Raises:
        TypeError: if ``mat`` is not a scipy sparse matrix.
        ValueError: for an unknown layout.
    """
    import torch

    if not sp.issparse(mat):
        raise TypeError(f"expected a scipy.sparse matrix, got {type(mat).__name__}")
    if layout not in ("coo", "csr"):
        raise ValueError(f"expected layout 'coo' or 'csr', got {layout!r}")
    dtype = torch.float64 if dtype is None else dtype
    if layout == "csr":
        import warnings

        m = sp.csr_matrix(mat)
        m.sum_duplicates()
        m.sort_indices()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            return torch.sparse_csr_tensor(
                torch.from_numpy(m.indptr.astype(np.int64)),
                torch.from_numpy(m.indices.astype(np.int64)),
                torch.from_numpy(m.data).to(dtype), size=m.shape, device=device,
                check_invariants=False)
    m = sp.coo_matrix(mat)
    m.sum_duplicates()
    idx = torch.from_numpy(np.vstack([m.row, m.col]).astype(np.int64))
    t = torch.sparse_coo_tensor(idx, torch.from_numpy(m.data).to(dtype), size=m.shape, device=device,
                                check_invariants=False)
    return t.coalesce()
