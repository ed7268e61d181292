"""Per-vertex deformation gradients, polar decomposition and rotation log / exp (numpy and torch).

The deformation gradient ``T_i`` of vertex i from a reference mesh (positions ``p``) to a
deformed mesh (``p'``) of the same topology is the 3x3 matrix minimising the one-ring energy
(Jiang et al. 2019, eq. 2; Gao et al. 2017)::

    E(T_i) = sum_{j in N(i)} c_ij |(p'_i - p'_j) - T_i (p_i - p_j)|^2
             + w_n |nu'_i - T_i nu_i|^2

with ``c_ij`` edge weights of the *reference* (see :data:`WEIGHT_KINDS`). The second term is
the normal trick of Sumner & Popovic 2004: ``nu_i = n_i / sqrt|n_i|`` with ``n_i`` the
area-weighted vertex normal (the sum of the incident faces' edge cross products), on the
reference and on the deformed mesh. A one-ring that lies in a plane (a flat patch, a boundary
vertex) has a rank-2 ``sum c e e^T``; the normal term makes the problem well posed, and because
``nu`` rotates with the surface and scales like an edge, a rigid motion ``p' = R p + t`` gives
``T_i = R`` exactly and a uniform scaling ``p' = s p`` gives ``T_i = s I`` exactly. The solution
is ``T_i = (sum c e' e^T + w_n nu' nu^T)(sum c e e^T + w_n nu nu^T)^-1``; the reference's inverse
3x3 is precomputed once, so ``T`` (up to the normal term) is one sparse product with ``p'``.

Polar decomposition ``T = R S`` (``R`` a proper rotation, ``S`` symmetric) is computed in
closed form: the eigenvalues of ``C = T^T T`` by the trigonometric formula, ``S = sqrt(C)``
from its invariants by Cayley-Hamilton (no eigenvectors, so it stays exact where eigenvalues
repeat, as for near-rigid motion), ``R = T S^-1``. Ill-conditioned or reflected (``det T <= 0``)
matrices fall back to SVD; for ``det T < 0``, ``R`` stays a rotation and ``S`` gets one negative
eigenvalue (the smallest singular value negated).

Geometry is float64: float32 input is accepted and float64 returned.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ._checks import check_faces, check_vertices
from . import _kernels
from .laplacian import cotangent_weights
from .topology import edges, isolated_vertices

__all__ = [
    "WEIGHT_KINDS",
    "DeformationGradients",
    "deformation_gradients",
    "polar_decomposition",
    "rotation_log",
    "rotation_exp",
    "polar_decomposition_torch",
    "rotation_log_torch",
    "rotation_exp_torch",
    "vertex_normals",
]

#: Edge weight kinds for the one-ring energy:
#: ``"cotangent"`` (signed ``(cot a + cot b) / 2``, as in Jiang eq. 2), ``"cotangent_abs"``
#: (its absolute value), ``"cotangent_clamped"`` (``max(w, 0.05 * mean|w|)``: obtuse-triangle
#: weights raised to a small positive floor) and ``"uniform"`` (all 1).
WEIGHT_KINDS = ("cotangent", "cotangent_abs", "cotangent_clamped", "uniform")


def edge_weights(ref_verts: np.ndarray, faces: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """``(edges (2, E), weights (E,))`` of the given kind (see :data:`WEIGHT_KINDS`)."""
    if kind not in WEIGHT_KINDS:
        raise ValueError(f"expected weights in {WEIGHT_KINDS}, got {kind!r}")
    if kind == "uniform":
        e = edges(faces)
        return e, np.ones(e.shape[1])
    e, w = cotangent_weights(ref_verts, faces)
    if kind == "cotangent_abs":
        w = np.abs(w)
    elif kind == "cotangent_clamped":
        w = np.maximum(w, 0.05 * np.mean(np.abs(w)))
    return e, w


def _face_incidence(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(V, F) 0/1 matrix: vertex i is a corner of face f."""
    rows = faces.ravel()
    cols = np.repeat(np.arange(len(faces)), 3)
    return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, len(faces)))


def vertex_normals(verts, faces, *, normalize: bool = True) -> np.ndarray:
    """Area-weighted vertex normals.

    Args:
        verts: (V, 3) or (B, V, 3) float.
        faces: (F, 3) int, consistently oriented.
        normalize: return unit vectors (zero where the normal vanishes); otherwise the raw sum
            of the incident faces' cross products (length twice the incident area).

    Returns:
        float64 array shaped like ``verts``.
    """
    v = check_vertices(verts, batched=None)
    f = check_faces(faces, v.shape[-2])
    vb = v.reshape(-1, v.shape[-2], 3)
    p = vb[:, f]  # (B, F, 3, 3)
    fn = np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0])  # (B, F, 3)
    inc = _face_incidence(f, v.shape[-2])
    out = np.stack([inc @ fn[b] for b in range(vb.shape[0])]).reshape(v.shape)
    if normalize:
        nrm = np.linalg.norm(out, axis=-1, keepdims=True)
        out = np.divide(out, nrm, out=np.zeros_like(out), where=nrm > 0)
    return out


class DeformationGradients:
    """Deformation gradients of meshes relative to one reference, with the reference precomputed.

    Builds the reference's edge weights, normal vectors and inverse one-ring matrices once;
    each call then costs one sparse product and a few vectorised operations per batch.

    Args:
        ref_verts: (V, 3) float reference positions.
        faces: (F, 3) int, consistently oriented (normals are used).
        weights: edge weight kind, one of :data:`WEIGHT_KINDS`.
        normal_weight: ``w_n`` of the normal term (0 disables it; then every one-ring must span
            3D, which flat or boundary one-rings do not).

    Raises:
        ValueError: for isolated vertices (no one-ring), or a vertex whose one-ring matrix is
            singular (all neighbours collinear with it and no usable normal), naming the vertex.
    """

    def __init__(self, ref_verts, faces, *, weights: str = "cotangent_clamped",
                 normal_weight: float = 1.0):
        ref = check_vertices(ref_verts, name="ref_verts")
        f = check_faces(faces, len(ref))
        n = len(ref)
        iso = isolated_vertices(f, n)
        if iso.size:
            raise ValueError(
                f"ref_verts has {iso.size} isolated vertices (in no face), first {iso[0]}: "
                "a deformation gradient needs a one-ring")
        if not normal_weight >= 0:
            raise ValueError(f"expected normal_weight >= 0, got {normal_weight}")
        self.ref_verts = ref
        self.faces = f
        self._faces64 = np.ascontiguousarray(f, dtype=np.int64)
        self.num_vertices = n
        self.weight_kind = weights
        self.normal_weight = float(normal_weight)
        e, w = edge_weights(ref, f, weights)
        self.edges, self.weights = e, w
        self._incidence = _face_incidence(f, n)
        nu = self._nu(ref[None])[0]  # (V, 3)
        self.ref_nu = nu
        ev = ref[e[0]] - ref[e[1]]  # (E, 3): e_ij = p_i - p_j, i = e[0]
        outer = w[:, None, None] * ev[:, :, None] * ev[:, None, :]
        q = np.zeros((n, 3, 3))
        np.add.at(q, e[0], outer)
        np.add.at(q, e[1], outer)
        q += self.normal_weight * nu[:, :, None] * nu[:, None, :]
        eig = np.linalg.eigvalsh(q)
        scale = np.abs(eig).max(axis=1)
        bad = np.flatnonzero(np.abs(eig).min(axis=1) <= 1e-10 * np.maximum(scale, 1e-300))
        if bad.size:
            raise ValueError(
                f"the one-ring matrix of {bad.size} reference vertices is singular, first vertex "
                f"{bad[0]} (degenerate one-ring: zero-area faces or collinear neighbours)")
        self.ref_matrix = q
        qinv = np.linalg.inv(q)  # (V, 3, 3)
        self.ref_matrix_inv = qinv
        # directed one-ring terms g_ij = c_ij Q_i^-1 e_ij for i -> j (both directions of each edge)
        src = np.concatenate([e[0], e[1]])
        dst = np.concatenate([e[1], e[0]])
        evd = np.concatenate([ev, -ev])
        g = np.concatenate([w, w])[:, None] * np.einsum("kab,kb->ka", qinv[src], evd)  # (2E, 3)
        # T_i[a, b] = sum_j (p'_i - p'_j)[a] g_ij[b] + nu'_i[a] h_i[b]:  row 3 i + b, column vertex
        rows = np.concatenate([3 * src[:, None] + np.arange(3), 3 * src[:, None] + np.arange(3)])
        cols = np.concatenate([np.repeat(src[:, None], 3, axis=1), np.repeat(dst[:, None], 3, axis=1)])
        vals = np.concatenate([g, -g])
        op = sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n, n))
        op.sum_duplicates()
        self._op = op
        # the same rows ordered column-major, (c, i): products then give contiguous components
        self._op_bmajor = op[(3 * np.arange(n)[None, :] + np.arange(3)[:, None]).ravel()].tocsr()
        self._h = self.normal_weight * np.einsum("vab,vb->va", qinv, nu)  # (V, 3)

    def _nu(self, verts: np.ndarray) -> np.ndarray:
        """(B, V, 3): ``n / sqrt|n|`` with ``n`` the raw area-weighted vertex normal."""
        b = verts.shape[0]
        x = np.ascontiguousarray(verts.transpose(1, 2, 0)).reshape(self.num_vertices, 3 * b)
        return self._nu_stacked(x, b).transpose(2, 0, 1)

    def _nu_stacked(self, x: np.ndarray, b: int) -> np.ndarray:
        """``nu`` from stacked positions ``x`` (V, 3B) [vertex, a * B + batch] -> (V, 3, B)."""
        if _kernels.AVAILABLE:
            return _kernels.nu(np.ascontiguousarray(x, dtype=np.float64), self._faces64, b)
        f = self.faces
        p0 = x[f[:, 0]]
        e1 = (x[f[:, 1]] - p0).reshape(-1, 3, b)
        e2 = (x[f[:, 2]] - p0).reshape(-1, 3, b)
        fn = np.empty_like(e1)
        a1, a2, a3 = e1[:, 0], e1[:, 1], e1[:, 2]
        b1, b2, b3 = e2[:, 0], e2[:, 1], e2[:, 2]
        fn[:, 0] = a2 * b3 - a3 * b2
        fn[:, 1] = a3 * b1 - a1 * b3
        fn[:, 2] = a1 * b2 - a2 * b1
        nrm = (self._incidence @ fn.reshape(len(f), 3 * b)).reshape(self.num_vertices, 3, b)
        sq = nrm[:, 0] * nrm[:, 0] + nrm[:, 1] * nrm[:, 1] + nrm[:, 2] * nrm[:, 2]  # (V, B)
        with np.errstate(divide="ignore"):
            inv = np.where(sq > 0, 1.0 / np.sqrt(np.sqrt(sq)), 0.0)
        nrm *= inv[:, None, :]
        return nrm

    def _check(self, verts) -> tuple[np.ndarray, bool]:
        v = check_vertices(verts, batched=None)
        single = v.ndim == 2
        if single:
            v = v[None]
        if v.shape[1] != self.num_vertices:
            raise ValueError(
                f"expected verts with V={self.num_vertices} vertices, got shape {v.shape}")
        return v, single

    def components(self, verts: np.ndarray) -> list[list[np.ndarray]]:
        """``T`` as a 3x3 nested list of (V, B) float64 arrays (``T[a][b][i, k]`` = entry (a, b)
        of mesh k's vertex i); ``verts`` must be a validated (B, V, 3) float64 array."""
        y, nu = self.parts(verts)
        if nu is not None:
            h = self._h
            return [[y[c, :, a] + nu[:, a] * h[:, c, None] for c in range(3)] for a in range(3)]
        return [[np.ascontiguousarray(y[c, :, a]) for c in range(3)] for a in range(3)]

    def parts(self, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """The two terms of ``T`` for validated (B, V, 3) float64 ``verts``: the one-ring
        product ``y`` (3, V, 3, B) ``[column c, i, row a, batch]`` and the normal vectors ``nu``
        (V, 3, B) (None without the normal term), so that
        ``T_i[a, c] = y[c, i, a, k] + nu[i, a, k] * h[i, c]`` (``h = self._h``)."""
        b = verts.shape[0]
        n = self.num_vertices
        x = np.ascontiguousarray(verts.transpose(1, 2, 0)).reshape(n, 3 * b)  # [i, a * B + batch]
        y = (self._op_bmajor @ x).reshape(3, n, 3, b)  # [column c, i, row a, batch]
        nu = self._nu_stacked(x, b) if self.normal_weight > 0 else None  # (V, 3, B)
        return y, nu

    def __call__(self, verts) -> np.ndarray:
        """Deformation gradients.

        Args:
            verts: (B, V, 3) or (V, 3) float deformed positions.

        Returns:
            (B, V, 3, 3) or (V, 3, 3) float64 ``T``.
        """
        v, single = self._check(verts)
        t = self.components(v)
        out = np.stack([np.stack(row, axis=-1) for row in t], axis=-2)  # (V, B, 3, 3)
        out = out.transpose(1, 0, 2, 3)
        return out[0] if single else out


def deformation_gradients(ref_verts, faces, verts, *, weights: str = "cotangent_clamped",
                          normal_weight: float = 1.0) -> np.ndarray:
    """Per-vertex deformation gradients ``T_i`` from ``ref_verts`` to ``verts`` (Jiang eq. 2).

    See :class:`DeformationGradients` (reuse it to amortise the reference's precomputation).

    Args:
        ref_verts: (V, 3) float.
        faces: (F, 3) int.
        verts: (B, V, 3) or (V, 3) float.
        weights: one of :data:`WEIGHT_KINDS`.
        normal_weight: weight of the normal term.

    Returns:
        (B, V, 3, 3) or (V, 3, 3) float64.
    """
    return DeformationGradients(ref_verts, faces, weights=weights, normal_weight=normal_weight)(verts)


# ----------------------------------------------------------------------------------------------
# polar decomposition (numpy, closed form on component arrays)

def _gram(m):
    """The entries 00, 11, 22, 01, 02, 12 of ``M^T M`` for a 3x3 nested list ``m`` of arrays."""
    def dot(a: int, b: int):
        return m[0][a] * m[0][b] + m[1][a] * m[1][b] + m[2][a] * m[2][b]

    return dot(0, 0), dot(1, 1), dot(2, 2), dot(0, 1), dot(0, 2), dot(1, 2)


def _polar_components(t, *, tol: float = 1e-4):
    """Closed-form polar decomposition on a 3x3 nested list of equally shaped arrays.

    Returns ``(r, s, ok)``: nested lists of the rotation and the 6 upper entries of ``S`` as
    ``s[(a, b)]``, and a boolean mask of entries where the closed form is reliable (``det T > 0``
    and ``sigma_min^2 > tol * sigma_max^2``); the others need the SVD fallback.
    """
    t00, t01, t02 = t[0]
    t10, t11, t12 = t[1]
    t20, t21, t22 = t[2]
    c00, c11, c22, c01, c02, c12 = _gram(t)  # C = T^T T
    det_t = (t00 * (t11 * t22 - t12 * t21) - t01 * (t10 * t22 - t12 * t20)
             + t02 * (t10 * t21 - t11 * t20))
    # eigenvalues of C (trigonometric formula on the deviator)
    q = (c00 + c11 + c22) / 3.0
    b00, b11, b22 = c00 - q, c11 - q, c22 - q
    off = c01 * c01 + c02 * c02 + c12 * c12
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0
    p = np.sqrt(p2)
    det_b = b00 * (b11 * b22 - c12 * c12) - c01 * (c01 * b22 - c12 * c02) + c02 * (c01 * c12 - b11 * c02)
    tiny = p2 <= 1e-30 * q * q
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(tiny, 0.0, det_b / (2.0 * p2 * p))
    np.clip(r, -1.0, 1.0, out=r)
    cphi = np.cos(np.arccos(r) / 3.0)  # phi in [0, pi/3]
    sphi = np.sqrt(np.maximum(1.0 - cphi * cphi, 0.0))
    lam1 = q + 2.0 * p * cphi
    lam3 = q - p * (cphi + np.sqrt(3.0) * sphi)  # q + 2 p cos(phi + 2 pi / 3)
    lam2 = 3.0 * q - lam1 - lam3
    ok = (det_t > 0) & (lam3 > tol * lam1)
    m1 = np.sqrt(np.maximum(lam1, 0.0))
    m2 = np.sqrt(np.maximum(lam2, 0.0))
    m3 = np.sqrt(np.maximum(lam3, 0.0))
    i1 = m1 + m2 + m3
    i2 = m1 * m2 + m2 * m3 + m3 * m1
    i3 = m1 * m2 * m3
    den = (m1 + m2) * (m2 + m3) * (m1 + m3)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_den = np.where(ok, 1.0 / den, 0.0)
        inv_i3 = np.where(ok, 1.0 / i3, 0.0)
    d00, d11, d22, d01, d02, d12 = _gram([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]])  # C^2 = C^T C
    k1 = i1 * i1 - i2
    k0 = i1 * i3
    s00 = (k1 * c00 - d00 + k0) * inv_den
    s11 = (k1 * c11 - d11 + k0) * inv_den
    s22 = (k1 * c22 - d22 + k0) * inv_den
    s01 = (k1 * c01 - d01) * inv_den
    s02 = (k1 * c02 - d02) * inv_den
    s12 = (k1 * c12 - d12) * inv_den
    # S^-1 = (C - I1 S + I2 I) / I3
    u00 = (c00 - i1 * s00 + i2) * inv_i3
    u11 = (c11 - i1 * s11 + i2) * inv_i3
    u22 = (c22 - i1 * s22 + i2) * inv_i3
    u01 = (c01 - i1 * s01) * inv_i3
    u02 = (c02 - i1 * s02) * inv_i3
    u12 = (c12 - i1 * s12) * inv_i3
    rot = [[ta0 * u00 + ta1 * u01 + ta2 * u02,
            ta0 * u01 + ta1 * u11 + ta2 * u12,
            ta0 * u02 + ta1 * u12 + ta2 * u22] for ta0, ta1, ta2 in t]
    s = {(0, 0): s00, (0, 1): s01, (0, 2): s02, (1, 1): s11, (1, 2): s12, (2, 2): s22}
    return rot, s, ok


def _polar_svd(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Polar decomposition by SVD with a proper rotation: (N, 3, 3) -> R, S."""
    u, sig, vt = np.linalg.svd(t)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u[..., :, 2] *= d[..., None]
    sig[..., 2] *= d
    r = u @ vt
    s = np.einsum("...ka,...k,...kb->...ab", vt, sig, vt)
    return r, s


def _polar_fix(t, rot, s, ok):
    """Replace the entries where ``ok`` is False by the SVD polar decomposition (in place)."""
    if ok.all():
        return
    idx = np.nonzero(~ok)
    tm = np.stack([np.stack([t[a][b][idx] for b in range(3)], -1) for a in range(3)], -2)
    r_bad, s_bad = _polar_svd(tm)
    for a in range(3):
        for b in range(3):
            rot[a][b][idx] = r_bad[:, a, b]
    for (a, b), arr in s.items():
        arr[idx] = s_bad[:, a, b]


def polar_decomposition(mats) -> tuple[np.ndarray, np.ndarray]:
    """Batched polar decomposition ``T = R S`` with ``R`` a proper rotation.

    Closed form (see the module docstring) with an SVD fallback for ``det T <= 0`` or
    ``sigma_min^2 <= 1e-4 sigma_max^2`` (the closed form's rounding grows with the condition
    number).

    Args:
        mats: (..., 3, 3) float.

    Returns:
        ``(R, S)``: (..., 3, 3) float64 each; ``R^T R = I``, ``det R = +1``, ``S = S^T``
        (positive definite when ``det T > 0``; one negative eigenvalue when ``det T < 0``).

    Raises:
        ValueError: for a shape that is not (..., 3, 3) or non-finite entries.
    """
    m = np.asarray(mats, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"expected matrices of shape (..., 3, 3), got {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("matrices have non-finite entries")
    shape = m.shape
    m = m.reshape(-1, 3, 3)
    t = [[m[:, a, b] for b in range(3)] for a in range(3)]
    rot, s, ok = _polar_components(t)
    _polar_fix(t, rot, s, ok)
    r_out = np.stack([np.stack(row, -1) for row in rot], -2)
    s_out = np.empty(m.shape)
    for (a, b), arr in s.items():
        s_out[:, a, b] = arr
        s_out[:, b, a] = arr
    return r_out.reshape(shape), s_out.reshape(shape)


# ----------------------------------------------------------------------------------------------
# rotation log / exp (numpy)

_SMALL = 1e-6


def _log_components(r):
    """Axis-angle of a rotation given as a 3x3 nested list of arrays -> (w0, w1, w2)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    c = np.clip((r00 + r11 + r22 - 1.0) * 0.5, -1.0, 1.0)
    s0 = (r21 - r12) * 0.5
    s1 = (r02 - r20) * 0.5
    s2 = (r10 - r01) * 0.5
    sn = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    theta = np.arctan2(sn, c)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(sn > _SMALL, theta / sn, 1.0 + sn * sn / 6.0)
    w = [s0 * f, s1 * f, s2 * f]
    near_pi = c < 0.0
    if near_pi.any():
        # the axis from the symmetric part: (R + R^T)/2 - c I = (1 - c) a a^T
        idx = np.nonzero(near_pi)
        cc = c[idx]
        m01 = 0.5 * (r01[idx] + r10[idx])
        m02 = 0.5 * (r02[idx] + r20[idx])
        m12 = 0.5 * (r12[idx] + r21[idx])
        sym = np.stack([np.stack([r00[idx] - cc, m01, m02], -1),
                        np.stack([m01, r11[idx] - cc, m12], -1),
                        np.stack([m02, m12, r22[idx] - cc], -1)], -2)  # (K, 3, 3)
        diag = np.stack([sym[:, 0, 0], sym[:, 1, 1], sym[:, 2, 2]], -1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(sym, k[:, None, None], axis=2)[..., 0]  # (K, 3)
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sv = np.stack([s0[idx], s1[idx], s2[idx]], -1)
        sign = np.where(np.sum(axis * sv, axis=-1) < 0, -1.0, 1.0)
        wv = axis * (sign * theta[idx])[:, None]
        w = [np.array(x, dtype=np.float64, copy=True) for x in w]
        for a in range(3):
            w[a][idx] = wv[:, a]
    return w


def rotation_log(rots) -> np.ndarray:
    """Axis-angle vectors ``w = theta * axis`` of rotation matrices, ``theta`` in [0, pi].

    Uses ``theta = atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)`` (accurate near 0, with the
    series ``theta / sin theta ~ 1 + sin^2 / 6``) and, for ``theta > pi / 2``, the axis from the
    symmetric part ``(R + R^T) / 2 - cos(theta) I`` (accurate near pi, sign from the skew part).
    At exactly ``theta = pi`` the sign of the axis is arbitrary.

    Args:
        rots: (..., 3, 3) float rotation matrices.

    Returns:
        (..., 3) float64.
    """
    m = np.asarray(rots, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotations of shape (..., 3, 3), got {m.shape}")
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    w = _log_components([[m[:, a, b] for b in range(3)] for a in range(3)])
    return np.stack(w, -1).reshape(shape + (3,))


def _exp_components(w0, w1, w2):
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = np.sqrt(th2)
    small = th < 1e-4
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
        half = np.sin(0.5 * th)
        b = np.where(small, 0.5 - th2 / 24.0, 2.0 * half * half / th2)
    c = 1.0 - b * th2
    bw0, bw1, bw2 = b * w0, b * w1, b * w2
    aw0, aw1, aw2 = a * w0, a * w1, a * w2
    return [[c + bw0 * w0, bw0 * w1 - aw2, bw0 * w2 + aw1],
            [bw1 * w0 + aw2, c + bw1 * w1, bw1 * w2 - aw0],
            [bw2 * w0 - aw1, bw2 * w1 + aw0, c + bw2 * w2]]


def rotation_exp(w) -> np.ndarray:
    """Rotation matrices from axis-angle vectors (Rodrigues), exact series near 0.

    Args:
        w: (..., 3) float.

    Returns:
        (..., 3, 3) float64 rotations ``exp([w]_x)``.
    """
    v = np.asarray(w, dtype=np.float64)
    if v.ndim < 1 or v.shape[-1] != 3:
        raise ValueError(f"expected axis-angle vectors of shape (..., 3), got {v.shape}")
    r = _exp_components(v[..., 0], v[..., 1], v[..., 2])
    return np.stack([np.stack(row, -1) for row in r], -2)


# ----------------------------------------------------------------------------------------------
# torch versions (differentiable)

def polar_decomposition_torch(mats, iters: int = 12):
    """Differentiable polar decomposition ``T = R S`` in torch (scaled Newton iteration).

    ``X_{k+1} = (g X_k + X_k^-T / g) / 2`` with the Frobenius scaling ``g`` (Higham 1986)
    converges quadratically to the orthogonal polar factor; autograd through the fixed number
    of iterations gives the derivative of the limit to working precision, with no
    ``1 / (sigma_i - sigma_j)`` terms, so gradients stay finite at repeated singular values
    (near-rigid motion). Matrices with ``det T <= 0`` (or nearly singular) are handled like the
    numpy version (a proper rotation and an indefinite ``S``) through ``torch.linalg.svd`` on
    those entries.

    Args:
        mats: (..., 3, 3) float tensor.
        iters: Newton iterations (12 reach float64 precision for condition numbers up to ~1e6).

    Returns:
        ``(R, S)``, (..., 3, 3) tensors of the input's dtype and device.
    """
    import torch

    def cof_det(m):
        r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
        cof = torch.stack([torch.linalg.cross(r1, r2, dim=-1), torch.linalg.cross(r2, r0, dim=-1),
                           torch.linalg.cross(r0, r1, dim=-1)], -2)
        return cof, (r0 * cof[..., 0, :]).sum(-1)

    t = mats
    x = t
    for k in range(iters):
        cof, det = cof_det(x)
        xinv_t = cof / det[..., None, None]  # X^-T (small batched linalg.inv is slow on CPU)
        if k < iters // 2:
            g = torch.sqrt(torch.linalg.matrix_norm(xinv_t) / torch.linalg.matrix_norm(x))[..., None, None]
            x = 0.5 * (g * x + xinv_t / g)
        else:
            x = 0.5 * (x + xinv_t)
    det = cof_det(t)[1]
    bad = (det <= 1e-12 * torch.linalg.matrix_norm(t) ** 3) | ~torch.isfinite(x).all(-1).all(-1)
    if bool(bad.any()):
        u, sig, vh = torch.linalg.svd(t[bad])
        d = torch.sign(torch.linalg.det(u @ vh)).detach()
        flip = torch.ones_like(sig)
        flip[..., 2] = torch.where(d == 0, torch.ones_like(d), d)
        x = x.clone()
        x[bad] = (u * flip[..., None, :]) @ vh
    s = x.transpose(-1, -2) @ t
    s = 0.5 * (s + s.transpose(-1, -2))
    return x, s


def rotation_log_torch(rots):
    """Differentiable :func:`rotation_log` in torch: (..., 3, 3) -> (..., 3).

    Gradients are finite at ``theta = 0`` (series branch); near ``theta = pi`` the log itself
    is not smooth and its gradient grows like ``1 / sin(theta)``.
    """
    import torch

    r = rots
    c = ((r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0) * 0.5).clamp(-1.0, 1.0)
    s = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                     r[..., 1, 0] - r[..., 0, 1]], -1) * 0.5
    sn2 = (s * s).sum(-1)
    big = sn2 > _SMALL ** 2
    sn = torch.sqrt(torch.where(big, sn2, torch.ones_like(sn2)))
    theta = torch.atan2(sn, c)
    f = torch.where(big, theta / sn, 1.0 + sn2 / 6.0)
    w = s * f[..., None]
    near_pi = (c < 0.0) & ~big
    if bool(near_pi.any()):
        # |sin theta| < 1e-6 with theta ~ pi: axis from the symmetric part (not differentiable)
        with torch.no_grad():
            w_pi = torch.from_numpy(rotation_log(r[near_pi].detach().cpu().numpy())).to(r)
        w = w.clone()
        w[near_pi] = w_pi
    return w


def rotation_exp_torch(w):
    """Differentiable :func:`rotation_exp` in torch: (..., 3) -> (..., 3, 3), series near 0."""
    import torch

    th2 = (w * w).sum(-1)
    small = th2 < 1e-8
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = torch.sqrt(th2s)
    a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th)
    half = torch.sin(0.5 * th)
    b = torch.where(small, 0.5 - th2 / 24.0, 2.0 * half * half / th2s)
    c = 1.0 - b * th2
    w0, w1, w2 = w[..., 0], w[..., 1], w[..., 2]
    rows = [torch.stack([c + b * w0 * w0, b * w0 * w1 - a * w2, b * w0 * w2 + a * w1], -1),
            torch.stack([b * w1 * w0 + a * w2, c + b * w1 * w1, b * w1 * w2 - a * w0], -1),
            torch.stack([b * w2 * w0 - a * w1, b * w2 * w1 + a * w0, c + b * w2 * w2], -1)]
    return torch.stack(rows, -2)
