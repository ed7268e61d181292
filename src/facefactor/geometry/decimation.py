"""Mesh decimation to a coarser template and the sparse down/up-sampling matrices between them.

As in CoMA (Ranjan et al. 2018), the coarse mesh's vertices are a *subset* of the fine mesh's
(quadric edge collapses that keep one endpoint in place), the down-sampling matrix picks
those vertices, and the up-sampling matrix places every fine vertex by barycentric
coordinates on the closest coarse triangle. So for a template ``x``:

* ``down @ x`` is exactly the coarse template;
* ``down @ up = I`` (each kept vertex projects onto itself);
* ``up @ down @ x`` moves each fine vertex onto the coarse surface: the error is the fine
  vertex's distance to the coarse mesh.

The edge-collapse order comes from ``fast-simplification`` (quadric error metrics, a
deterministic algorithm: the same input gives the same output); the collapse record is
replayed here to keep the original vertex positions. Install it with
``pip install facefactor[decimate]``. fast-simplification keeps its mesh in module-global
state, so do not call :func:`decimate` from several threads at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ._checks import check_points, check_triangles
from .sampling import MeshProjector

__all__ = [
    "decimate",
    "sampling_matrices",
    "MeshLevel",
    "MeshHierarchy",
    "mesh_hierarchy",
]


def _fast_simplification():
    try:
        import fast_simplification
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "mesh decimation needs the 'fast-simplification' package: "
            "pip install 'facefactor[decimate]'"
        ) from exc
    return fast_simplification


def _collapse_to_subset(faces: np.ndarray, num_vertices: int, collapses: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Replay a collapse record: return (kept fine indices (Vc,), coarse faces (Fc, 3))."""
    parent = list(range(num_vertices))

    def find(i: int) -> int:
        root = i
        while parent[root] != root:
            root = parent[root]
        while parent[i] != root:  # path compression
            parent[i], i = root, parent[i]
        return root

    # collapses[i] = (i0, i1): vertex i1 merged into i0 at step i, applied in order
    for i0, i1 in np.asarray(collapses, dtype=np.int64).reshape(-1, 2).tolist():
        r0, r1 = find(i0), find(i1)
        if r0 != r1:
            parent[r1] = r0
    rep = np.fromiter((find(i) for i in range(num_vertices)), dtype=np.int64, count=num_vertices)
    fc = rep[faces]
    ok = (fc[:, 0] != fc[:, 1]) & (fc[:, 1] != fc[:, 2]) & (fc[:, 2] != fc[:, 0])
    fc = fc[ok]
    # drop duplicated triangles (same vertex set), keeping the first
    _, first = np.unique(np.sort(fc, axis=1), axis=0, return_index=True)
    fc = fc[np.sort(first)]
    kept = np.unique(fc)
    remap = np.full(num_vertices, -1, dtype=np.int64)
    remap[kept] = np.arange(kept.shape[0])
    return kept, remap[fc]


def decimate(verts: Any, faces: Any, target_vertices: int, *, preserve_border: bool = False,
             aggressiveness: float = 7.0, return_index: bool = False, max_tries: int = 6):
    """Decimate a triangle mesh to about ``target_vertices`` vertices by edge collapse.

    The coarse vertices are a subset of the input vertices, at their original positions,
    ordered by their input index; faces keep the input orientation. Collapse order: quadric
    error metrics (``fast_simplification.simplify``); the face budget is corrected a few times
    so the vertex count lands close to the target (within ~1% where the mesh allows).

    Args:
        verts: (V, 3) float vertices.
        faces: (F, 3) int triangles.
        target_vertices: wanted coarse vertex count, 3 <= target < V.
        preserve_border: never collapse edges touching an open boundary (the decimation may
            then stop above the target).
        aggressiveness: fast-simplification's ``agg`` (lower: slower, better quality).
        return_index: also return the kept input indices.
        max_tries: decimation runs used to hit the vertex target.

    Returns:
        verts_c: (Vc, 3) float64 ``verts[kept]``.
        faces_c: (Fc, 3) int64 triangles over the coarse vertices.
        kept: (Vc,) int64 input index of each coarse vertex (only with ``return_index``).

    Raises:
        ValueError: bad shapes, NaN, out-of-range indices, or a target outside [3, V).
        ImportError: fast-simplification missing.
    """
    v = check_points(verts, "verts")
    f = check_triangles(faces, v.shape[0])
    nv = v.shape[0]
    if (not isinstance(target_vertices, (int, np.integer)) or isinstance(target_vertices, bool)
            or not 3 <= target_vertices < nv):
        raise ValueError(
            f"target_vertices: expected an integer in [3, {nv}) for a mesh of {nv} vertices, "
            f"got {target_vertices!r}"
        )
    fs = _fast_simplification()
    used = np.unique(f).shape[0]
    target_faces = max(1, int(round(f.shape[0] * target_vertices / used)))
    best = None
    tried: set[int] = set()
    for _ in range(max(1, int(max_tries))):
        target_faces = int(min(max(target_faces, 1), f.shape[0] - 1))
        if target_faces in tried:
            break
        tried.add(target_faces)
        # fast-simplification needs writable buffers (a store's faces are a read-only memmap)
        _, _, collapses = fs.simplify(np.array(v, dtype=np.float64), np.array(f, dtype=np.int64),
                                      target_count=target_faces, agg=float(aggressiveness),
                                      return_collapses=True, preserve_border=preserve_border)
        kept, fc = _collapse_to_subset(f, nv, np.asarray(collapses))
        err = abs(kept.shape[0] - target_vertices)
        if best is None or err < best[0]:
            best = (err, kept, fc)
        if err <= max(1, 0.01 * target_vertices):
            break
        target_faces = int(round(target_faces * target_vertices / max(kept.shape[0], 1)))
    _, kept, fc = best
    if kept.shape[0] < 3 or fc.shape[0] == 0:
        raise ValueError(f"decimate: the mesh collapsed to {kept.shape[0]} vertices")
    out = (v[kept].copy(), fc)
    return (*out, kept) if return_index else out


def sampling_matrices(verts_fine: Any, faces_fine: Any, verts_coarse: Any, faces_coarse: Any,
                      *, down: str = "nearest") -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Sparse down- and up-sampling matrices between a fine mesh and a coarse one.

    Args:
        verts_fine: (Vf, 3) float fine vertices.
        faces_fine: (Ff, 3) int fine triangles.
        verts_coarse: (Vc, 3) float coarse vertices (e.g. from :func:`decimate`).
        faces_coarse: (Fc, 3) int coarse triangles.
        down: "nearest": coarse vertex i takes the value of its nearest fine vertex (exact
            when the coarse vertices are a subset, as :func:`decimate` makes them; ties go to
            the lowest index); "project": barycentric interpolation at the closest point of
            the fine surface.

    Returns:
        down: (Vc, Vf) float64 csr, rows sum to 1.
        up: (Vf, Vc) float64 csr, rows sum to 1: each fine vertex as barycentric coordinates
            of its closest point on the coarse surface (CoMA's up-sampling).

    Raises:
        ValueError: bad shapes, NaN, out-of-range indices, unknown ``down``.
    """
    vf = check_points(verts_fine, "verts_fine")
    ff = check_triangles(faces_fine, vf.shape[0], "faces_fine")
    vc = check_points(verts_coarse, "verts_coarse")
    fc = check_triangles(faces_coarse, vc.shape[0], "faces_coarse")
    nf_, nc = vf.shape[0], vc.shape[0]
    if down == "nearest":
        # smallest distance, then smallest index: query enough neighbours to see ties
        dist, idx = cKDTree(vf).query(vc, k=min(4, nf_))
        dist, idx = dist.reshape(nc, -1), idx.reshape(nc, -1)
        tie = dist <= dist[:, :1] * (1 + 1e-12) + 1e-300
        cols = np.where(tie, idx, np.iinfo(np.int64).max).min(axis=1)
        d_mat = sp.csr_matrix((np.ones(nc), (np.arange(nc), cols)), shape=(nc, nf_))
    elif down == "project":
        m = MeshProjector(vf, ff).project(vc)
        d_mat = sp.csr_matrix(
            (m.bary.ravel(), (np.repeat(np.arange(nc), 3), ff[m.face_index].ravel())),
            shape=(nc, nf_),
        )
    else:
        raise ValueError(f"down: expected 'nearest' or 'project', got {down!r}")
    m = MeshProjector(vc, fc).project(vf)
    u_mat = sp.csr_matrix(
        (m.bary.ravel(), (np.repeat(np.arange(nf_), 3), fc[m.face_index].ravel())),
        shape=(nf_, nc),
    )
    d_mat.eliminate_zeros()
    u_mat.eliminate_zeros()
    d_mat.sort_indices()
    u_mat.sort_indices()
    return d_mat.tocsr(), u_mat.tocsr()


@dataclass(frozen=True)
class MeshLevel:
    """One level of a :class:`MeshHierarchy`.

    Attributes:
        verts: (V_k, 3) float64 template vertices at this level.
        faces: (F_k, 3) int64 triangles.
        down: (V_k, V_{k-1}) csr from the previous (finer) level, None at level 0.
        up: (V_{k-1}, V_k) csr back to the previous level, None at level 0.
        kept: (V_k,) int64 index of each vertex in the previous level (level 0: arange).
        kept_in_input: (V_k,) int64 index of each vertex in the input mesh.
    """

    verts: np.ndarray
    faces: np.ndarray
    down: sp.csr_matrix | None
    up: sp.csr_matrix | None
    kept: np.ndarray
    kept_in_input: np.ndarray


@dataclass(frozen=True)
class MeshHierarchy:
    """A CoMA-style hierarchy: level 0 is the input mesh, each next level a decimation of it.

    Attributes:
        levels: the MeshLevel list, finest first.
    """

    levels: list[MeshLevel] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.levels)

    def __getitem__(self, i: int) -> MeshLevel:
        return self.levels[i]

    @property
    def down_matrices(self) -> list[sp.csr_matrix]:
        """[D_1, ..., D_K]: D_k is (V_k, V_{k-1})."""
        return [lv.down for lv in self.levels[1:]]

    @property
    def up_matrices(self) -> list[sp.csr_matrix]:
        """[U_1, ..., U_K]: U_k is (V_{k-1}, V_k)."""
        return [lv.up for lv in self.levels[1:]]

    @property
    def num_vertices(self) -> list[int]:
        """Vertex count per level, finest first."""
        return [lv.verts.shape[0] for lv in self.levels]


def mesh_hierarchy(verts: Any, faces: Any, factors: Sequence[int] = (4, 4, 4, 4), *,
                   preserve_border: bool = False) -> MeshHierarchy:
    """Build CoMA's mesh hierarchy: repeated decimation by ``factors`` with sampling matrices.

    Level k has ``ceil(V_{k-1} / factors[k-1])`` vertices (approximately, see
    :func:`decimate`). CoMA uses four levels with factor 4 each.

    Args:
        verts: (V, 3) float template vertices.
        faces: (F, 3) int triangles.
        factors: decimation factor per level, each >= 1 (1 keeps the level as it is).
        preserve_border: passed to :func:`decimate`.

    Returns:
        MeshHierarchy with ``len(factors) + 1`` levels.

    Raises:
        ValueError: bad input, a factor < 1, or a level that would have fewer than 3 vertices.
    """
    v = check_points(verts, "verts")
    f = check_triangles(faces, v.shape[0])
    fac = list(factors)
    for k, q in enumerate(fac):
        if not isinstance(q, (int, np.integer)) or isinstance(q, bool) or q < 1:
            raise ValueError(f"factors[{k}]: expected an integer >= 1, got {q!r}")
    idx = np.arange(v.shape[0], dtype=np.int64)
    levels = [MeshLevel(v, f, None, None, idx, idx)]
    for k, q in enumerate(fac):
        prev = levels[-1]
        nv = prev.verts.shape[0]
        if q == 1:
            eye = sp.identity(nv, format="csr")
            levels.append(MeshLevel(prev.verts, prev.faces, eye, eye.copy(),
                                    np.arange(nv, dtype=np.int64), prev.kept_in_input))
            continue
        target = -(-nv // int(q))
        if target < 3:
            raise ValueError(
                f"factors[{k}]={q}: level {k + 1} would have {target} vertices (< 3) from {nv}"
            )
        vc, fc, kept = decimate(prev.verts, prev.faces, target, preserve_border=preserve_border,
                                return_index=True)
        down, up = sampling_matrices(prev.verts, prev.faces, vc, fc)
        levels.append(MeshLevel(vc, fc, down, up, kept, prev.kept_in_input[kept]))
    return MeshHierarchy(levels)
