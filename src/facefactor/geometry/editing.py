"""Laplacian surface editing: move handle vertices, keep the rest's Laplacian coordinates.

Following Gu's thesis (section 4.1.4, after Sorkine et al. 2004 and Lipman et al. 2004), the
Laplacian coordinates of a mesh ``v`` are ``delta = L v`` with, for the uniform Laplacian,
``L = I - D^-1 A`` (``delta_i = v_i - mean of v_i's neighbours``). An edit solves for the
positions ``x`` that keep these coordinates in the least-squares sense while constrained
vertices reach their targets:

* hard constraints: ``min_x |L x - delta|^2`` subject to ``x_C = c`` (the constrained
  vertices are eliminated; the free ones solve ``L_U^T L_U x_U = L_U^T (delta - L_C c)``);
* soft constraints: ``min_x |L x - delta|^2 + weight * |x_C - c|^2``.

Constrained vertices ``C`` are the *handles* (moved to new positions at each solve) and the
optional *fixed* vertices (e.g. the boundary, held where the source mesh has them). The
system matrix depends only on the Laplacian and ``C``, so :class:`LaplacianEditor` factorises it
once (sparse LU) and reuses it for every edit, batch and source mesh of the topology.

Laplacians: "uniform" (the thesis) or "cotangent"; with ``normalize=True`` (default) each row
is divided by its diagonal, so ``delta_i`` is ``v_i`` minus a (uniform or cotangent) weighted
average of its neighbours, in millimetres. Vertices in no triangle have no Laplacian
coordinate: they are held at their source positions (treated as fixed).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from ._checks import check_points, check_triangles, is_torch
from .laplacian import cotangent_laplacian, uniform_laplacian

__all__ = ["LaplacianEditor", "laplacian_edit"]

_LAPLACIANS = ("uniform", "cotangent")
_CONSTRAINTS = ("hard", "soft")


def _check_index(idx: Any, num_vertices: int, name: str) -> np.ndarray:
    if idx is None:
        return np.zeros(0, dtype=np.int64)
    if is_torch(idx):
        idx = idx.detach().cpu().numpy()
    arr = np.asarray(idx)
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array of vertex indices, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == bool:
        if arr.shape[0] != num_vertices:
            raise ValueError(
                f"{name}: a boolean mask must have one entry per vertex ({num_vertices}), "
                f"got {arr.shape[0]}"
            )
        return np.flatnonzero(arr).astype(np.int64)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name}: expected integer vertex indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    bad = np.flatnonzero((arr < 0) | (arr >= num_vertices))
    if bad.size:
        raise ValueError(
            f"{name}: vertex index {int(arr[bad[0]])} at position {int(bad[0])} is out of range "
            f"for a mesh of {num_vertices} vertices"
        )
    uniq, counts = np.unique(arr, return_counts=True)
    if np.any(counts > 1):
        dup = int(uniq[np.argmax(counts > 1)])
        raise ValueError(f"{name}: vertex {dup} is listed more than once")
    return arr


class LaplacianEditor:
    """Laplacian editing with the system factorised once for a fixed set of constraints.

    Args:
        verts: (V, 3) float rest mesh; its Laplacian coordinates are kept by default, and
            (cotangent) it defines the Laplacian.
        faces: (F, 3) int triangles.
        handle_idx: (H,) int vertices whose targets are given to :meth:`solve` (or a (V,)
            bool mask; its True entries in increasing order).
        fixed_idx: optional (K,) int vertices (or (V,) bool mask) held at the source mesh's
            positions (e.g. the boundary); disjoint from ``handle_idx``.
        laplacian: "uniform" (``I - D^-1 A`` as in Gu's thesis) or "cotangent".
        constraints: "hard" (exact, by elimination) or "soft" (penalty ``weight``).
        weight: soft-constraint weight (relative to the unit-diagonal Laplacian rows).
        normalize: divide each Laplacian row by its diagonal (default); False uses
            ``D - A`` or the raw cotangent matrix.

    Raises:
        ValueError: bad shapes or indices (out of range, repeated, handles overlapping fixed
            vertices), unknown options, a connected part of the mesh with no constrained
            vertex (its position would be undetermined), or a singular system.
    """

    def __init__(self, verts: Any, faces: Any, handle_idx: Any, *, fixed_idx: Any = None,
                 laplacian: str = "uniform", constraints: str = "hard", weight: float = 1e3,
                 normalize: bool = True):
        v = check_points(verts, "verts")
        nv = v.shape[0]
        f = check_triangles(faces, nv)
        if laplacian not in _LAPLACIANS:
            raise ValueError(f"laplacian: expected one of {_LAPLACIANS}, got {laplacian!r}")
        if constraints not in _CONSTRAINTS:
            raise ValueError(f"constraints: expected one of {_CONSTRAINTS}, got {constraints!r}")
        if not (np.isfinite(weight) and weight > 0):
            raise ValueError(f"weight: expected a positive number, got {weight!r}")
        handles = _check_index(handle_idx, nv, "handle_idx")
        fixed = _check_index(fixed_idx, nv, "fixed_idx")
        both = np.intersect1d(handles, fixed)
        if both.size:
            raise ValueError(f"handle_idx and fixed_idx: vertex {int(both[0])} is in both")
        used = np.zeros(nv, dtype=bool)
        used[f.ravel()] = True
        isolated = np.flatnonzero(~used)
        extra = np.setdiff1d(isolated, np.concatenate([handles, fixed]))
        fixed_all = np.concatenate([fixed, extra])

        if laplacian == "uniform":
            lap = uniform_laplacian(f, nv)
        else:
            lap = cotangent_laplacian(v, f)
        lap = sp.csr_matrix(lap, dtype=np.float64)
        if normalize:
            diag = lap.diagonal()
            bad = used & ~(diag > 0)
            if np.any(bad):
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"LaplacianEditor: the {laplacian} Laplacian has a non-positive diagonal at "
                    f"vertex {i}; cannot normalise (use normalize=False or fix the triangles)"
                )
            inv = np.where(diag > 0, 1.0 / np.where(diag > 0, diag, 1.0), 0.0)
            lap = sp.diags(inv) @ lap
        lap = sp.csr_matrix(lap)

        con = np.concatenate([handles, fixed_all])
        is_con = np.zeros(nv, dtype=bool)
        is_con[con] = True
        # every connected component needs a constrained vertex
        adj = sp.csr_matrix((np.ones(3 * f.shape[0]),
                             (f.ravel(), np.roll(f, -1, axis=1).ravel())), shape=(nv, nv))
        ncomp, label = csgraph.connected_components(adj, directed=False)
        has = np.zeros(ncomp, dtype=bool)
        has[label[con]] = True
        if not np.all(has):
            c = int(np.flatnonzero(~has)[0])
            vtx = int(np.flatnonzero(label == c)[0])
            raise ValueError(
                "LaplacianEditor: the connected part of the mesh containing vertex "
                f"{vtx} has no handle or fixed vertex, so its position is undetermined"
            )

        self.num_vertices = nv
        self.faces = f
        self.verts = v
        self.handle_idx = handles
        self.fixed_idx = fixed_all
        self.laplacian = lap
        self.constraints = constraints
        self.weight = float(weight)
        self._free = np.flatnonzero(~is_con)
        self._con = con
        if constraints == "hard":
            lu_ = lap[:, self._free].tocsc()
            self._l_free = lu_
            self._l_con = lap[:, con].tocsc()
            system = (lu_.T @ lu_).tocsc()
        else:
            sel = sp.csr_matrix((np.ones(con.size), (np.arange(con.size), con)),
                                shape=(con.size, nv))
            self._sel = sel
            system = (lap.T @ lap + self.weight * (sel.T @ sel)).tocsc()
        self._solve = None
        if system.shape[0]:
            try:
                # the system is symmetric positive definite: symmetric mode, diagonal pivots
                self._solve = spla.splu(system, permc_spec="MMD_AT_PLUS_A",
                                        diag_pivot_thresh=0.0,
                                        options={"SymmetricMode": True}).solve
            except RuntimeError as exc:
                raise ValueError(
                    f"LaplacianEditor: the editing system is singular ({exc})"
                ) from exc

    def solve(self, handle_pos: Any, *, source: Any = None) -> np.ndarray:
        """Deform so the handles reach ``handle_pos``.

        Args:
            handle_pos: (H, 3) or (B, H, 3) float handle targets, in ``handle_idx`` order.
            source: optional (V, 3) or (B, V, 3) mesh of the same topology whose Laplacian
                coordinates (and fixed-vertex positions) are kept; default the rest mesh.

        Returns:
            (V, 3) or (B, V, 3) float64 deformed vertices (batched if either input is).

        Raises:
            ValueError: bad shapes, NaN, or batch sizes that differ.
        """
        h = self.handle_idx.size
        hp = check_points(handle_pos, "handle_pos", batched=None, allow_empty=True)
        if hp.shape[-2] != h:
            raise ValueError(
                f"handle_pos: expected {h} positions (one per handle), got shape {hp.shape}"
            )
        src = self.verts if source is None else check_points(source, "source", batched=None)
        if src.shape[-2] != self.num_vertices:
            raise ValueError(
                f"source: expected {self.num_vertices} vertices, got shape {src.shape}"
            )
        batched = hp.ndim == 3 or src.ndim == 3
        hp3 = hp if hp.ndim == 3 else hp[None]
        src3 = src if src.ndim == 3 else src[None]
        if hp3.shape[0] != src3.shape[0] and 1 not in (hp3.shape[0], src3.shape[0]):
            raise ValueError(
                f"handle_pos and source: batch sizes differ ({hp3.shape[0]} and {src3.shape[0]})"
            )
        b = max(hp3.shape[0], src3.shape[0])
        hp3 = np.broadcast_to(hp3, (b, h, 3))
        src3 = np.broadcast_to(src3, (b, self.num_vertices, 3))

        def cols(a: np.ndarray) -> np.ndarray:  # (B, N, 3) -> (N, 3B)
            return np.ascontiguousarray(np.moveaxis(a, 0, 1).reshape(a.shape[1], 3 * b))

        # Solve for the displacement d = x - source: |L x - L source|^2 = |L d|^2, so an
        # unmoved handle set gives d = 0 exactly and round-off scales with the edit, not
        # with the coordinates.
        target = np.concatenate([cols(hp3), cols(src3[:, self.fixed_idx])], axis=0)  # (C, 3B)
        d_con = target - cols(src3[:, self._con])
        out = np.zeros((self.num_vertices, 3 * b))
        if self.constraints == "hard":
            out[self._con] = d_con
            if self._free.size:
                rhs = -(self._l_free.T @ (self._l_con @ d_con))
                out[self._free] = self._solve(rhs).reshape(self._free.size, -1)
        else:
            rhs = self.weight * (self._sel.T @ d_con)
            out[:] = self._solve(rhs).reshape(self.num_vertices, -1)
        out += cols(src3)
        res = np.moveaxis(out.reshape(self.num_vertices, b, 3), 1, 0)  # (B, V, 3)
        return res if batched else res[0]


def laplacian_edit(verts: Any, faces: Any, handle_idx: Any, handle_pos: Any, *,
                   fixed_idx: Any = None, laplacian: str = "uniform", constraints: str = "hard",
                   weight: float = 1e3, normalize: bool = True) -> np.ndarray:
    """One Laplacian edit: move ``handle_idx`` to ``handle_pos``, keep the rest's detail.

    Minimises ``|L x - L v|^2`` with the handles (and ``fixed_idx``) constrained exactly
    (``constraints="hard"``) or by a penalty ``weight * |x_C - c|^2`` ("soft"). See
    :class:`LaplacianEditor` (build one to reuse the factorisation for many edits).

    Args:
        verts: (V, 3) float mesh.
        faces: (F, 3) int triangles.
        handle_idx: (H,) int handle vertices.
        handle_pos: (H, 3) or (B, H, 3) float handle targets.
        fixed_idx: optional (K,) int vertices kept in place.
        laplacian: "uniform" or "cotangent".
        constraints: "hard" or "soft".
        weight: soft-constraint weight.
        normalize: unit-diagonal Laplacian rows.

    Returns:
        (V, 3) or (B, V, 3) float64 deformed vertices.
    """
    editor = LaplacianEditor(verts, faces, handle_idx, fixed_idx=fixed_idx, laplacian=laplacian,
                             constraints=constraints, weight=weight, normalize=normalize)
    return editor.solve(handle_pos)
