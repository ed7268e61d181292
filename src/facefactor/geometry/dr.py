"""The deformation representation (DR) of Gao et al. 2017, as used by Jiang et al. 2019 (§3.1).

For a reference mesh and a deformed mesh of the same topology, the DR feature of vertex i is
9 numbers: the axis-angle vector ``log(R_i)`` (3) and the 6 upper entries of ``S_i`` in the order
``(S_xx, S_xy, S_xz, S_yy, S_yz, S_zz)``, where ``T_i = R_i S_i`` is the polar decomposition
of the vertex's deformation gradient (:mod:`facefactor.geometry.deformation`). The reference
mesh itself has features ``(0, 0, 0, 1, 0, 0, 1, 0, 1)``.

Inverse: rebuild ``T_i = exp(log R_i) S_i`` and solve a sparse least-squares problem for the
positions whose system matrix depends on the reference only, factorised once (SuperLU with a
symmetric minimum-degree ordering and diagonal pivots, an LDL^T-like factorisation;
scikit-sparse's CHOLMOD is not installable here) and reused for every mesh and batch (one
multi-right-hand-side solve). Two formulations (:class:`PoissonSolver`):

- ``inverse="gao"``, Gao et al. 2017 / Jiang supplement C:
  ``min_p sum_ij c_ij |(p_i - p_j) - (T_i + T_j) / 2 (q_i - q_j)|^2`` (``q`` the reference,
  ``c_ij`` its edge weights), whose system matrix is the reference's weighted Laplacian. The
  averaged gradients of a real mesh are not compatible, so its round trip is not exact: 0.019 mm
  mean on the 53 ICT expressions with the default weights (0.020-0.027 mm with the others),
  above the project's 0.01 mm target.
- ``inverse="consistent"`` (default): positions whose own one-ring gradients match ``T`` on the
  equations that are linear in the positions, plus ``gao_weight`` times the Gao energy as a
  regulariser against feature noise. ``gao_weight=0`` is exact to rounding (1e-12 mm); the
  default 1.0 gives 0.0067 mm mean on ICT. Its system couples two-rings, so solves are about
  3x slower than ``"gao"``.

The system is singular (translations): vertex 0 is pinned during the solve and the result is
translated so that its centroid (the plain vertex mean) equals the reference's centroid, or a
given ``centroid``: DR features do not encode translation. A mesh of several connected
components (a face with separate eyeballs) has one translation per component that the features
cannot see: one vertex per component is pinned, and each component's centroid is put at its
offset from the whole mesh's centroid in the reference (so eyeballs rotate and deform with their
features but stay where the reference has them relative to the face).

Rotation branches: ``log`` returns angles in [0, pi], so a vertex rotated by a little more than
pi gets a flipped axis and an angle just under pi, unlike its neighbours. As Gao et al. do, the
features choose per vertex among the equivalent vectors ``(theta + 2 pi k) axis``, ``k`` in
{-1, 0, 1}, the one closest to an already-assigned neighbour, walking a breadth-first spanning
tree from a central reference vertex (only for meshes where some angle exceeds pi / 2; below
that ``k = 0`` is already consistent), or the one closest to given features (``align_to``).

Weights: the DR uses ``"cotangent_clamped"`` edge weights by default (cotangent weights with
obtuse-triangle weights raised to ``0.05 * mean|w|``, so every one-ring matrix is positive
definite), measured best for the Gao round trip on the ICT face among the kinds in
:data:`~facefactor.geometry.deformation.WEIGHT_KINDS` (see ``bench/bench_dr.py``; signed
cotangents were worst, 0.027 mm, with a 9 mm outlier). Geometry is float64; float32 input is
accepted and float64 returned.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ._checks import check_faces, check_vertices
from . import _kernels
from .deformation import (
    DeformationGradients,
    _exp_components,
    _log_components,
    _polar_components,
    _polar_fix,
    _polar_svd,
    edge_weights,
    polar_decomposition_torch,
    rotation_exp_torch,
    rotation_log_torch,
)

__all__ = [
    "FEATURE_NAMES",
    "IDENTITY_FEATURE",
    "DRSolver",
    "PoissonSolver",
    "dr_features",
    "dr_to_vertices",
    "dr_features_torch",
    "dr_to_vertices_torch",
]

#: Names of the 9 DR channels, in order.
FEATURE_NAMES = ("rx", "ry", "rz", "sxx", "sxy", "sxz", "syy", "syz", "szz")
#: The DR feature of an undeformed vertex.
IDENTITY_FEATURE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0])
_S_KEYS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_POLAR_TOL = 1e-4  # closed-form polar where sigma_min^2 > tol sigma_max^2 (else SVD)
_CHUNK = 8192  # elements per vectorised chunk (keeps the temporaries in cache)
_RHS_CHUNK = 3  # right-hand sides per SuperLU solve call (larger blocks measured slower)
#: Solve backends of PoissonSolver: "sparse" (SuperLU, default), "dense64" / "dense32" (explicit
#: inverse of the factorised system: V^2 memory, one BLAS product per batch; faster for batches).
_BACKENDS = ("sparse", "dense64", "dense32")


class PoissonSolver:
    """The factorised least-squares system that turns per-vertex gradients into positions.

    Two formulations, both linear in the gradients ``T`` with a system matrix that depends on
    the reference ``q`` only (factorised here, once):

    - ``method="gao"`` (Gao et al. 2017; Jiang 2019 supplement C): each edge is predicted by the
      average of its end vertices' gradients,
      ``min_p sum_ij c_ij |(p_i - p_j) - (T_i + T_j)/2 (q_i - q_j)|^2``; the system matrix is
      the reference's weighted Laplacian (one-ring: fast solves, smooth). Not exact for the
      gradients of a real mesh (averaged gradients are not compatible): ~0.02 mm mean error on
      the ICT expressions whatever the edge weights (cotangent, clamped, |cot|, uniform).
    - ``method="consistent"`` (default): fit the positions whose own one-ring gradients (the
      operator of :class:`~facefactor.geometry.deformation.DeformationGradients`, the same local
      least squares that defined ``T``) match ``T``:
      ``min_p sum_i a_i |(G_i(p) - T_i) U_i|^2``, with ``G_i(p)`` the edge part of vertex i's
      gradient, ``U_i`` an orthonormal basis of the plane orthogonal to ``h_i = Q_i^-1 nu_i``
      (the direction that only the normal term reaches, which is not linear in ``p``) and
      ``a_i`` the vertex's barycentric area (mean 1). The true mesh satisfies every one of
      these equations, so alone (``gao_weight=0``) the DR round trip is exact to rounding. But
      the one-ring gradient operator is nearly blind to "3-colouring" patterns of a regular
      triangulation (on a symmetric one-ring their gradient vanishes), so alone it amplifies
      high-frequency noise in features that do not come from a mesh. ``gao_weight`` adds the
      Gao energy (both terms scaled by their system's mean diagonal) as a regulariser: with
      the default 1.0 the ICT round trip is ~0.007 mm mean and white feature noise comes out
      ~2x rougher than with pure Gao (~6x with ``gao_weight=0``). Its system couples
      two-rings: about 3x the factor's fill-in of ``"gao"`` and slower solves.

    Args:
        ref_verts: (V, 3) float reference ``q``.
        faces: (F, 3) int.
        weights: edge weight kind (see :data:`~facefactor.geometry.deformation.WEIGHT_KINDS`).
        method: ``"consistent"`` or ``"gao"``.
        gao_weight: weight of the Gao term in ``"consistent"`` (0: exact round trip).
        gradients: for ``"consistent"``, the :class:`DeformationGradients` operator of this
            reference (built with ``weights`` and ``normal_weight`` when not given).
        normal_weight: see :class:`DeformationGradients` (``"consistent"`` only).
        backend: ``"sparse"`` (SuperLU, default) or ``"dense64"`` / ``"dense32"`` (the explicit
            inverse, built from the sparse factor: V^2 memory, one BLAS product per solve).

    Raises:
        ValueError: if the method is unknown or the system is singular.
    """

    def __init__(self, ref_verts, faces, *, weights: str = "cotangent_clamped",
                 method: str = "consistent", gao_weight: float = 1.0,
                 gradients: DeformationGradients | None = None, normal_weight: float = 1.0,
                 backend: str = "sparse"):
        if method not in ("consistent", "gao"):
            raise ValueError(f"expected method 'consistent' or 'gao', got {method!r}")
        if backend not in _BACKENDS:
            raise ValueError(f"expected backend one of {', '.join(_BACKENDS)}, got {backend!r}")
        self.backend = backend
        ref = check_vertices(ref_verts, name="ref_verts")
        f = check_faces(faces, len(ref))
        n = len(ref)
        if n < 2:
            raise ValueError(f"expected at least 2 vertices, got {n}")
        self.method = method
        self.ref_verts, self.faces, self.num_vertices = ref, f, n
        self.centroid = ref.mean(axis=0)
        if not gao_weight >= 0:
            raise ValueError(f"expected gao_weight >= 0, got {gao_weight}")
        self.gao_weight = float(gao_weight)
        e, w = edge_weights(ref, f, weights)
        self._components(e, n)
        lap, rhs = self._gao_system(ref, e, w, n)
        if method == "consistent":
            if gradients is None:
                gradients = DeformationGradients(ref, f, weights=weights, normal_weight=normal_weight)
            elif gradients.num_vertices != n:
                raise ValueError(f"gradients operator has {gradients.num_vertices} vertices, expected {n}")
            lap_c, rhs_c = self._consistent_system(ref, f, gradients)
            sc = 1.0 / lap_c.diagonal().mean()
            sg = self.gao_weight / lap.diagonal().mean()
            lap, rhs = sc * lap_c + sg * lap, sc * rhs_c + sg * rhs
        self.system_matrix = lap.tocsr()
        self._rhs = rhs.tocsr()
        self._rhs.sum_duplicates()
        free = self._free
        reduced = self.system_matrix[free][:, free].tocsc()
        self._lu = splu(reduced, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True})
        # the compiled multi-right-hand-side triangular solves with the same factor (3-5x faster
        # than SuperLU's own solve for a batch's 3B columns; identical to rounding)
        self._csolve = _kernels.LUSolver(self._lu) if _kernels.AVAILABLE else None
        m = n - self.num_components
        probe = self._lu.solve(np.ones(m))
        if not np.isfinite(probe).all():
            raise ValueError("the reference's gradient system is singular")
        self._inverse = None
        if backend != "sparse":
            # The explicit inverse of the reduced SPD system, column by column from the sparse
            # factor: a solve is then one dense matrix product (BLAS, all cores). Memory V^2
            # (180 MB in float32 at V = 6,706); float32 adds ~5e-4 mm to a face's positions.
            dtype = np.float32 if backend == "dense32" else np.float64
            inv = np.empty((m, m), dtype=dtype)
            eye_block = 256
            for c0 in range(0, m, eye_block):
                c1 = min(c0 + eye_block, m)
                e = np.zeros((m, c1 - c0))
                e[np.arange(c0, c1), np.arange(c1 - c0)] = 1.0
                inv[:, c0:c1] = self._lu.solve(e)
            self._inverse = inv

    def _components(self, e: np.ndarray, n: int) -> None:
        """Connected components: one pinned vertex each (its lowest index), and what
        :meth:`_finish` needs to place each component (features carry no translation)."""
        ncomp, labels = sp.csgraph.connected_components(
            sp.csr_matrix((np.ones(e.shape[1]), (e[0], e[1])), shape=(n, n)), directed=False)
        self.num_components = int(ncomp)
        self.component_labels = labels
        if ncomp == 1:
            self._free = slice(1, None)  # vertex 0 pinned; a view, no copies in the solves
            self._comp_mean = None
            self._comp_offset = None
            return
        pins = np.unique(labels, return_index=True)[1]
        self._free = np.setdiff1d(np.arange(n), pins)
        size = np.bincount(labels, minlength=ncomp).astype(np.float64)
        # (ncomp, V) averaging operator over each component's vertices
        self._comp_mean = sp.csr_matrix((1.0 / size[labels], (labels, np.arange(n))), shape=(ncomp, n))
        ref_means = self._comp_mean @ self.ref_verts  # (ncomp, 3)
        self._comp_offset = ref_means - self.centroid  # each component's place relative to the whole

    @staticmethod
    def _gao_system(ref, e, w, n):
        rows = np.concatenate([e[0], e[1], np.arange(n)])
        cols = np.concatenate([e[1], e[0], np.arange(n)])
        deg = np.bincount(e[0], weights=w, minlength=n) + np.bincount(e[1], weights=w, minlength=n)
        lap = sp.csr_matrix((np.concatenate([-w, -w, deg]), (rows, cols)), shape=(n, n))
        # b_i = sum_j c_ij / 2 (T_i + T_j) e_ij, e_ij = q_i - q_j; K acts on T stacked (3V, .)
        src = np.concatenate([e[0], e[1]])
        dst = np.concatenate([e[1], e[0]])
        half = 0.5 * np.concatenate([w, w])[:, None] * (ref[src] - ref[dst])  # (2E, 3)
        krow = np.repeat(src, 3)
        kcol_i = (3 * src[:, None] + np.arange(3)).ravel()
        kcol_j = (3 * dst[:, None] + np.arange(3)).ravel()
        rhs = sp.csr_matrix(
            (np.concatenate([half.ravel(), half.ravel()]),
             (np.concatenate([krow, krow]), np.concatenate([kcol_i, kcol_j]))), shape=(n, 3 * n))
        return lap, rhs

    @staticmethod
    def _consistent_system(ref, f, grads: DeformationGradients):
        n = len(ref)
        h = grads._h
        hn = np.linalg.norm(h, axis=1)
        if grads.normal_weight > 0 and np.all(hn > 0):
            hh = h / hn[:, None]
            # any vector not parallel to hh, then two orthonormal vectors orthogonal to it
            pick = np.where(np.abs(hh[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
            u1 = np.cross(hh, pick)
            u1 /= np.linalg.norm(u1, axis=1, keepdims=True)
            u2 = np.cross(hh, u1)
            basis = np.stack([u1, u2], axis=2)  # (V, 3, 2)
        else:
            basis = np.broadcast_to(np.eye(3), (n, 3, 3))
        r = basis.shape[2]
        # block-diagonal (3V, rV): column (i, beta) holds U_i[:, beta] in rows 3 i .. 3 i + 2
        rows = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, :, None]) + 0 * np.arange(r)
        cols = (r * np.arange(n)[:, None, None] + np.arange(r)[None, None, :]) + 0 * rows
        ub = sp.csr_matrix((basis.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, r * n))
        g = (ub.T @ grads._op).tocsr()  # (rV, V)
        p = ref[f]
        area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        a = np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
        a = a / a.mean()
        wdiag = sp.diags(np.repeat(a, r))
        gtw = (g.T @ wdiag).tocsr()
        lap = (gtw @ g).tocsr()
        lap = 0.5 * (lap + lap.T)
        rhs = (gtw @ ub.T).tocsr()  # (V, 3V)
        return lap, rhs

    def solve_rhs(self, rhs: np.ndarray) -> np.ndarray:
        """Solve ``L x = rhs`` with ``x_0 = 0`` (pinned vertex): (V, K) -> (V, K) float64.

        This linear map is symmetric (its adjoint is itself), which the torch backward uses.
        """
        out = np.zeros_like(rhs)
        k = rhs.shape[1]
        free = self._free
        if self._inverse is not None:
            out[free] = self._inverse @ rhs[free].astype(self._inverse.dtype, copy=False)
            return out
        if self._csolve is not None:
            out[free] = self._csolve(np.ascontiguousarray(rhs[free], dtype=np.float64))
            return out
        sub = rhs[free]
        res = np.empty_like(sub)
        for c0 in range(0, k, _RHS_CHUNK):  # SuperLU is fastest with a few columns at a time
            c1 = min(c0 + _RHS_CHUNK, k)
            res[:, c0:c1] = self._lu.solve(np.asfortranarray(sub[:, c0:c1]))
        out[free] = res
        return out

    def rhs_matrix(self) -> sp.csr_matrix:
        """(V, 3V) sparse ``K`` with ``b[:, (batch, a)] = K @ T_stacked`` where
        ``T_stacked[3 k + c, 3 batch + a] = T_k[a, c]``."""
        return self._rhs

    def _stack(self, t_comp: list[list[np.ndarray]], b: int) -> np.ndarray:
        """Nested (V, B) gradient components -> (3V, 3B) stacked right-hand-side operand."""
        n = self.num_vertices
        out = np.empty((n, 3, b, 3))
        for a in range(3):
            for c in range(3):
                out[:, c, :, a] = t_comp[a][c]
        return out.reshape(3 * n, 3 * b)

    def _finish(self, x: np.ndarray, b: int, centroid) -> np.ndarray:
        """(V, 3B) pinned solution -> (B, V, 3) with the centroid fixed (and, for a mesh of
        several components, each component's centroid at its reference offset from it)."""
        p = x.reshape(self.num_vertices, b, 3).transpose(1, 0, 2)
        if self._comp_mean is None:
            p = p - p.mean(axis=1, keepdims=True)
        else:
            means = (self._comp_mean @ x).reshape(self.num_components, b, 3).transpose(1, 0, 2)
            lab = self.component_labels
            p = p - means[:, lab] + self._comp_offset[lab][None]
        if centroid is None:
            c = self.centroid[None, None]
        else:
            c = np.asarray(centroid, dtype=np.float64)
            if c.shape == (3,):
                c = c[None, None]
            elif c.shape == (b, 3):
                c = c[:, None]
            else:
                raise ValueError(f"expected centroid of shape (3,) or ({b}, 3), got {c.shape}")
        return p + c

    def solve_stacked(self, stacked: np.ndarray, b: int, centroid=None) -> np.ndarray:
        """Positions (B, V, 3) from gradients stacked (3V, 3B) as :meth:`rhs_matrix` expects."""
        return self._finish(self.solve_rhs(self._rhs @ stacked), b, centroid)

    def solve_components(self, t_comp, b: int, centroid=None) -> np.ndarray:
        """Positions (B, V, 3) from gradients given as nested (V, B) components."""
        return self.solve_stacked(self._stack(t_comp, b), b, centroid)

    def solve(self, grads, centroid=None) -> np.ndarray:
        """Positions from per-vertex gradients.

        Args:
            grads: (B, V, 3, 3) or (V, 3, 3) float ``T``.
            centroid: (3,) or (B, 3) vertex mean of the result (default: the reference's).

        Returns:
            (B, V, 3) or (V, 3) float64.
        """
        t = np.asarray(grads, dtype=np.float64)
        single = t.ndim == 3
        if single:
            t = t[None]
        if t.ndim != 4 or t.shape[1:] != (self.num_vertices, 3, 3):
            raise ValueError(
                f"expected gradients of shape (B, {self.num_vertices}, 3, 3), got {np.shape(grads)}")
        b = t.shape[0]
        comp = [[t[:, :, a, c].T for c in range(3)] for a in range(3)]
        out = self.solve_components(comp, b, centroid)
        return out[0] if single else out


class DRSolver:
    """DR features and their inverse for one reference mesh, precomputed and factorised once.

    Args:
        ref_verts: (V, 3) float reference mesh (e.g. the neutral mean face).
        faces: (F, 3) int, consistently oriented.
        weights: edge weights for the gradients and the inverse (see
            :data:`~facefactor.geometry.deformation.WEIGHT_KINDS`).
        normal_weight: weight of the normal term of the gradients (see
            :class:`~facefactor.geometry.deformation.DeformationGradients`).
        inverse: ``"consistent"`` (default) or ``"gao"`` (Gao et al. / Jiang supplement C edge
            averaging); see :class:`PoissonSolver`.
        gao_weight: regularising weight of the Gao term for ``"consistent"`` (0: exact round
            trip, less robust to feature noise).
        backend: ``"sparse"`` (SuperLU solves, default), ``"dense64"`` or ``"dense32"`` (the
            explicit inverse of the factorised system, V^2 memory and a longer build, one BLAS
            product per batch: the fast choice for training loops on one reference).

    Raises:
        ValueError: for isolated vertices or degenerate one-rings (a mesh of several connected
            components is fine: see the module docstring).

    Example::

        solver = DRSolver(neutral, faces)
        feats = solver.features(meshes)        # (B, V, 9)
        back = solver.vertices(feats)          # (B, V, 3), centroid of the reference
    """

    def __init__(self, ref_verts, faces, *, weights: str = "cotangent_clamped",
                 normal_weight: float = 1.0, inverse: str = "consistent",
                 gao_weight: float = 1.0, backend: str = "sparse"):
        self.gradients = DeformationGradients(ref_verts, faces, weights=weights,
                                              normal_weight=normal_weight)
        self.ref_verts = self.gradients.ref_verts
        self.faces = self.gradients.faces
        self.num_vertices = self.gradients.num_vertices
        self.poisson = PoissonSolver(self.ref_verts, self.faces, weights=weights, method=inverse,
                                     gao_weight=gao_weight, gradients=self.gradients, backend=backend)
        self._bfs = None
        self._torch_cache: dict = {}

    # -- forward -------------------------------------------------------------------------------
    def features(self, verts, *, align_to=None, consistent: bool = True) -> np.ndarray:
        """DR features of deformed meshes.

        Args:
            verts: (B, V, 3) or (V, 3) float.
            align_to: optional (V, 9) or (B, V, 9) features; each vertex's rotation branch is
                chosen closest to these (e.g. to interpolate between two large rotations).
            consistent: choose rotation branches consistent over the one-rings (module
                docstring); False returns every angle in [0, pi].

        Returns:
            (B, V, 9) or (V, 9) float64.
        """
        v, single = self.gradients._check(verts)
        b, n = v.shape[0], self.num_vertices
        if _kernels.AVAILABLE:
            feats = self._features_compiled(v)
        else:
            feats = self._features_numpy(v)
        if align_to is not None:
            ref = np.asarray(align_to, dtype=np.float64)
            if ref.shape[-2:] != (n, 9) or ref.ndim not in (2, 3):
                raise ValueError(f"expected align_to of shape ({n}, 9) or (B, {n}, 9), got {ref.shape}")
            target = np.broadcast_to(ref[..., :3], feats[..., :3].shape)
            feats[..., :3] = _closest_branch(feats[..., :3], target)
        elif consistent:
            feats = self._make_consistent(feats, copy=False)
        feats = np.ascontiguousarray(feats)
        return feats[0] if single else feats

    def _features_compiled(self, v: np.ndarray) -> np.ndarray:
        """(B, V, 9) features by the C kernel; SVD fallback for the flagged entries."""
        g = self.gradients
        y, nu = g.parts(v)
        feats, bad = _kernels.features(y, nu, g._h, _POLAR_TOL)
        if bad.any():
            i, k = np.nonzero(bad)
            t = y[:, i, :, k].transpose(0, 2, 1)  # (K, 3 [a], 3 [c])
            if nu is not None:
                t = t + nu[i, :, k][:, :, None] * g._h[i][:, None, :]
            rot, s = _polar_svd(t)
            w = _log_components([[rot[:, a, c] for c in range(3)] for a in range(3)])
            feats[k, i, 0], feats[k, i, 1], feats[k, i, 2] = w
            for j, (a, c) in enumerate(_S_KEYS):
                feats[k, i, 3 + j] = s[:, a, c]
        return feats

    def _features_numpy(self, v: np.ndarray) -> np.ndarray:
        """(B, V, 9) features by vectorised NumPy (the reference path)."""
        b, n = v.shape[0], self.num_vertices
        t = self.gradients.components(v)  # nested (V, B)
        flat = [[np.ascontiguousarray(x).reshape(-1) for x in row] for row in t]
        out = np.empty((n * b, 9))
        total = n * b
        for s0 in range(0, total, _CHUNK):
            sl = slice(s0, min(s0 + _CHUNK, total))
            tc = [[x[sl] for x in row] for row in flat]
            rot, s, ok = _polar_components(tc)
            _polar_fix(tc, rot, s, ok)
            w = _log_components(rot)
            blk = out[sl]
            blk[:, 0], blk[:, 1], blk[:, 2] = w
            for k, key in enumerate(_S_KEYS):
                blk[:, 3 + k] = s[key]
        return np.ascontiguousarray(out.reshape(n, b, 9).transpose(1, 0, 2))

    def _bfs_levels(self):
        """``(roots, levels, order, parents)``: breadth-first levels ``[(kids, parents), ...]``
        from a central root of every connected component (depth 1 first), and the same walk
        flattened to int64 arrays (for the compiled branch walk)."""
        if self._bfs is None:
            n = self.num_vertices
            e = self.gradients.edges
            adj = sp.csr_matrix((np.ones(2 * e.shape[1]), (np.r_[e[0], e[1]], np.r_[e[1], e[0]])),
                                shape=(n, n))
            labels = self.poisson.component_labels
            depth = np.zeros(n, dtype=np.int64)
            parent = np.full(n, -1, dtype=np.int64)
            roots = []
            for c in range(self.poisson.num_components):
                idx = np.flatnonzero(labels == c)
                pts = self.ref_verts[idx]
                root = int(idx[np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1))])
                roots.append(root)
                order, pred = sp.csgraph.breadth_first_order(adj, root, directed=False)
                for v in order[1:]:
                    depth[v] = depth[pred[v]] + 1
                parent[order[1:]] = pred[order[1:]]
            levels = []
            for d in range(1, int(depth.max()) + 1):
                kids = np.flatnonzero(depth == d)
                levels.append((kids, parent[kids]))
            order = np.concatenate([k for k, _ in levels] or [np.empty(0, np.int64)]).astype(np.int64)
            self._bfs = (roots, levels, order, parent[order])
        return self._bfs

    def _make_consistent(self, feats: np.ndarray, *, copy: bool = True) -> np.ndarray:
        """Rotation branches consistent over the one-rings (module docstring); ``copy=False``
        updates a C-contiguous ``feats`` in place."""
        theta2 = np.einsum("bvk,bvk->bv", feats[..., :3], feats[..., :3])
        need = np.flatnonzero(theta2.max(axis=1) > (0.5 * np.pi) ** 2)
        if need.size == 0:
            return feats
        if copy or not feats.flags.c_contiguous:
            feats = np.array(feats, dtype=np.float64, order="C")
        _, levels, order, parents = self._bfs_levels()
        if _kernels.AVAILABLE:
            for m in need:  # contiguous (1, V, 9) views: walked in place
                _kernels.branch_walk(feats[m:m + 1], order, parents)
            return feats
        w = feats[need, :, :3]  # (K, V, 3)
        for kids, parents in levels:
            w[:, kids] = _closest_branch(w[:, kids], w[:, parents])
        feats[need, :, :3] = w
        return feats

    def gradient_components(self, feats: np.ndarray):
        """Nested (V, B) components of ``T = exp(log R) S`` from validated (B, V, 9) features."""
        b, n = feats.shape[0], self.num_vertices
        fv = np.ascontiguousarray(feats.transpose(1, 0, 2)).reshape(n * b, 9)
        t = [[np.empty(n * b) for _ in range(3)] for _ in range(3)]
        for s0 in range(0, n * b, _CHUNK):
            sl = slice(s0, min(s0 + _CHUNK, n * b))
            f = fv[sl]
            r = _exp_components(f[:, 0], f[:, 1], f[:, 2])
            s00, s01, s02, s11, s12, s22 = (f[:, k] for k in range(3, 9))
            srows = ((s00, s01, s02), (s01, s11, s12), (s02, s12, s22))
            for a in range(3):
                ra0, ra1, ra2 = r[a]
                for c in range(3):
                    t[a][c][sl] = ra0 * srows[0][c] + ra1 * srows[1][c] + ra2 * srows[2][c]
        return [[x.reshape(n, b) for x in row] for row in t]

    def _check_feats(self, feats) -> tuple[np.ndarray, bool]:
        f = np.asarray(feats)
        if not (np.issubdtype(f.dtype, np.floating) or np.issubdtype(f.dtype, np.integer)):
            raise TypeError(f"expected numeric DR features, got dtype {f.dtype}")
        f = f.astype(np.float64, copy=False)
        single = f.ndim == 2
        if single:
            f = f[None]
        if f.ndim != 3 or f.shape[1:] != (self.num_vertices, 9):
            raise ValueError(
                f"expected DR features of shape (B, {self.num_vertices}, 9), got {np.shape(feats)}")
        if not np.isfinite(f).all():
            raise ValueError("DR features have non-finite values")
        return f, single

    # -- inverse -------------------------------------------------------------------------------
    def vertices(self, feats, *, centroid=None) -> np.ndarray:
        """Vertices from DR features (the least-squares inverse).

        Args:
            feats: (B, V, 9) or (V, 9) float.
            centroid: (3,) or (B, 3) vertex mean of the result (default: the reference's).

        Returns:
            (B, V, 3) or (V, 3) float64.
        """
        f, single = self._check_feats(feats)
        if _kernels.AVAILABLE:
            stacked = _kernels.stack_t(np.ascontiguousarray(f))
            out = self.poisson.solve_stacked(stacked, f.shape[0], centroid)
        else:
            out = self.poisson.solve_components(self.gradient_components(f), f.shape[0], centroid)
        return out[0] if single else out

    # -- torch ---------------------------------------------------------------------------------
    def _torch_buffers(self, dtype, device):
        import torch

        from .laplacian import to_torch_sparse

        key = (dtype, str(device))
        if key not in self._torch_cache:
            g = self.gradients
            self._torch_cache[key] = {
                "op": to_torch_sparse(g._op, dtype=dtype, device=device),
                "rhs": to_torch_sparse(self.poisson._rhs, dtype=dtype, device=device),
                "h": torch.as_tensor(g._h, dtype=dtype, device=device),
                "faces": torch.as_tensor(self.faces, device=device),
                "centroid": torch.as_tensor(self.poisson.centroid, dtype=dtype, device=device),
            }
            ps = self.poisson
            if ps.num_components > 1:
                lab = ps.component_labels
                self._torch_cache[key].update(
                    labels=torch.as_tensor(lab, dtype=torch.long, device=device),
                    sizes=torch.as_tensor(np.bincount(lab, minlength=ps.num_components), dtype=dtype,
                                          device=device),
                    offset=torch.as_tensor(ps._comp_offset, dtype=dtype, device=device))
        return self._torch_cache[key]


def _closest_branch(w: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Among ``(theta + 2 pi k) axis``, k in {-1, 0, 1}, the vector closest to ``target``."""
    theta = np.linalg.norm(w, axis=-1, keepdims=True)
    axis = np.divide(w, theta, out=np.zeros_like(w), where=theta > 0)
    best = w
    best_d = np.sum((w - target) ** 2, axis=-1)
    for k in (-1, 1):
        cand = w + (2.0 * np.pi * k) * axis
        d = np.sum((cand - target) ** 2, axis=-1)
        better = d < best_d - 1e-12
        best = np.where(better[..., None], cand, best)
        best_d = np.where(better, d, best_d)
    return best


def dr_features(ref_verts, faces, verts, **kwargs) -> np.ndarray:
    """DR features (B, V, 9) of ``verts`` (B, V, 3) or (V, 9) of (V, 3), relative to ``ref_verts``.

    Builds a :class:`DRSolver` (reuse one for repeated calls). Keyword arguments go to
    :meth:`DRSolver.features`.

    Args:
        ref_verts: (V, 3) float reference mesh.
        faces: (F, 3) int.
        verts: (B, V, 3) or (V, 3) float deformed meshes.

    Returns:
        (B, V, 9) or (V, 9) float64.
    """
    return DRSolver(ref_verts, faces).features(verts, **kwargs)


def dr_to_vertices(ref_verts, faces, feats, *, centroid=None) -> np.ndarray:
    """Vertices (B, V, 3) (or (V, 3)) from DR features (B, V, 9) (or (V, 9)).

    Builds a :class:`DRSolver` (reuse one for repeated calls: the factorisation is the
    expensive part). The result's centroid is the reference's unless ``centroid`` is given.
    """
    return DRSolver(ref_verts, faces).vertices(feats, centroid=centroid)


# ----------------------------------------------------------------------------------------------
# torch

_SOLVE_FN = None


def _solve_function():
    """The torch.autograd.Function for the pinned Poisson solve (built lazily: torch is optional
    at import time)."""
    global _SOLVE_FN
    if _SOLVE_FN is None:
        import torch

        class _PoissonSolve(torch.autograd.Function):
            """``x = A^+ b`` (pinned, symmetric): backward is the same solve of the gradient."""

            @staticmethod
            def forward(ctx, rhs, solver):
                ctx.solver = solver
                x = solver.solve_rhs(rhs.detach().cpu().numpy().astype(np.float64))
                return torch.from_numpy(x).to(dtype=rhs.dtype, device=rhs.device)

            @staticmethod
            def backward(ctx, grad):
                g = ctx.solver.solve_rhs(grad.detach().cpu().numpy().astype(np.float64))
                return torch.from_numpy(g).to(dtype=grad.dtype, device=grad.device), None

        _SOLVE_FN = _PoissonSolve
    return _SOLVE_FN


def _check_torch(x, name: str, last: tuple[int, ...]):
    import torch

    if not isinstance(x, torch.Tensor):
        raise TypeError(f"expected {name} as a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 3 or tuple(x.shape[1:]) != last:
        raise ValueError(f"expected {name} of shape (B, {', '.join(map(str, last))}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"expected floating-point {name}, got {x.dtype}")


def dr_to_vertices_torch(solver: DRSolver, feats, centroid=None):
    """Differentiable DR inverse: (B, V, 9) tensor -> (B, V, 3) tensor.

    ``T = exp(log R) S`` and the right-hand side are torch operations; the factorised solve is a
    ``torch.autograd.Function`` whose backward reuses the same factorisation (the pinned solve
    is symmetric, so the adjoint of ``x = A^+ b`` is ``A^+ grad``). Runs on the CPU solver;
    tensors on other devices are moved for the solve and back.

    Args:
        solver: a :class:`DRSolver`.
        feats: (B, V, 9) float tensor.
        centroid: optional (3,) or (B, 3) tensor; default the reference's centroid.

    Returns:
        (B, V, 3) tensor of ``feats``' dtype and device.
    """
    import torch

    n = solver.num_vertices
    _check_torch(feats, "feats", (n, 9))
    buf = solver._torch_buffers(feats.dtype, feats.device)
    b = feats.shape[0]
    rot = rotation_exp_torch(feats[..., :3])  # (B, V, 3, 3)
    s00, s01, s02, s11, s12, s22 = feats[..., 3:].unbind(-1)
    smat = torch.stack([torch.stack([s00, s01, s02], -1), torch.stack([s01, s11, s12], -1),
                        torch.stack([s02, s12, s22], -1)], -2)
    t = rot @ smat  # (B, V, 3, 3) [batch, k, a, c]
    stacked = t.permute(1, 3, 0, 2).reshape(3 * n, 3 * b)  # [3k + c, 3 batch + a]
    rhs = torch.sparse.mm(buf["rhs"], stacked)  # (V, 3B)
    x = _solve_function().apply(rhs, solver.poisson)
    p = x.reshape(n, b, 3).permute(1, 0, 2)
    if "labels" in buf:  # several components: each at its reference offset (PoissonSolver._finish)
        lab = buf["labels"]
        sums = torch.zeros(b, len(buf["sizes"]), 3, dtype=p.dtype, device=p.device).index_add(1, lab, p)
        p = p - (sums / buf["sizes"][None, :, None])[:, lab] + buf["offset"][lab][None]
    else:
        p = p - p.mean(dim=1, keepdim=True)
    c = buf["centroid"] if centroid is None else torch.as_tensor(centroid).to(p)
    if c.ndim == 1:
        c = c[None]
    return p + c[:, None, :]


def dr_features_torch(solver: DRSolver, verts, consistent: bool = True):
    """Differentiable DR forward: (B, V, 3) tensor -> (B, V, 9) tensor.

    The same maths as :meth:`DRSolver.features` in torch (the polar decomposition by scaled
    Newton iterations, see :func:`~facefactor.geometry.deformation.polar_decomposition_torch`);
    the rotation branches are chosen like the numpy version (no gradient flows through that
    discrete choice).

    Args:
        solver: a :class:`DRSolver`.
        verts: (B, V, 3) float tensor.
        consistent: as in :meth:`DRSolver.features`.

    Returns:
        (B, V, 9) tensor of ``verts``' dtype and device.
    """
    import torch

    n = solver.num_vertices
    _check_torch(verts, "verts", (n, 3))
    buf = solver._torch_buffers(verts.dtype, verts.device)
    b = verts.shape[0]
    x = verts.permute(1, 0, 2).reshape(n, 3 * b)
    y = torch.sparse.mm(buf["op"], x).reshape(n, 3, b, 3)  # [i, c, batch, a]
    t = y.permute(2, 0, 3, 1)  # (B, V, 3, 3) [batch, i, a, c]
    g = solver.gradients
    if g.normal_weight > 0:
        f = buf["faces"]
        p = verts[:, f]  # (B, F, 3, 3)
        fn = torch.linalg.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0], dim=-1)
        nrm = torch.zeros_like(verts)
        for k in range(3):
            nrm = nrm.index_add(1, f[:, k], fn)
        length2 = (nrm * nrm).sum(-1, keepdim=True)
        pos = length2 > 0
        nu = torch.where(pos, nrm / torch.where(pos, length2, torch.ones_like(length2)) ** 0.25,
                         torch.zeros_like(nrm))
        t = t + nu[..., :, None] * buf["h"][None, :, None, :]
    rot, s = polar_decomposition_torch(t)
    w = rotation_log_torch(rot)
    if consistent:
        with torch.no_grad():
            w_np = w.detach().cpu().numpy().astype(np.float64)
            fake = np.zeros(w_np.shape[:-1] + (9,))
            fake[..., :3] = w_np
            shift = solver._make_consistent(fake)[..., :3] - w_np
            theta = np.linalg.norm(w_np, axis=-1)
            k = np.rint(np.sum(shift * w_np, axis=-1) / np.maximum(2.0 * np.pi * theta, 1e-300))
        if np.any(k != 0):
            kt = torch.from_numpy(k).to(w)
            norm = torch.where(kt != 0, w.norm(dim=-1), torch.ones_like(kt))
            lifted = w * (1.0 + 2.0 * np.pi * kt / norm)[..., None]
            w = torch.where((kt != 0)[..., None], lifted, w)
    iu = [s[..., a, c] for a, c in _S_KEYS]
    return torch.cat([w, torch.stack(iu, -1)], dim=-1)
