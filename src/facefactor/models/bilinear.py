"""The bilinear face model of FaceWarehouse (Cao et al. 2014; Jiang et al. 2019 §4.3.1).

A face is the tensor contraction ``x = C_r x_2 w_id x_3 w_exp`` (Jiang eq. 10), i.e.
``x_d = sum_{a,b} C_r[d, a, b] w_id[a] w_exp[b]`` with the reduced core ``C_r`` (3V, L_id, L_exp).

Training (Tucker / HOSVD): the data tensor ``T`` (3V x I x E) holds the training meshes of a
complete identity x expression grid, *not* mean-centred, as Cao et al. build it (the bilinear form
has no additive mean: the mean face lives in the leading core slice). The identity and expression
factors ``U_id`` (I, L_id) and ``U_exp`` (E, L_exp) are the leading left singular vectors of the
mode-2 and mode-3 unfoldings (eigenvectors of their I x I and E x E Gram matrices, accumulated
over blocks of the memory-mapped vertices); the vertex mode is kept whole, and
``C_r = T x_2 U_id^T x_3 U_exp^T`` is the truncated Tucker core (Cao et al. keep 50 identity and
25 expression dimensions). Row ``i`` of ``U_id`` is training identity i's weights, row ``e`` of
``U_exp`` expression e's weights.

Fitting a face minimises ``||x - C_r x_2 w_id x_3 w_exp||^2`` by alternating least squares from
the mean training weights: each half-step is a small (L x L) linear system. The systems are
formed without touching the 3V dimension again: with ``P = x^T C_r`` (L_id, L_exp) and
``K = C_r^T C_r`` (L_id L_exp)^2 precomputed, an iteration costs O(L_id^2 L_exp^2) per face, so
batches of faces are fitted in parallel. A relative ridge ``ridge * mean(diag)`` keeps the
systems regular. ALS stops per face when an iteration lowers the squared residual ``E`` by less
than ``als_tol * E + 1e-13 ||x||^2`` (the second term is the float64 rounding floor, reached by
faces the model represents exactly) or after ``als_iters`` iterations.

Gauge: the product is unchanged by ``(s w_id, w_exp / s)``. Codes are normalised so that
``<w_exp, U_exp^T 1> = 1``, i.e. the expression weights, read as a combination of the training
expressions (``U_exp w_exp``), sum to one; training expressions satisfy this exactly at full rank.
This fixes the scale of ``w_id`` and so of the identity mesh.

- ``identity_mesh = C_r x_2 w_id x_3 w_exp_neutral`` (the neutral expression's weights);
- ``expression_mesh = C_r x_2 mean(w_id) x_3 w_exp`` (mean training identity weights), which for
  a training expression at full rank is that expression averaged over the training identities,
  Jiang et al.'s ground-truth expression mesh;
- ``sample``: Gaussians (full covariance) fitted to the training identity and expression weights.

The contractions run in float64 (the core is stored in float32) and return the input's dtype.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from facefactor.models.base import Codes, FaceModel, register_model
from facefactor.models._checks import (as_faces, as_index_array, as_vertex_array, check_code,
                                       check_vertex_batch, gaussian_fit,
                                       register_code_priors, sample_code_priors)
from facefactor.models.pca import CHUNK_BYTES, RANK_RTOL, fix_signs

__all__ = ["BilinearConfig", "BilinearModel", "expression_grid", "hosvd_factors"]

_INCOMPLETE = ("drop_expressions", "drop_identities")


@dataclass
class BilinearConfig:
    """Training config of the bilinear model.

    Attributes:
        latent_id: identity dimensions L_id of the reduced core (50, Cao et al.).
        latent_exp: expression dimensions L_exp (25).
        als_iters: maximum ALS iterations when fitting a face.
        als_tol: ALS stops when an iteration lowers the squared residual E by less than
            ``als_tol * E`` (plus a rounding floor, see the module docstring).
        ridge: relative Tikhonov term of each ALS solve.
        neutral_expression: the expression label of the neutral; empty: the one label of the
            training samples marked ``is_neutral``.
        incomplete: how to complete the identity x expression grid when identities miss
            expressions: "drop_expressions" keeps only the expressions every training identity has;
            "drop_identities" keeps every expression and only the identities that have them all.
            Dropped samples are reported with a warning.
    """

    latent_id: int = 50
    latent_exp: int = 25
    als_iters: int = 50
    als_tol: float = 1e-6
    ridge: float = 1e-10
    neutral_expression: str = ""
    incomplete: str = "drop_expressions"

    def validate(self) -> None:
        if self.latent_id < 1 or self.latent_exp < 1:
            raise ValueError(f"config latent_id and latent_exp must be >= 1, got "
                             f"{self.latent_id} and {self.latent_exp}")
        if self.als_iters < 1:
            raise ValueError(f"config als_iters: expected >= 1, got {self.als_iters}")
        if self.als_tol < 0 or self.ridge < 0:
            raise ValueError("config als_tol and ridge must be >= 0")
        if self.incomplete not in _INCOMPLETE:
            raise ValueError(f"config incomplete: expected one of {', '.join(_INCOMPLETE)}, "
                             f"got {self.incomplete!r}")


def expression_grid(identity: np.ndarray, expression: np.ndarray, indices: np.ndarray,
                    incomplete: str = "drop_expressions"
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """The complete identity x expression grid of samples ``indices``.

    Args:
        identity: (N,) identity labels.
        expression: (N,) expression labels.
        indices: (n,) int64 sample indices.
        incomplete: "drop_expressions" or "drop_identities" (see BilinearConfig).

    Returns:
        ``(identities (I,), expressions (E,), grid (I, E) int64 sample indices, dropped)``, labels
        sorted; ``dropped`` describes what was left out (empty when the grid was complete).

    Raises:
        ValueError: a (identity, expression) pair with two samples, or no complete grid left.
    """
    ids = np.asarray(identity)[indices]
    exps = np.asarray(expression)[indices]
    identities, ri = np.unique(ids, return_inverse=True)
    expressions, re = np.unique(exps, return_inverse=True)
    grid = np.full((len(identities), len(expressions)), -1, dtype=np.int64)
    cell = ri * len(expressions) + re
    uniq, first, counts = np.unique(cell, return_index=True, return_counts=True)
    if (counts > 1).any():
        c = int(uniq[counts > 1][0])
        i, e = divmod(c, len(expressions))
        raise ValueError(f"identity {str(identities[i])!r} has {int(counts[counts > 1][0])} samples of "
                         f"expression {str(expressions[e])!r}; the bilinear model needs one sample "
                         "per (identity, expression)")
    grid.ravel()[uniq] = np.asarray(indices)[first]
    present = grid >= 0
    dropped: list[str] = []
    if incomplete in ("drop_expressions", "drop_identities"):
        by_expression = incomplete == "drop_expressions"
        keep = present.all(axis=0 if by_expression else 1)
        if not keep.all():
            lost = (expressions if by_expression else identities)[~keep]
            what = (f"expressions not shared by all {len(identities)} identities" if by_expression
                    else f"identities missing some of the {len(expressions)} expressions")
            n_lost = int((present[:, ~keep] if by_expression else present[~keep]).sum())
            dropped.append(f"{len(lost)} {what} ({n_lost} samples): "
                           + ", ".join(map(str, lost[:8])) + (" ..." if len(lost) > 8 else ""))
        if by_expression:
            expressions, grid = expressions[keep], grid[:, keep]
        else:
            identities, grid = identities[keep], grid[keep]
    else:
        raise ValueError(f"incomplete: expected one of {', '.join(_INCOMPLETE)}, got {incomplete!r}")
    if grid.size == 0:
        raise ValueError("the training samples hold no complete identity x expression grid "
                         f"(incomplete={incomplete!r} left nothing)")
    return identities, expressions, grid, dropped


def _gram(read: Callable[[int, int], np.ndarray], n: int, rows_per_block: int) -> np.ndarray:
    """Gram matrix (n, n) of a virtual row matrix read by ``read(start, stop) -> (b, m)``."""
    gram = np.zeros((n, n))
    spans = [(s, min(n, s + rows_per_block)) for s in range(0, n, rows_per_block)]
    for a, (sa, ea) in enumerate(spans):
        xa = read(sa, ea)
        gram[sa:ea, sa:ea] = xa @ xa.T
        for sb, eb in spans[a + 1:]:
            gram[sa:ea, sb:eb] = xa @ read(sb, eb).T
            gram[sb:eb, sa:ea] = gram[sa:ea, sb:eb].T
    return gram


def _top_eigvecs(gram: np.ndarray, k: int, what: str) -> np.ndarray:
    evals, evecs = np.linalg.eigh(gram)
    evals, evecs = evals[::-1], evecs[:, ::-1]
    rank = int(np.count_nonzero(evals > RANK_RTOL * max(evals[0], np.finfo(np.float64).tiny)))
    if rank < k:
        raise ValueError(f"the training tensor's {what} mode has numerical rank {rank}, fewer than "
                         f"the {k} dimensions asked for; lower latent_{what[:3]}")
    return fix_signs(np.ascontiguousarray(evecs[:, :k]))


def _read_samples(vertices: Any, sample_idx: np.ndarray) -> np.ndarray:
    flat = sample_idx.ravel()
    block = np.asarray(vertices[flat], dtype=np.float64)
    if not np.isfinite(block).all():
        bad = int(flat[np.nonzero(~np.isfinite(block.reshape(len(flat), -1)).all(axis=1))[0][0]])
        raise ValueError(f"sample {bad} has non-finite vertex coordinates")
    return block


def hosvd_factors(vertices: Any, grid: np.ndarray, latent_id: int, latent_exp: int,
                  chunk_bytes: int = CHUNK_BYTES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truncated HOSVD of the (3V x I x E) tensor ``T[:, i, e] = vertices[grid[i, e]].ravel()``.

    Args:
        vertices: (N, V, 3) float array or memmap.
        grid: (I, E) int64 sample indices.
        latent_id, latent_exp: kept identity and expression dimensions.

    Returns:
        ``(core (3V, L_id, L_exp), U_id (I, L_id), U_exp (E, L_exp))`` float64, with
        ``T ~= core x_2 U_id x_3 U_exp``.

    Raises:
        ValueError: if a latent size exceeds the tensor's rank in that mode.
    """
    n_id, n_exp = grid.shape
    dim = int(vertices.shape[1]) * 3
    if latent_id > n_id or latent_exp > n_exp:
        raise ValueError(f"latent_id={latent_id}, latent_exp={latent_exp} exceed the training grid "
                         f"of {n_id} identities x {n_exp} expressions; lower them")
    id_rows = max(1, chunk_bytes // (8 * dim * n_exp))
    # Expression Gram: sum over identities of each identity's (E, E) Gram (one pass).
    g_exp = np.zeros((n_exp, n_exp))
    for s in range(0, n_id, id_rows):
        e = min(n_id, s + id_rows)
        x = _read_samples(vertices, grid[s:e]).reshape(e - s, n_exp, dim)
        g_exp += (x @ x.transpose(0, 2, 1)).sum(axis=0)
    # Identity Gram: sum over expressions of each expression's (I, I) Gram (one more pass; the
    # identities of one expression are read in blocks of about chunk_bytes).
    rows = max(1, chunk_bytes // (8 * dim))
    g_id = np.zeros((n_id, n_id))
    for k in range(n_exp):
        g_id += _gram(lambda s, e, k=k: _read_samples(vertices, grid[s:e, k]).reshape(e - s, dim), n_id, rows)
    u_id = _top_eigvecs(g_id, latent_id, "identity")
    u_exp = _top_eigvecs(g_exp, latent_exp, "expression")
    core = np.zeros((latent_id, dim, latent_exp))
    for s in range(0, n_id, id_rows):
        e = min(n_id, s + id_rows)
        x = _read_samples(vertices, grid[s:e]).reshape(e - s, n_exp, dim)
        tmp = x.transpose(0, 2, 1) @ u_exp  # (b, 3V, L_exp)
        core += np.tensordot(u_id[s:e], tmp, axes=(0, 0))
    return np.ascontiguousarray(core.transpose(1, 0, 2)), u_id, u_exp


def _ridge_solve(a: Tensor, b: Tensor, ridge: float) -> Tensor:
    """Solve the batch of SPD systems ``(a + ridge mean(diag a) I) x = b``; a (B, L, L), b (B, L)."""
    diag = a.diagonal(dim1=-2, dim2=-1)
    lam = ridge * diag.mean(dim=-1, keepdim=True) + torch.finfo(a.dtype).tiny
    a = a + torch.diag_embed(lam.expand_as(diag))
    return torch.linalg.solve(a, b.unsqueeze(-1)).squeeze(-1)


@register_model("bilinear")
class BilinearModel(FaceModel):
    """Bilinear (Tucker) face model; see the module docstring.

    Buffers (float32 unless said): ``faces_buf`` (F, 3) int64, ``core`` (3V, L_id, L_exp),
    ``id_weights`` (I, L_id) and ``exp_weights`` (E, L_exp) the training weights (rows labelled by
    config["identities"] / config["expressions"]), ``neutral_weights`` (L_exp,), ``gauge``
    (L_exp,) = ``U_exp^T 1``, ``id_prior_mean`` / ``id_prior_factor``, ``exp_prior_mean`` /
    ``exp_prior_factor`` (Gaussian priors, ``mean + z @ factor.T``).

    Config keys: num_vertices, num_faces, latent_id, latent_exp, identities, expressions,
    neutral_expression, als_iters, als_tol, ridge.
    """

    capabilities = frozenset({"reconstruct", "disentangle", "sample"})
    Config = BilinearConfig

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        v, f = int(config["num_vertices"]), int(config["num_faces"])
        li, le = int(config["latent_id"]), int(config["latent_exp"])
        ni, ne = len(config["identities"]), len(config["expressions"])
        self.latent_id, self.latent_exp = li, le
        self.als_iters = int(config.get("als_iters", 50))
        self.als_tol = float(config.get("als_tol", 1e-6))
        self.ridge = float(config.get("ridge", 1e-10))
        self.register_buffer("faces_buf", torch.zeros(f, 3, dtype=torch.int64))
        self.register_buffer("core", torch.zeros(3 * v, li, le))
        self.register_buffer("id_weights", torch.zeros(ni, li))
        self.register_buffer("exp_weights", torch.zeros(ne, le))
        self.register_buffer("neutral_weights", torch.zeros(le))
        self.register_buffer("gauge", torch.zeros(le))
        register_code_priors(self, li, le)
        self._cache: dict[str, Any] = {}

    # -- fitting -------------------------------------------------------------------------------
    @classmethod
    def fit(cls, vertices: Any, faces: Any, identity: Any, expression: Any, is_neutral: Any,
            config: BilinearConfig | None = None, indices: Any = None) -> "BilinearModel":
        """Fit on ``vertices[indices]`` (HOSVD of their complete identity x expression grid).

        Args:
            vertices: (N, V, 3) float array, memmap or tensor, mm.
            faces: (F, 3) int triangles.
            identity: (N,) identity labels; expression: (N,) expression labels.
            is_neutral: (N,) bool (used to find the neutral expression's label).
            config: BilinearConfig (defaults if None).
            indices: (n,) training sample indices (all if None).

        Raises:
            ValueError: no or several neutral labels, an incomplete grid, latent sizes too large.
        """
        config = config or BilinearConfig()
        config.validate()
        vertices = as_vertex_array(vertices)
        n_all, nv = int(vertices.shape[0]), int(vertices.shape[1])
        faces = as_faces(faces, nv)
        identity, expression = np.asarray(identity), np.asarray(expression)
        is_neutral = np.asarray(is_neutral, dtype=bool)
        for name, arr in (("identity", identity), ("expression", expression), ("is_neutral", is_neutral)):
            if arr.shape != (n_all,):
                raise ValueError(f"expected {name} of shape ({n_all},), got {arr.shape}")
        idx = as_index_array(indices, n_all)
        identities, expressions, grid, dropped = expression_grid(identity, expression, idx,
                                                                 config.incomplete)
        if dropped:
            warnings.warn("bilinear: incomplete identity x expression grid; left out " + "; ".join(dropped),
                          stacklevel=2)
        names = [str(e) for e in expressions]
        neutral = config.neutral_expression
        if not neutral:
            labels = sorted({str(e) for e in expression[idx][is_neutral[idx]]})
            if len(labels) != 1:
                raise ValueError("cannot tell the neutral expression: the training samples marked "
                                 f"is_neutral have {len(labels)} expression labels "
                                 f"({', '.join(labels[:5]) or 'none'}); set neutral_expression=NAME")
            neutral = labels[0]
        if neutral not in names:
            raise ValueError(f"neutral expression {neutral!r} is not in the complete training grid "
                             f"(expressions: {', '.join(names[:10])}{' ...' if len(names) > 10 else ''})")
        core, u_id, u_exp = hosvd_factors(vertices, grid, config.latent_id, config.latent_exp)
        id_mu, id_factor = gaussian_fit(u_id)
        exp_mu, exp_factor = gaussian_fit(u_exp)
        model = cls({"num_vertices": nv, "num_faces": int(faces.shape[0]),
                     "latent_id": config.latent_id, "latent_exp": config.latent_exp,
                     "identities": [str(i) for i in identities], "expressions": names,
                     "neutral_expression": neutral, "als_iters": config.als_iters,
                     "als_tol": config.als_tol, "ridge": config.ridge})
        for name, value in (("faces_buf", faces), ("core", core), ("id_weights", u_id),
                            ("exp_weights", u_exp), ("neutral_weights", u_exp[names.index(neutral)]),
                            ("gauge", u_exp.sum(axis=0)), ("id_prior_mean", id_mu),
                            ("id_prior_factor", id_factor), ("exp_prior_mean", exp_mu),
                            ("exp_prior_factor", exp_factor)):
            getattr(model, name).copy_(torch.from_numpy(np.ascontiguousarray(value)))
        return model.eval()

    @classmethod
    def train_model(cls, store: Any, train_indices: Any, config: BilinearConfig,
                    run_dir: Any) -> "BilinearModel":
        """Fit on the store's samples ``train_indices``."""
        s = store.samples
        return cls.fit(store.vertices, store.faces, s.identity, s.expression, s.is_neutral, config,
                       train_indices)

    # -- float64 contractions with the float32 core, in row chunks -----------------------------
    def _core_rows(self) -> int:
        return max(1, (32 << 20) // (8 * self.latent_id * self.latent_exp))

    def _contract(self, q: Tensor) -> Tensor:
        """``C_r`` contracted with q (B, L_id * L_exp) float64 -> (B, 3V) float64."""
        flat = self.core.reshape(self.core.shape[0], -1)
        out = q.new_empty(q.shape[0], flat.shape[0])
        step = self._core_rows()
        for s in range(0, flat.shape[0], step):
            out[:, s:s + step] = q @ flat[s:s + step].to(q.dtype).T
        return out

    def _project(self, x: Tensor) -> Tensor:
        """``x^T C_r``: x (B, 3V) float64 -> (B, L_id, L_exp) float64."""
        flat = self.core.reshape(self.core.shape[0], -1)
        out = x.new_zeros(x.shape[0], flat.shape[1])
        step = self._core_rows()
        for s in range(0, flat.shape[0], step):
            out += x[:, s:s + step] @ flat[s:s + step].to(x.dtype)
        return out.reshape(-1, self.latent_id, self.latent_exp)

    def _normal_matrices(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``(K_id (L_id^2, L_exp^2), K_exp (L_exp^2, L_id^2))`` from ``K = C_r^T C_r``, cached."""
        key = (self.core.data_ptr(), self.core._version, self.core.device, dtype)
        if self._cache.get("key") != key:
            li, le = self.latent_id, self.latent_exp
            flat = self.core.reshape(self.core.shape[0], -1)
            k = flat.new_zeros(li * le, li * le, dtype=dtype)
            step = self._core_rows()
            for s in range(0, flat.shape[0], step):
                c = flat[s:s + step].to(dtype)
                k += c.T @ c
            k4 = k.reshape(li, le, li, le)
            self._cache = {"key": key,
                           "k_id": k4.permute(0, 2, 1, 3).reshape(li * li, le * le).contiguous(),
                           "k_exp": k4.permute(1, 3, 0, 2).reshape(le * le, li * li).contiguous()}
        return self._cache["k_id"], self._cache["k_exp"]

    @torch.no_grad()
    def fit_codes(self, verts: Tensor, iters: int | None = None, tol: float | None = None
                  ) -> tuple[Codes, dict[str, Tensor]]:
        """ALS fit of (w_id, w_exp) to each face: ``encode`` plus diagnostics (no gradients flow).

        Args:
            verts: (B, V, 3) float, mm.
            iters: maximum ALS iterations (config als_iters if None).
            tol: relative stopping tolerance (config als_tol if None).

        Returns:
            ``(codes, info)``: codes in verts' dtype, gauge-normalised; info ``"iterations"`` (B,)
            int64 and ``"rmse"`` (B,) float64, the root mean squared coordinate residual in mm.
        """
        verts = check_vertex_batch(verts, self.num_vertices, "bilinear.encode")
        iters = self.als_iters if iters is None else int(iters)
        tol = self.als_tol if tol is None else float(tol)
        dt = torch.float64
        x = verts.reshape(verts.shape[0], -1).to(dt)  # (B, 3V)
        nb, li, le = x.shape[0], self.latent_id, self.latent_exp
        p = self._project(x)  # (B, L_id, L_exp)
        k_id, k_exp = self._normal_matrices(dt)
        xx = (x * x).sum(dim=1)
        gauge = self.gauge.to(dt)
        w_id = self.id_prior_mean.to(dt).expand(nb, li).clone()
        w_exp = self.exp_prior_mean.to(dt).expand(nb, le).clone()
        energy = torch.full((nb,), float("inf"), dtype=dt, device=x.device)
        count = torch.zeros(nb, dtype=torch.int64, device=x.device)
        active = torch.arange(nb, device=x.device)
        for _ in range(iters):
            if active.numel() == 0:
                break
            pa, we = p[active], w_exp[active]
            a = ((we[:, :, None] * we[:, None, :]).reshape(-1, le * le) @ k_id.T).reshape(-1, li, li)
            wi = _ridge_solve(a, torch.einsum("bij,bj->bi", pa, we), self.ridge)
            a = ((wi[:, :, None] * wi[:, None, :]).reshape(-1, li * li) @ k_exp.T).reshape(-1, le, le)
            rhs = torch.einsum("bij,bi->bj", pa, wi)
            we = _ridge_solve(a, rhs, self.ridge)
            e_new = xx[active] - (rhs * we).sum(dim=1)  # residual at the least-squares optimum
            g = we @ gauge
            g = torch.where(g.abs() > 1e-12, g, torch.ones_like(g))
            w_id[active], w_exp[active] = wi * g[:, None], we / g[:, None]
            count[active] += 1
            done = (energy[active] - e_new) <= tol * e_new.clamp_min(0) + 1e-13 * xx[active]
            energy[active] = e_new
            active = active[~done]
        residual = x - self._contract((w_id[:, :, None] * w_exp[:, None, :]).reshape(nb, -1))
        rmse = residual.pow(2).mean(dim=1).sqrt()
        codes = Codes(identity=w_id.to(verts.dtype), expression=w_exp.to(verts.dtype))
        return codes, {"iterations": count, "rmse": rmse}

    # -- the interface -------------------------------------------------------------------------
    def encode(self, verts: Tensor) -> Codes:
        """ALS codes. verts: (B, V, 3) -> Codes(identity (B, L_id), expression (B, L_exp))."""
        return self.fit_codes(verts)[0]

    def _mesh(self, w_id: Tensor, w_exp: Tensor, dtype: torch.dtype) -> Tensor:
        q = (w_id.to(torch.float64)[:, :, None] * w_exp.to(torch.float64)[:, None, :]).reshape(w_id.shape[0], -1)
        return self._contract(q).reshape(-1, self.num_vertices, 3).to(dtype)

    def decode(self, codes: Codes) -> Tensor:
        """``C_r x_2 w_id x_3 w_exp`` -> (B, V, 3)."""
        wi = check_code(codes.identity, "identity", self.latent_id, "bilinear.decode")
        we = check_code(codes.expression, "expression", self.latent_exp, "bilinear.decode")
        if wi.shape[0] != we.shape[0]:
            raise ValueError(f"bilinear.decode: {wi.shape[0]} identity codes but {we.shape[0]} expression codes")
        return self._mesh(wi, we, wi.dtype)

    def decode_jacobian(self, codes: Codes) -> dict[str, Tensor]:
        """The Jacobians of :meth:`decode` at ``codes``, from the core in one pass each.

        ``x = C_r x_2 w_id x_3 w_exp`` is linear in each code with the other fixed, so
        ``dx / dw_id = C_r x_3 w_exp`` (3V, L_id) and ``dx / dw_exp = C_r x_2 w_id`` (3V, L_exp),
        exactly: two matrix products with the core, in the core's dtype (float32 as stored; no
        float64 copy of the core is made), where central differences need ``2 (L_id + L_exp)``
        decodes. :func:`facefactor.apps.fit.fit` uses them for its Gauss-Newton steps (the
        residuals it minimises still come from the float64 :meth:`decode`).

        Returns:
            ``{"identity": (B, 3V, L_id), "expression": (B, 3V, L_exp)}`` float64, rows in the
            order of ``decode(codes).reshape(B, -1)``.
        """
        wi = check_code(codes.identity, "identity", self.latent_id, "bilinear.decode_jacobian")
        we = check_code(codes.expression, "expression", self.latent_exp, "bilinear.decode_jacobian")
        if wi.shape[0] != we.shape[0]:
            raise ValueError(f"bilinear.decode_jacobian: {wi.shape[0]} identity codes but {we.shape[0]} "
                             "expression codes")
        core, nb = self.core, wi.shape[0]
        rows, li, le = core.shape
        wi, we = wi.to(core.dtype), we.to(core.dtype)
        j_id = (core.reshape(rows * li, le) @ we.T).reshape(rows, li, nb).permute(2, 0, 1)
        j_exp = torch.matmul(wi, core).permute(1, 0, 2)  # (B, L_id) x (3V, L_id, L_exp) -> (3V, B, L_exp)
        return {"identity": j_id.to(torch.float64), "expression": j_exp.to(torch.float64)}

    def identity_mesh(self, codes: Codes) -> Tensor:
        """``C_r x_2 w_id x_3 w_exp_neutral`` (B, V, 3)."""
        wi = check_code(codes.identity, "identity", self.latent_id, "bilinear.identity_mesh")
        return self._mesh(wi, self.neutral_weights.expand(wi.shape[0], -1), wi.dtype)

    def expression_mesh(self, codes: Codes) -> Tensor:
        """``C_r x_2 mean(w_id) x_3 w_exp`` (B, V, 3)."""
        we = check_code(codes.expression, "expression", self.latent_exp, "bilinear.expression_mesh")
        return self._mesh(self.id_prior_mean.expand(we.shape[0], -1), we, we.dtype)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes from the Gaussians fitted to the training identity and expression weights."""
        identity, expression = sample_code_priors(self, n, generator)
        return Codes(identity=identity, expression=expression)
