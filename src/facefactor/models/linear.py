"""Linear identity + expression model, FLAME-style without articulation (Li et al. 2017).

``x = mean + B_id c_id + B_exp c_exp`` (vertex-major flattening, mm):

- ``mean`` and ``B_id`` (3V, L_id) are the PCA of the training identities' neutral meshes (one
  neutral per identity), ``B_exp`` (3V, L_exp) the uncentred PCA (truncated SVD) of the
  expressive-minus-own-neutral offsets, so ``c_exp = 0`` is the neutral expression, as FLAME's
  expression blendshapes. Both bases have orthonormal columns; codes are in mm along them.
- Fitting a face solves the joint least squares
  ``min_c ||x - mean - [B_id, B_exp] c||^2`` with the precomputed pseudo-inverse of the stacked
  basis (one matrix product per batch).
- ``orthogonal=True`` (Tewari et al. 2021, supplement §3.3, after FML): the identity basis is fitted
  to the neutrals projected onto the orthogonal complement of the expression basis, so
  ``B_id^T B_exp = 0`` and the joint fit separates into two projections. Tewari et al. report that
  it lowers the reconstruction error and slightly raises the leak of identity into expression.
- ``identity_mesh = mean + B_id c_id`` (the subject's neutral); ``expression_mesh = mean + B_exp
  c_exp`` (the expression on the mean face, as Jiang et al. 2019 define it).
- Priors: Gaussians with full covariance fitted to the training codes: identity codes of the
  neutrals (one per identity) and expression codes of the expressive samples.

Training needs one neutral sample (``is_neutral``) per training identity. If an identity has
several, the first (lowest sample index) is its reference; its other neutrals enter the expression
PCA as (small) offsets like any other sample.
"""

from __future__ import annotations

import warnings

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from facefactor.data.tables import neutral_table
from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models._checks import (as_faces, as_index_array, as_vertex_array, check_code,
                                       check_vertex_batch, gaussian_fit,
                                       register_code_priors, sample_code_priors)
from facefactor.models.pca import SOLVERS, RowSource, principal_components

__all__ = ["LinearConfig", "LinearModel", "reference_neutrals"]


@dataclass
class LinearConfig:
    """Training config of the linear identity + expression model.

    Attributes:
        latent_id: identity components L_id (50, as Jiang et al. 2019 §4.3.1 give FLAME).
        latent_exp: expression components L_exp (25).
        orthogonal: make the identity basis orthogonal to the expression basis.
        solver, power_iters, oversample: the PCA solver (see facefactor.models.pca).
        seed: seeds the randomized solver.
    """

    latent_id: int = 50
    latent_exp: int = 25
    orthogonal: bool = False
    solver: str = "auto"
    power_iters: int = 6
    oversample: int = 25
    seed: int = 0

    def validate(self) -> None:
        if self.latent_id < 1 or self.latent_exp < 1:
            raise ValueError(f"config latent_id and latent_exp must be >= 1, got "
                             f"{self.latent_id} and {self.latent_exp}")
        if self.solver not in SOLVERS:
            raise ValueError(f"config solver: expected one of {', '.join(SOLVERS)}, got {self.solver!r}")
        if self.power_iters < 0 or self.oversample < 0:
            raise ValueError("config power_iters and oversample must be >= 0")


def reference_neutrals(identity: np.ndarray, is_neutral: np.ndarray,
                       indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each identity's reference neutral among ``indices``, all of them required.

    :func:`facefactor.data.tables.neutral_table` (the one rule: the lowest-index neutral sample)
    with an error for an identity that has none.

    Args:
        identity: (N,) identity label of every sample.
        is_neutral: (N,) bool.
        indices: (n,) int64 samples to consider.

    Returns:
        ``(identities (I,), neutral_index (I,) int64 sample index, row_identity (n,) int64)``:
        the sorted unique identities, the first neutral sample of each, and for each of
        ``indices`` the position of its identity in ``identities``.

    Raises:
        ValueError: naming an identity without a neutral sample.
    """
    table = neutral_table(identity, is_neutral, indices).require(
        "among the training samples", "the linear model needs one neutral per identity")
    return table.identities, table.neutral_index, table.row_identity


@register_model("linear")
class LinearModel(FaceModel):
    """Linear identity + expression model; see the module docstring.

    Buffers (float32 unless said): ``faces_buf`` (F, 3) int64, ``mean`` (V, 3), ``basis_id``
    (3V, L_id), ``basis_exp`` (3V, L_exp), ``pinv`` (L_id + L_exp, 3V) the pseudo-inverse of the
    stacked basis, ``id_variances`` (L_id,), ``exp_variances`` (L_exp,) (PCA variances),
    ``id_prior_mean`` / ``id_prior_factor`` (L_id,), (L_id, L_id), ``exp_prior_mean`` /
    ``exp_prior_factor`` (Gaussian priors, ``mean + z @ factor.T``).

    Config keys: num_vertices, num_faces, latent_id, latent_exp, orthogonal.
    """

    capabilities = frozenset({"reconstruct", "disentangle", "sample"})
    affine_decode = True
    Config = LinearConfig

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        v, f = int(config["num_vertices"]), int(config["num_faces"])
        li, le = int(config["latent_id"]), int(config["latent_exp"])
        self.latent_id, self.latent_exp = li, le
        self.register_buffer("faces_buf", torch.zeros(f, 3, dtype=torch.int64))
        self.register_buffer("mean", torch.zeros(v, 3))
        self.register_buffer("basis_id", torch.zeros(3 * v, li))
        self.register_buffer("basis_exp", torch.zeros(3 * v, le))
        self.register_buffer("pinv", torch.zeros(li + le, 3 * v))
        self.register_buffer("id_variances", torch.zeros(li))
        self.register_buffer("exp_variances", torch.zeros(le))
        register_code_priors(self, li, le)

    # -- fitting -------------------------------------------------------------------------------
    @classmethod
    def fit(cls, vertices: Any, faces: Any, identity: Any, is_neutral: Any,
            config: LinearConfig | None = None, indices: Any = None, *,
            truncate_exp: bool = False) -> "LinearModel":
        """Fit on ``vertices[indices]``.

        Args:
            vertices: (N, V, 3) float array, memmap or tensor, mm.
            faces: (F, 3) int triangles.
            identity: (N,) identity label per sample (str or int).
            is_neutral: (N,) bool.
            config: LinearConfig (defaults if None).
            indices: (n,) training sample indices (all if None).
            truncate_exp: keep fewer expression components where the offsets' numerical rank is
                below ``latent_exp`` (as the identity basis always does) instead of raising.

        Raises:
            ValueError: an identity without a neutral; latent sizes beyond what the data gives.
        """
        config = config or LinearConfig()
        config.validate()
        vertices = as_vertex_array(vertices)
        n_all, nv = int(vertices.shape[0]), int(vertices.shape[1])
        faces = as_faces(faces, nv)
        identity, is_neutral = np.asarray(identity), np.asarray(is_neutral, dtype=bool)
        if identity.shape != (n_all,) or is_neutral.shape != (n_all,):
            raise ValueError(f"expected identity and is_neutral of shape ({n_all},), got "
                             f"{identity.shape} and {is_neutral.shape}")
        idx = as_index_array(indices, n_all)
        _, neutral_index, row_identity = reference_neutrals(identity, is_neutral, idx)
        n_id = len(neutral_index)
        if config.latent_id > n_id - 1:
            raise ValueError(f"latent_id={config.latent_id} needs at least {config.latent_id + 1} "
                             f"training identities with a neutral, got {n_id}; lower latent_id")
        rng = np.random.default_rng(config.seed)
        pca_kw = dict(solver=config.solver, power_iters=config.power_iters,
                      oversample=config.oversample, rng=rng)

        neutrals = np.asarray(vertices[neutral_index], dtype=np.float64).reshape(n_id, 3 * nv)
        if not np.isfinite(neutrals).all():
            raise ValueError("a neutral training sample has non-finite vertex coordinates")
        expressive = idx[~np.isin(idx, neutral_index)]
        if len(expressive) < config.latent_exp:
            raise ValueError(f"latent_exp={config.latent_exp} needs at least {config.latent_exp} "
                             f"expressive training samples, got {len(expressive)}; lower latent_exp")
        from facefactor.progress import progress

        bar = progress(3, "linear fit", "steps")  # expression basis, identity basis, priors
        bar.set(f"expression basis: PCA of {len(expressive)} offsets")
        # Expression basis: uncentred PCA of the offsets from each sample's own neutral.
        order = np.argsort(idx, kind="stable")
        own = row_identity[order[np.searchsorted(idx, expressive, sorter=order)]]
        exp = principal_components(RowSource(vertices, expressive, offsets=neutrals, offset_index=own),
                                   config.latent_exp, center=False, truncate=truncate_exp, **pca_kw)
        latent_exp = int(exp.basis.shape[1])
        bar.update(1)
        bar.set(f"identity basis: PCA of {n_id} neutrals")
        # Identity basis: PCA of the neutrals (projected onto the complement of B_exp if orthogonal).
        mean = neutrals.mean(axis=0)
        dev = neutrals - mean
        if config.orthogonal:
            dev -= (dev @ exp.basis) @ exp.basis.T
        ident = principal_components(RowSource(dev.reshape(n_id, nv, 3), np.arange(n_id)),
                                     config.latent_id, center=True, truncate=True, **pca_kw)
        del dev
        bar.update(1)
        bar.set("priors from the training codes")
        latent_id = int(ident.basis.shape[1])
        if latent_id < config.latent_id:
            # e.g. synthetic identities drawn from 40 modes: a 50-d identity code has 10 dead
            # dimensions; arbitrary directions there would only soak up expression.
            warnings.warn(f"the training neutrals have numerical rank {latent_id} < latent_id="
                          f"{config.latent_id}: using {latent_id} identity components", stacklevel=2)

        stacked = np.concatenate([ident.basis, exp.basis], axis=1)
        pinv = np.linalg.pinv(stacked)  # (L_id + L_exp, 3V)

        # Priors from the training codes under the joint fit.
        id_codes = ((neutrals - mean) @ pinv.T)[:, :latent_id]
        exp_codes = np.zeros((len(expressive), latent_exp))
        rows = RowSource(vertices, expressive)
        for start, stop, block in rows.blocks():
            exp_codes[start:stop] = ((block - mean) @ pinv.T)[:, latent_id:]
        id_mu, id_factor = gaussian_fit(id_codes)
        exp_mu, exp_factor = gaussian_fit(exp_codes)
        bar.update(1)
        bar.close()

        model = cls({"num_vertices": nv, "num_faces": int(faces.shape[0]),
                     "latent_id": latent_id, "latent_exp": latent_exp,
                     "orthogonal": bool(config.orthogonal)})
        for name, value in (("faces_buf", faces), ("mean", mean.reshape(nv, 3)),
                            ("basis_id", ident.basis), ("basis_exp", exp.basis), ("pinv", pinv),
                            ("id_variances", ident.variances), ("exp_variances", exp.variances),
                            ("id_prior_mean", id_mu), ("id_prior_factor", id_factor),
                            ("exp_prior_mean", exp_mu), ("exp_prior_factor", exp_factor)):
            getattr(model, name).copy_(torch.from_numpy(np.ascontiguousarray(value)))
        return model.eval()

    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: LinearConfig,
                    run_dir: Any) -> "LinearModel":
        """Fit on the store's samples ``train_indices`` (neutrals from ``samples.is_neutral``)."""
        return cls.fit(store.vertices, store.faces, store.samples.identity, store.samples.is_neutral,
                       config, train_indices)

    # -- the interface -------------------------------------------------------------------------
    def encode(self, verts: Tensor) -> Codes:
        """Joint least-squares codes. verts: (B, V, 3) -> Codes(identity (B, L_id), expression (B, L_exp))."""
        verts = check_vertex_batch(verts, self.num_vertices, "linear.encode")
        x = (verts - self.mean.to(verts.dtype)).reshape(verts.shape[0], -1)  # (B, 3V)
        c = x @ self.pinv.to(verts.dtype).T
        return Codes(identity=c[:, :self.latent_id], expression=c[:, self.latent_id:])

    def _offset(self, codes: Tensor, basis: Tensor) -> Tensor:
        return (codes @ basis.to(codes.dtype).T).reshape(codes.shape[0], self.num_vertices, 3)

    def decode(self, codes: Codes) -> Tensor:
        """``mean + B_id c_id + B_exp c_exp`` -> (B, V, 3)."""
        ci = check_code(codes.identity, "identity", self.latent_id, "linear.decode")
        ce = check_code(codes.expression, "expression", self.latent_exp, "linear.decode")
        if ci.shape[0] != ce.shape[0]:
            raise ValueError(f"linear.decode: {ci.shape[0]} identity codes but {ce.shape[0]} expression codes")
        return self.mean.to(ci.dtype) + self._offset(ci, self.basis_id) + self._offset(ce, self.basis_exp)

    def identity_mesh(self, codes: Codes) -> Tensor:
        """The neutral ``mean + B_id c_id`` (B, V, 3)."""
        ci = check_code(codes.identity, "identity", self.latent_id, "linear.identity_mesh")
        return self.mean.to(ci.dtype) + self._offset(ci, self.basis_id)

    def expression_mesh(self, codes: Codes) -> Tensor:
        """The expression on the mean face ``mean + B_exp c_exp`` (B, V, 3)."""
        ce = check_code(codes.expression, "expression", self.latent_exp, "linear.expression_mesh")
        return self.mean.to(ce.dtype) + self._offset(ce, self.basis_exp)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from the Gaussian priors (identity and expression drawn independently)."""
        identity, expression = sample_code_priors(self, n, generator)
        return Codes(identity=identity, expression=expression)

