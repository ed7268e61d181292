"""PCA 3D morphable model (Blanz and Vetter 1999), and the streamed PCA the linear baselines share.

The model is ``x = mean + B c`` with ``B`` (3V, L) the orthonormal principal directions of the
training meshes (vertex-major flattening: ``x.reshape(3V)`` of a (V, 3) mesh) and ``c`` (L,) the
code in millimetres along each direction. Fitting minimises the squared vertex error
``sum_n ||x_n - mean - B c_n||^2`` over the basis and the codes, solved by the truncated SVD of
the centred data matrix. Encoding a face is its least-squares code, the projection
``c = B^T (x - mean)`` (the basis is orthonormal). The prior is ``c ~ N(0, diag(variances))`` with
the component variances ``s_l^2 / (N - 1)``. PCA entangles identity and expression: it fills
``Codes.latent`` and has no identity or expression meshes.

Streaming: the training matrix (N, 3V) is read from the (possibly memory-mapped) vertex array in
row blocks of about 64 MB, converted to float64 one block at a time; no float64 copy of the
whole matrix is ever made. Three solvers (``PCAConfig.solver``):

- ``"exact"``: the eigendecomposition of the smaller of the Gram matrix ``Xc Xc^T`` (N x N,
  built from pairs of row blocks) and the covariance ``Xc^T Xc`` (3V x 3V, one pass); memory
  ``8 min(N, 3V)^2`` bytes.
- ``"randomized"``: randomized SVD (Halko, Martinsson and Tropp 2011, Alg. 4.4) with
  ``power_iters`` subspace iterations on ``L + oversample`` directions, 2 passes over the data
  per iteration; memory ``8 (N + 3V)(L + oversample)`` bytes. Accurate to the last digits for
  the leading components of face data, whose spectrum decays fast.
- ``"auto"`` (default): exact when ``min(N, 3V) <= 2048``, else randomized.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import torch
from torch import Tensor

from facefactor.models._checks import (
    as_faces,
    as_index_array,
    as_vertex_array,
    check_code,
    check_vertex_batch,
    standard_normal,
)
from facefactor.models.base import Codes, FaceModel, register_model

__all__ = [
    "PCAConfig",
    "PCAModel",
    "PCAResult",
    "RowSource",
    "principal_components",
    "CHUNK_BYTES",
    "EXACT_MAX",
    "RANK_RTOL",
    "SOLVERS",
]

#: Bytes of float64 data read and converted at once.
CHUNK_BYTES = 64 << 20
#: ``solver="auto"`` is exact up to this ``min(N, 3V)``.
EXACT_MAX = 2048
#: The PCA solvers ``principal_components`` offers.
SOLVERS = ("auto", "exact", "randomized")


# ---------------------------------------------------------------------------------------------
# Row sources and streamed PCA (input checks and Gaussian priors: models/_checks.py)
# ---------------------------------------------------------------------------------------------

class RowSource:
    """A virtual (n, dim) float64 matrix, read in row blocks.

    Row ``k`` is ``vertices[indices[k]].reshape(dim)``, minus ``offsets[offset_index[k]]`` when
    offsets are given (e.g. the sample's own neutral), then, when ``project_out`` (dim, K) with
    orthonormal columns is given, with its component in that subspace removed. Only one block of
    about ``chunk_bytes`` is converted to float64 at a time.

    Args:
        vertices: (N, V, 3) float array or memmap.
        indices: (n,) int64 sample indices.
        offsets: optional (M, dim) float64 rows subtracted from the samples.
        offset_index: (n,) int64 row of ``offsets`` for each sample.
        project_out: optional (dim, K) float64 orthonormal basis whose span is removed.
        chunk_bytes: float64 bytes per block.
    """

    def __init__(self, vertices: Any, indices: np.ndarray, *, offsets: np.ndarray | None = None,
                 offset_index: np.ndarray | None = None, project_out: np.ndarray | None = None,
                 chunk_bytes: int = CHUNK_BYTES):
        self.vertices = vertices
        self.indices = np.asarray(indices, dtype=np.int64)
        self.dim = int(vertices.shape[1]) * 3
        self.offsets = offsets
        self.offset_index = offset_index
        self.project_out = project_out
        if offsets is not None and (offset_index is None or len(offset_index) != len(self.indices)):
            raise ValueError("RowSource: offsets need one offset_index per row")
        self.block_rows = max(1, int(chunk_bytes // (8 * max(self.dim, 1))))

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.indices), self.dim)

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` as a (stop - start, dim) float64 array."""
        idx = self.indices[start:stop]
        block = np.asarray(self.vertices[idx], dtype=np.float64).reshape(len(idx), self.dim)
        if not np.isfinite(block).all():
            bad = int(idx[np.nonzero(~np.isfinite(block).all(axis=1))[0][0]])
            raise ValueError(f"sample {bad} has non-finite vertex coordinates")
        if self.offsets is not None:
            block -= self.offsets[self.offset_index[start:stop]]
        if self.project_out is not None:
            block -= (block @ self.project_out) @ self.project_out.T
        return block

    def blocks(self) -> Iterator[tuple[int, int, np.ndarray]]:
        """``(start, stop, rows)`` over the whole matrix."""
        n = len(self.indices)
        for start in range(0, n, self.block_rows):
            stop = min(n, start + self.block_rows)
            yield start, stop, self.read(start, stop)


@dataclass
class PCAResult:
    """Output of ``principal_components``.

    Attributes:
        mean: (dim,) float64 (zeros when not centred).
        basis: (dim, L) float64, orthonormal columns, ordered by decreasing singular value; each
            column's entry of largest magnitude is positive (a deterministic sign).
        sq_singular: (L,) float64 squared singular values of the (centred) data matrix.
        total: float, the sum of all squared singular values (total squared deviation).
        n: number of rows.
        centered: whether the mean was removed.
    """

    mean: np.ndarray
    basis: np.ndarray
    sq_singular: np.ndarray
    total: float
    n: int
    centered: bool

    @property
    def variances(self) -> np.ndarray:
        """(L,) variance of the data along each component: ``s^2/(n-1)`` centred, ``s^2/n`` not."""
        return self.sq_singular / max(self.n - 1 if self.centered else self.n, 1)


def fix_signs(basis: np.ndarray) -> np.ndarray:
    if basis.size == 0:
        return basis
    rows = np.argmax(np.abs(basis), axis=0)
    signs = np.sign(basis[rows, np.arange(basis.shape[1])])
    signs[signs == 0] = 1.0
    return basis * signs


def _qr(a: np.ndarray) -> np.ndarray:
    q, _ = np.linalg.qr(a)
    return q


def principal_components(rows: RowSource, n_components: int, *, center: bool = True,
                         solver: str = "auto", power_iters: int = 6, oversample: int = 25,
                         rng: np.random.Generator | None = None, truncate: bool = False) -> PCAResult:
    """The leading principal components of a row source (streamed, float64).

    Args:
        rows: the (n, dim) data.
        n_components: L, at most ``n - 1`` (centred) or ``n`` (not centred), and at most dim.
        center: remove the mean first (PCA); ``False`` gives the uncentred SVD (e.g. of offsets
            whose zero must stay the zero code).
        solver: "exact", "randomized" or "auto" (see the module docstring).
        power_iters: subspace iterations of the randomized solver.
        oversample: extra directions of the randomized solver.
        rng: random generator of the randomized solver.
        truncate: when the data's numerical rank is below ``n_components``, return only that many
            components (the caller sees it in ``basis.shape[1]``) instead of raising.

    Returns:
        PCAResult.

    Raises:
        ValueError: if ``n_components`` exceeds what the data can give (its size or its numerical
            rank, see RANK_RTOL), or the solver name is unknown.
    """
    n, dim = rows.shape
    if solver not in SOLVERS:
        raise ValueError(f"unknown PCA solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    limit = min(n - 1 if center else n, dim)
    if n_components < 1 or n_components > limit:
        raise ValueError(f"cannot fit {n_components} components to {n} samples of dimension {dim}"
                         f" (at most {max(limit, 0)}{' after removing the mean' if center else ''});"
                         " lower the latent size")
    # Pass 1: mean and total squared norm.
    total_sum = np.zeros(dim)
    total_sq = 0.0
    for _, _, block in rows.blocks():
        total_sum += block.sum(axis=0)
        total_sq += float(np.einsum("ij,ij->", block, block))
    mean = total_sum / n if center else np.zeros(dim)
    total = max(total_sq - n * float(mean @ mean), 0.0)

    small = min(n, dim)
    if solver == "auto":
        solver = "exact" if small <= EXACT_MAX or n_components + oversample >= small else "randomized"
    if solver == "exact":
        basis, sq = _exact(rows, mean, n_components, truncate)
    else:
        basis, sq = _randomized(rows, mean, n_components, power_iters, oversample,
                                rng if rng is not None else np.random.default_rng(0), truncate)
    return PCAResult(mean=mean, basis=fix_signs(basis), sq_singular=sq, total=total, n=n,
                     centered=center)


#: Components whose squared singular value is below this share of the largest count as zero:
#: singular values 1e-5 of the top, far below any real face variation and far above the rounding
#: noise of float32-stored coordinates (about 1e-13 of the top for faces).
RANK_RTOL = 1e-10


def _rank_check(eigvals: np.ndarray, n_components: int, top: float, truncate: bool = False) -> int:
    """How many components to keep: ``n_components``, or the rank when lower and ``truncate``."""
    tol = RANK_RTOL * max(top, np.finfo(np.float64).tiny)
    rank = int(np.count_nonzero(eigvals > tol))
    if rank < n_components and truncate and rank > 0:
        return rank
    if rank < n_components:
        raise ValueError(f"the training data has numerical rank {rank}, fewer than the "
                         f"{n_components} components asked for; lower the latent size")
    return n_components


def _exact(rows: RowSource, mean: np.ndarray, n_components: int, truncate: bool = False
           ) -> tuple[np.ndarray, np.ndarray]:
    n, dim = rows.shape
    if dim <= n:
        cov = np.zeros((dim, dim))
        for _, _, block in rows.blocks():
            block -= mean
            cov += block.T @ block
        evals, evecs = np.linalg.eigh(cov)
        evals, evecs = evals[::-1], evecs[:, ::-1]
        n_components = _rank_check(evals, n_components, evals[0], truncate)
        return np.ascontiguousarray(evecs[:, :n_components]), evals[:n_components].copy()
    # Gram matrix from pairs of row blocks, then basis = Xc^T U / s.
    gram = np.zeros((n, n))
    spans = [(s, min(n, s + rows.block_rows)) for s in range(0, n, rows.block_rows)]
    for a, (sa, ea) in enumerate(spans):
        xa = rows.read(sa, ea) - mean
        gram[sa:ea, sa:ea] = xa @ xa.T
        for sb, eb in spans[a + 1:]:
            xb = rows.read(sb, eb) - mean
            gram[sa:ea, sb:eb] = xa @ xb.T
            gram[sb:eb, sa:ea] = gram[sa:ea, sb:eb].T
    evals, evecs = np.linalg.eigh(gram)
    evals, evecs = evals[::-1][:n_components], evecs[:, ::-1][:, :n_components]
    n_components = _rank_check(evals, n_components, evals[0], truncate)
    evals, evecs = evals[:n_components], evecs[:, :n_components]
    basis = np.zeros((dim, n_components))
    for start, stop, block in rows.blocks():
        block -= mean
        basis += block.T @ evecs[start:stop]
    basis /= np.sqrt(evals)
    # Re-orthonormalise (rounding of small eigenvalues), keeping each column's direction.
    q, r = np.linalg.qr(basis)
    q *= np.sign(np.diag(r))
    return q, evals.copy()


def _randomized(rows: RowSource, mean: np.ndarray, n_components: int, power_iters: int,
                oversample: int, rng: np.random.Generator, truncate: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    n, dim = rows.shape
    k = min(n_components + max(oversample, 0), n, dim)

    def mult(z: np.ndarray) -> np.ndarray:  # Xc @ z: (n, k)
        out = np.empty((n, z.shape[1]))
        shift = mean @ z
        for start, stop, block in rows.blocks():
            out[start:stop] = block @ z - shift
        return out

    def rmult(q: np.ndarray) -> np.ndarray:  # Xc^T @ q: (dim, k)
        out = np.zeros((dim, q.shape[1]))
        for start, stop, block in rows.blocks():
            out += block.T @ q[start:stop]
        return out - np.outer(mean, q.sum(axis=0))

    q = _qr(mult(rng.standard_normal((dim, k))))
    for _ in range(max(power_iters, 0)):
        q = _qr(mult(_qr(rmult(q))))
    bt = rmult(q)  # (dim, k) = (Q^T Xc)^T
    w, s, _ = np.linalg.svd(bt, full_matrices=False)
    n_components = _rank_check(s ** 2, n_components, float(s[0]) ** 2, truncate)
    return np.ascontiguousarray(w[:, :n_components]), s[:n_components] ** 2


# ---------------------------------------------------------------------------------------------
# The PCA model
# ---------------------------------------------------------------------------------------------
@dataclass
class PCAConfig:
    """Training config of the PCA 3DMM.

    Attributes:
        latent: number of components L. 75 by default: the same code size as the 50 + 25 identity
            and expression dimensions of the linear and bilinear baselines (Jiang et al. 2019 §4.3.1
            give their mesh autoencoder 75 as well).
        solver: "auto", "exact" or "randomized" (module docstring).
        power_iters: subspace iterations of the randomized solver.
        oversample: extra directions of the randomized solver.
        seed: seeds the randomized solver.
    """

    latent: int = 75
    solver: str = "auto"
    power_iters: int = 6
    oversample: int = 25
    seed: int = 0

    def validate(self) -> None:
        if self.latent < 1:
            raise ValueError(f"config latent: expected >= 1, got {self.latent}")
        if self.solver not in SOLVERS:
            raise ValueError(f"config solver: expected one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.power_iters < 0 or self.oversample < 0:
            raise ValueError("config power_iters and oversample must be >= 0")


@register_model("pca")
class PCAModel(FaceModel):
    """PCA 3DMM: ``x = mean + B c`` with orthonormal ``B``; see the module docstring.

    Buffers: ``faces_buf`` (F, 3) int64, ``mean`` (V, 3), ``basis`` (3V, L), ``variances`` (L,),
    ``total_variance`` () (the training data's total variance, for compactness curves), float32.

    Config keys: num_vertices, num_faces, latent.
    """

    capabilities = frozenset({"reconstruct", "sample"})
    affine_decode = True
    Config = PCAConfig

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        v, f, lat = int(config["num_vertices"]), int(config["num_faces"]), int(config["latent"])
        self.latent_size = lat
        self.register_buffer("faces_buf", torch.zeros(f, 3, dtype=torch.int64))
        self.register_buffer("mean", torch.zeros(v, 3))
        self.register_buffer("basis", torch.zeros(3 * v, lat))
        self.register_buffer("variances", torch.zeros(lat))
        self.register_buffer("total_variance", torch.zeros(()))

    @classmethod
    def fit(cls, vertices: Any, faces: Any, config: PCAConfig | None = None,
            indices: Any = None) -> "PCAModel":
        """Fit on ``vertices[indices]``.

        Args:
            vertices: (N, V, 3) float array, memmap or tensor, mm.
            faces: (F, 3) int triangles.
            config: PCAConfig (defaults if None).
            indices: (n,) sample indices to fit on (all if None).
        """
        config = config or PCAConfig()
        config.validate()
        vertices = as_vertex_array(vertices)
        idx = as_index_array(indices, vertices.shape[0])
        nv = int(vertices.shape[1])
        faces = as_faces(faces, nv)
        res = principal_components(RowSource(vertices, idx), config.latent, center=True,
                                   solver=config.solver, power_iters=config.power_iters,
                                   oversample=config.oversample,
                                   rng=np.random.default_rng(config.seed))
        model = cls({"num_vertices": nv, "num_faces": int(faces.shape[0]), "latent": config.latent})
        model.faces_buf.copy_(torch.from_numpy(faces))
        model.mean.copy_(torch.from_numpy(res.mean.reshape(nv, 3)))
        model.basis.copy_(torch.from_numpy(res.basis))
        model.variances.copy_(torch.from_numpy(res.variances))
        model.total_variance.fill_(res.total / max(res.n - 1, 1))
        return model.eval()

    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: PCAConfig, run_dir: Any) -> "PCAModel":
        """Fit on the store's samples ``train_indices`` (vertices read from its memmap in blocks)."""
        return cls.fit(store.vertices, store.faces, config, train_indices)

    def encode(self, verts: Tensor) -> Codes:
        """Least-squares codes ``B^T (x - mean)``. verts: (B, V, 3) float -> Codes.latent (B, L)."""
        verts = check_vertex_batch(verts, self.num_vertices, "pca.encode")
        x = (verts - self.mean.to(verts.dtype)).reshape(verts.shape[0], -1)  # (B, 3V)
        return Codes(latent=x @ self.basis.to(verts.dtype))

    def decode(self, codes: Codes) -> Tensor:
        """``mean + B c``: Codes.latent (B, L) -> (B, V, 3)."""
        c = check_code(codes.latent, "latent", self.latent_size, "pca.decode")
        x = c @ self.basis.to(c.dtype).T
        return self.mean.to(c.dtype) + x.reshape(c.shape[0], self.num_vertices, 3)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from ``N(0, diag(variances))``."""
        z = standard_normal(n, self.latent_size, generator, self.variances)
        return Codes(latent=z * self.variances.clamp_min(0).sqrt())

    @property
    def explained_variance_ratio(self) -> Tensor:
        """(L,) share of the training variance each component explains."""
        return self.variances / self.total_variance.clamp_min(torch.finfo(self.variances.dtype).tiny)

