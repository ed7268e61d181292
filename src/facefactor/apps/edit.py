"""Editing along principal directions of a code: ``c' = c + amount * std_k * d_k``.

The principal directions ``d_k`` and standard deviations ``std_k`` of a factor's codes
(:class:`CodeStatistics`) come from, in this order of precedence:

1. an explicit set of faces (``--stats STORE_OR_DIR``, :func:`source_code_statistics`): the PCA of
   their codes;
2. the model's own stored statistics, where its class defines
   ``code_moments(factor) -> (mean (L,), covariance (L, L)) | None`` (none of the built-in models
   does yet; their Gaussian priors would be exactly this);
3. the model's training data: the store, split and part named in ``RUN/config.json`` (written by
   ``facefactor train``), encoded again and analysed as in 1.

Which samples of a store enter the statistics of a factor: for "identity", one neutral per
identity (the first ``is_neutral`` sample), so each subject counts once, as the identity priors
of the linear baselines are fitted; for "expression", the expressive (not neutral) samples; for
"latent" and parts, every sample. When a store has no sample of the needed kind, every sample is
used and ``CodeStatistics.source`` says so. A folder of meshes gives every file.

The PCA of N codes (N, L): ``mean`` their mean, ``d_k`` the right singular vectors of the centred
codes (sign fixed so that each direction's largest entry is positive), ``std_k = s_k / sqrt(N - 1)``;
directions whose std is below 1e-9 of the first are dropped. ``pc1`` is the direction of largest
variance.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from facefactor._jsonfile import read_json
from facefactor.apps.factors import ALL, get_factor, require_factor, with_factor
from facefactor.apps.inputs import encode_faces, face_set, to_model
from facefactor.data.tables import neutral_table
from facefactor.models.base import Codes, FaceModel

__all__ = [
    "CodeStatistics",
    "code_statistics",
    "edit_codes",
    "edit_face",
    "parse_direction",
    "run_code_statistics",
    "source_code_statistics",
    "statistics_indices",
]

_REL_TOL = 1e-9


def _float64(x: Any) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def _fix_signs(directions: np.ndarray) -> np.ndarray:
    if directions.size == 0:
        return directions
    pivot = np.abs(directions).argmax(axis=1)
    signs = np.sign(directions[np.arange(len(directions)), pivot])
    signs[signs == 0] = 1.0
    return directions * signs[:, None]


@dataclass(frozen=True)
class CodeStatistics:
    """Mean and principal directions of one factor's codes.

    Attributes:
        factor: the factor ("identity", "expression", "latent" or a part name).
        mean: (L,) float64 mean code.
        directions: (K, L) float64 orthonormal rows, by decreasing variance.
        std: (K,) float64 standard deviation of the codes along each direction (> 0).
        n: number of codes analysed (0 when built from stored moments).
        source: where the codes came from, in words.
    """

    factor: str
    mean: np.ndarray
    directions: np.ndarray
    std: np.ndarray
    n: int
    source: str

    @classmethod
    def from_codes(cls, codes: Any, factor: str, source: str = "") -> "CodeStatistics":
        """PCA of ``codes`` (N, L), N >= 2 (see the module docstring)."""
        c = _float64(codes)
        if c.ndim != 2 or c.shape[0] < 2 or c.shape[1] < 1:
            raise ValueError(f"code statistics of {factor!r}: expected at least 2 codes (N, L), got shape "
                             f"{tuple(c.shape)}{f' from {source}' if source else ''}")
        if not np.isfinite(c).all():
            raise ValueError(f"code statistics of {factor!r}: non-finite codes{f' from {source}' if source else ''}")
        mean = c.mean(axis=0)
        _, s, vt = np.linalg.svd(c - mean, full_matrices=False)
        std = s / np.sqrt(c.shape[0] - 1)
        keep = std > _REL_TOL * max(float(std[0]) if std.size else 0.0, np.finfo(np.float64).tiny)
        return cls(factor, mean, _fix_signs(vt[keep]), std[keep], int(c.shape[0]), source)

    @classmethod
    def from_moments(cls, mean: Any, covariance: Any, factor: str, source: str = "") -> "CodeStatistics":
        """Eigen-decomposition of a covariance (L, L) around ``mean`` (L,)."""
        mu, cov = _float64(mean).reshape(-1), _float64(covariance)
        if cov.shape != (mu.size, mu.size):
            raise ValueError(f"code statistics of {factor!r}: covariance of shape {cov.shape} for a mean of "
                             f"size {mu.size}")
        evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
        evals, evecs = evals[::-1], evecs[:, ::-1]
        std = np.sqrt(np.clip(evals, 0.0, None))
        keep = std > _REL_TOL * max(float(std[0]) if std.size else 0.0, np.finfo(np.float64).tiny)
        return cls(factor, mu, _fix_signs(np.ascontiguousarray(evecs[:, keep].T)), std[keep], 0, source)

    @property
    def num_directions(self) -> int:
        return int(len(self.std))

    def direction(self, k: int) -> tuple[np.ndarray, float]:
        """``(d_k (L,), std_k)`` of the k-th direction, 1-based (``pc1`` is k=1).

        Raises:
            ValueError: k outside 1..K.
        """
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= self.num_directions:
            raise ValueError(f"direction pc{k}: the {self.factor} codes have {self.num_directions} principal "
                             f"directions (pc1..pc{self.num_directions}){f' ({self.source})' if self.source else ''}")
        return self.directions[k - 1], float(self.std[k - 1])


def parse_direction(text: str) -> int:
    """``"pc3"`` -> 3 (case-insensitive, 1-based).

    Raises:
        ValueError: not of the form pcK with K >= 1.
    """
    m = re.fullmatch(r"pc([0-9]+)", str(text).strip(), flags=re.IGNORECASE)
    if not m or int(m.group(1)) < 1:
        raise ValueError(f"direction: expected pcK with K >= 1 (pc1 the direction of largest variance), got {text!r}")
    return int(m.group(1))


@torch.no_grad()
def code_statistics(model: FaceModel, verts: Any, factor: str = "identity", source: str = "") -> CodeStatistics:
    """PCA of the ``factor`` codes of faces ``verts`` (N, V, 3) (arrays, memmaps or tensors, N >= 2).

    Raises:
        CapabilityError: the model has no such factor.
    """
    if factor == ALL:
        raise ValueError("code statistics: choose one factor, not 'all'")
    codes = encode_faces(model, verts)
    require_factor(model, codes, factor)
    return CodeStatistics.from_codes(get_factor(codes, factor), factor, source)


def statistics_indices(identity: Any, is_neutral: Any, factor: str, indices: Any = None) -> tuple[np.ndarray, str]:
    """The samples whose codes give a factor's statistics (module docstring), and what they are.

    Args:
        identity: (N,) identity labels; is_neutral: (N,) bool.
        factor: the factor.
        indices: (n,) candidate sample indices (all by default).

    Returns:
        ``((k,) int64 sorted sample indices, description)``.
    """
    ident = np.asarray(identity)
    neutral = np.asarray(is_neutral, dtype=bool)
    idx = np.arange(len(ident), dtype=np.int64) if indices is None else np.sort(np.asarray(indices, dtype=np.int64))
    if factor == "identity":
        neu = neutral_table(ident, neutral, idx).gallery()
        if neu.size:
            return neu, f"{len(neu)} neutral samples (one per identity)"
        return idx, f"all {len(idx)} samples (no neutral sample)"
    if factor == "expression":
        exp = idx[~neutral[idx]]
        if exp.size:
            return exp, f"{len(exp)} expressive samples"
        return idx, f"all {len(idx)} samples (no expressive sample)"
    return idx, f"all {len(idx)} samples"


@torch.no_grad()
def source_code_statistics(model: FaceModel, source: str | os.PathLike, factor: str,
                           indices: Any = None) -> CodeStatistics:
    """PCA of the ``factor`` codes of a store's samples (among ``indices``) or a folder's meshes."""
    faces = face_set(source, model)
    if faces.is_store:
        rows, what = statistics_indices(faces.identity, faces.is_neutral, factor, indices)
        faces = faces.subset(rows)
    else:
        if indices is not None:
            raise ValueError(f"{source}: sample indices apply to a store, not a folder")
        what = f"{len(faces)} meshes"
    codes = faces.encode(model)
    require_factor(model, codes, factor)
    return CodeStatistics.from_codes(get_factor(codes, factor), factor, f"{source}: {what}")


def run_code_statistics(model: FaceModel, factor: str, run_dir: str | os.PathLike | None = None,
                        source: str | os.PathLike | None = None) -> CodeStatistics:
    """Statistics of a factor's codes by the precedence of the module docstring.

    Args:
        model: the model.
        factor: the factor.
        run_dir: the run directory (its ``config.json`` names the training store).
        source: an explicit store or folder (wins over everything).

    Raises:
        CapabilityError: the model has no such factor.
        FileNotFoundError / ValueError: no statistics to be had (no source, no stored moments and no
            usable ``config.json``).
    """
    if source is not None:
        return source_code_statistics(model, source, factor)
    moments = getattr(model, "code_moments", None)
    if callable(moments):
        got = moments(factor)
        if got is not None:
            return CodeStatistics.from_moments(got[0], got[1], factor, f"model {model.name!r} stored statistics")
    if run_dir is None:
        raise ValueError(f"model {model.name!r} stores no code statistics; give the faces to take them "
                         "from (--stats STORE_OR_DIR)")
    cfg_path = Path(run_dir) / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: no training record, so the training codes are unknown; give "
                                "the faces to take the code statistics from (--stats STORE_OR_DIR)")
    cfg = read_json(cfg_path)
    store_path = cfg.get("store") if isinstance(cfg, dict) else None
    if not store_path:
        raise ValueError(f"{cfg_path}: names no training store; give --stats STORE_OR_DIR")
    if not Path(store_path).exists():
        raise FileNotFoundError(f"{cfg_path}: training store {store_path} is not there any more; give "
                                "--stats STORE_OR_DIR")
    from facefactor.data import Store

    store = Store.open(store_path)
    _, train = store.resolve(cfg.get("split"), cfg.get("part") or "train")
    return source_code_statistics(model, store_path, factor, indices=train)


def edit_codes(codes: Codes, factor: str, stats: CodeStatistics, k: int, amount: float) -> Codes:
    """``codes`` with ``factor`` moved by ``amount * std_k`` along the k-th principal direction."""
    if stats.factor != factor:
        raise ValueError(f"edit: statistics of {stats.factor!r} codes given for factor {factor!r}")
    d, s = stats.direction(k)
    c = get_factor(codes, factor)
    if c.shape[-1] != d.shape[0]:
        raise ValueError(f"edit: {factor} codes have size {c.shape[-1]}, the statistics {d.shape[0]}")
    step = torch.as_tensor(d * (float(amount) * s), dtype=c.dtype, device=c.device)
    return with_factor(codes, factor, c + step)


@torch.no_grad()
def edit_face(model: FaceModel, verts: Any, factor: str, k: int, amount: float,
              stats: CodeStatistics) -> Tensor:
    """Faces (B, V, 3) with their ``factor`` code moved ``amount`` standard deviations along ``pc{k}``.

    Args:
        model: the model.
        verts: (B, V, 3) or (V, 3) float faces, mm.
        factor: the code to move (identity, expression, latent or a part).
        k: 1-based principal direction.
        amount: how far, in standard deviations of the codes along that direction.
        stats: the factor's statistics (run_code_statistics / code_statistics).

    Raises:
        CapabilityError: the model has no such factor.
    """
    x = to_model(model, verts)
    x = x[None] if x.dim() == 2 else x
    codes = model.encode(x)
    require_factor(model, codes, factor)
    return model.decode(edit_codes(codes, factor, stats, k, amount))
