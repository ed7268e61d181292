"""Input checks and small helpers shared by the models (private to ``facefactor.models``):
sample indices, vertex and face arrays, code tensors, standard-normal draws and Gaussian priors."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["as_faces", "as_index_array", "as_vertex_array", "check_code", "check_template", "check_vertex_batch",
           "gaussian_fit", "register_code_priors", "sample_code_priors", "standard_normal"]


def as_index_array(indices: Any, n: int, what: str = "indices", unique: bool = True) -> np.ndarray:
    """``indices`` as an int64 array of sample indices into ``range(n)`` (all of them if None).

    Raises:
        ValueError: if an index is out of range, repeats (when ``unique``) or the array is not
            one-dimensional.
        TypeError: if the indices are not integers.
    """
    if indices is None:
        return np.arange(n, dtype=np.int64)
    idx = np.asarray(indices)
    if idx.ndim != 1:
        raise ValueError(f"expected {what} of shape (N,), got {idx.shape}")
    if idx.size == 0:
        return idx.astype(np.int64)
    if not np.issubdtype(idx.dtype, np.integer):
        raise TypeError(f"expected integer {what}, got dtype {idx.dtype}")
    idx = idx.astype(np.int64)
    bad = idx[(idx < 0) | (idx >= n)]
    if bad.size:
        raise ValueError(f"{what}: sample index {int(bad[0])} out of range for {n} samples")
    if unique:
        uniq, counts = np.unique(idx, return_counts=True)
        if (counts > 1).any():
            raise ValueError(f"{what}: sample index {int(uniq[counts > 1][0])} appears more than once")
    return idx


def as_vertex_array(vertices: Any) -> Any:
    """A (N, V, 3) array-like indexable by integer arrays (numpy array or memmap kept as is)."""
    if isinstance(vertices, Tensor):
        vertices = vertices.detach().cpu().numpy()
    if not hasattr(vertices, "shape") or not hasattr(vertices, "__getitem__"):
        vertices = np.asarray(vertices)
    if len(vertices.shape) != 3 or vertices.shape[2] != 3:
        raise ValueError(f"expected vertices of shape (N, V, 3), got {tuple(vertices.shape)}")
    return vertices


def as_faces(faces: Any, num_vertices: int) -> np.ndarray:
    faces = np.asarray(faces.detach().cpu() if isinstance(faces, Tensor) else faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected faces of shape (F, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise TypeError(f"expected integer faces, got dtype {faces.dtype}")
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        raise ValueError(f"faces index vertices outside 0..{num_vertices - 1}")
    return faces.astype(np.int64)


def gaussian_fit(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and a square-root factor of the covariance of ``codes`` (n, L), float64.

    Returns ``(mean (L,), factor (L, L))`` with ``factor @ factor.T`` the sample covariance
    (``n - 1`` normalisation; zero for n = 1), so ``mean + z @ factor.T`` with z ~ N(0, I) samples
    the fitted Gaussian. The factor is the symmetric square root (eigendecomposition, negative
    rounding eigenvalues clipped), so rank-deficient covariances are fine.
    """
    codes = np.asarray(codes, dtype=np.float64)
    mean = codes.mean(axis=0)
    if codes.shape[0] < 2:
        return mean, np.zeros((codes.shape[1], codes.shape[1]))
    cov = np.cov(codes, rowvar=False).reshape(codes.shape[1], codes.shape[1])
    evals, evecs = np.linalg.eigh(cov)
    factor = (evecs * np.sqrt(np.clip(evals, 0.0, None))) @ evecs.T
    return mean, factor


def check_vertex_batch(verts: Any, num_vertices: int, who: str) -> Tensor:
    """``verts`` as a (B, V, 3) floating tensor, or a clear error."""
    if not isinstance(verts, Tensor):
        raise TypeError(f"{who}: expected vertices as a torch.Tensor, got {type(verts).__name__}")
    if verts.ndim != 3 or verts.shape[1:] != (num_vertices, 3):
        raise ValueError(f"{who}: expected vertices of shape (B, {num_vertices}, 3), "
                         f"got {tuple(verts.shape)}")
    if not verts.is_floating_point():
        raise TypeError(f"{who}: expected floating-point vertices, got {verts.dtype}")
    return verts


def check_code(value: Tensor | None, name: str, size: int, who: str) -> Tensor:
    if value is None:
        raise ValueError(f"{who}: codes have no {name} (expected ({size},) per face)")
    if value.ndim != 2 or value.shape[1] != size:
        raise ValueError(f"{who}: expected {name} codes of shape (B, {size}), got {tuple(value.shape)}")
    return value


def standard_normal(n: int, size: int, generator: torch.Generator | None, like: Tensor) -> Tensor:
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"sample: expected a count n >= 0, got {n!r}")
    device = generator.device if generator is not None else like.device
    z = torch.randn(n, size, generator=generator, device=device, dtype=like.dtype)
    return z.to(like.device)


def register_code_priors(module: torch.nn.Module, latent_id: int, latent_exp: int) -> None:
    """Register a model's Gaussian code priors as zero buffers, to be filled by its fit:
    ``id_prior_mean`` (L_id,), ``id_prior_factor`` (L_id, L_id), ``exp_prior_mean`` (L_exp,),
    ``exp_prior_factor`` (L_exp, L_exp); a prior draws ``mean + z @ factor.T``, z ~ N(0, I)
    (the factor of :func:`gaussian_fit`)."""
    module.register_buffer("id_prior_mean", torch.zeros(latent_id))
    module.register_buffer("id_prior_factor", torch.zeros(latent_id, latent_id))
    module.register_buffer("exp_prior_mean", torch.zeros(latent_exp))
    module.register_buffer("exp_prior_factor", torch.zeros(latent_exp, latent_exp))


def sample_code_priors(module: torch.nn.Module, n: int, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
    """``n`` identity and ``n`` expression codes drawn independently from the priors of
    :func:`register_code_priors`: ``((n, L_id), (n, L_exp))``."""
    zi = standard_normal(n, module.id_prior_mean.shape[0], generator, module.id_prior_mean)
    ze = standard_normal(n, module.exp_prior_mean.shape[0], generator, module.exp_prior_mean)
    return (module.id_prior_mean + zi @ module.id_prior_factor.T,
            module.exp_prior_mean + ze @ module.exp_prior_factor.T)


def check_template(mean_face: Any, faces: Any, who: str) -> tuple[np.ndarray, np.ndarray]:
    """A model's template: ``mean_face`` as (V, 3) float64 (V >= 1) and ``faces`` as (F, 3) int64.

    Raises:
        ValueError: naming ``who`` and the shape that came.
    """
    mean_face = np.asarray(mean_face, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if mean_face.ndim != 2 or mean_face.shape[1] != 3 or mean_face.shape[0] < 1:
        raise ValueError(f"{who}: expected a mean face of shape (V, 3), got {mean_face.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{who}: expected faces of shape (F, 3), got {faces.shape}")
    return mean_face, faces
