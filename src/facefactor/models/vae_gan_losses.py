"""The losses of the PointNet VAE-GAN (Gu 2024, §3.1.3-3.1.4), as functions tests can call alone.

The generator (encoder + identity and expression decoders) minimises eq. 3.5::

    L_total = lambda1 L_recon + lambda2 L_KL + lambda3 L_DID + lambda4 L_neu + lambda5 L_lap
    L_recon = alpha1 L_full + alpha2 L_exp                                          (eq. 3.8)

with, on coordinates normalised by the model (``(x - center) / scale``, the training mean face
inside a sphere of diameter 1, as Gu's §3.2.1 normalisation):

- ``L_full = mean_{b,v,c} (X_hat - X)^2`` the MSE of the full face ``X_hat = X_hat_id + dX_hat``;
- ``L_exp = mean_{b,v,c} (dX_hat - dX_target)^2`` the MSE of the expression deformation, whose
  target is ``X - X_neutral`` with neutral ground truth and, without it, the same expression on
  the global mean face, ``mean_{k in expression e} X_k - mean_k X_k`` (§3.1.4; see
  :func:`mean_face_expression_targets`);
- ``L_KL = KL_id + KL_exp`` (eq. 3.6), each the KL divergence of the diagonal Gaussian posterior
  from N(0, I), summed over latent dimensions and averaged over the batch;
- ``L_DID`` for the generator: the non-saturating form of eq. 3.7, ``-log D_ID(X_hat_id, X)``
  (the generator wants its (predicted identity, input) pairs classed as real);
- ``L_neu = mean |mu_id(X) - mu_id(X_hat_id)|`` (L1 between the identity code of the input and
  the code of the predicted identity shape encoded again);
- ``L_lap = mean_{b,v} ||(L X_hat_id)_v||^2`` with ``L = I - D^-1 A`` the uniform (umbrella)
  Laplacian of the topology: each vertex against the mean of its neighbours.

The identity discriminator D_ID (a logit on a pair (candidate, input face)) minimises the
cross-entropy of eq. 3.7 with label 1 for real pairs and 0 for fake ones, averaged over the two
halves of its batch (1:1). Pretraining (§3.2.2): real = (another face of the input's identity,
input), fake = (a face of another identity, input). Joint training (eq. 3.4): real as before,
fake = (predicted identity X_hat_id, input).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "LossWeights",
    "kl_divergence",
    "reconstruction_loss",
    "laplacian_loss",
    "neutral_code_loss",
    "discriminator_loss",
    "generator_adversarial_loss",
    "discriminator_accuracy",
    "smoothness_laplacian",
    "mean_face_expression_targets",
    "LOGVAR_RANGE",
]

#: Log-variances are clamped to this range before use (keeps ``exp`` finite early in training).
LOGVAR_RANGE = (-20.0, 10.0)


@dataclass
class LossWeights:
    """The weights of eq. 3.5 and 3.8.

    Attributes:
        lambda1: L_recon (Gu: 250 on BU-3DFE, 5000 on CoMA and FaceScape).
        lambda2: L_KL (not given by Gu).
        lambda3: L_DID (Gu: 1e-3 on BU-3DFE, 5e-4 on CoMA and FaceScape).
        lambda4: L_neu (not given by Gu).
        lambda5: L_lap (Gu: used on CoMA and FaceScape without neutral ground truth only).
        alpha1: L_full inside L_recon.
        alpha2: L_exp inside L_recon.
    """

    lambda1: float = 5000.0
    lambda2: float = 1e-3
    lambda3: float = 5e-4
    lambda4: float = 1.0
    lambda5: float = 0.0
    alpha1: float = 1.0
    alpha2: float = 1.0


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, diag(exp logvar)) || N(0, I)), summed over dimensions, averaged over the batch.

    Args:
        mu: (B, L) float.
        logvar: (B, L) float (clamped to :data:`LOGVAR_RANGE`).

    Returns:
        Scalar tensor ``mean_b sum_l -0.5 (1 + logvar - mu^2 - exp(logvar))``.
    """
    if mu.shape != logvar.shape or mu.ndim != 2:
        raise ValueError(f"kl_divergence: expected mu and logvar of one shape (B, L), got "
                         f"{tuple(mu.shape)} and {tuple(logvar.shape)}")
    logvar = logvar.clamp(*LOGVAR_RANGE)
    return (-0.5 * (1.0 + logvar - mu.square() - logvar.exp())).sum(dim=1).mean()


def reconstruction_loss(pred_face: Tensor, face: Tensor, pred_deformation: Tensor, target_deformation: Tensor,
                        alpha1: float = 1.0, alpha2: float = 1.0) -> tuple[Tensor, Tensor, Tensor]:
    """Eq. 3.8: ``alpha1 MSE(X_hat, X) + alpha2 MSE(dX_hat, dX_target)``.

    Args:
        pred_face, face: (B, V, 3) float, the predicted and the input face.
        pred_deformation, target_deformation: (B, V, 3) float expression deformations.
        alpha1, alpha2: the weights of the two terms.

    Returns:
        ``(L_recon, L_full, L_exp)`` scalars (means over batch, vertices and coordinates).
    """
    for name, a, b in (("face", pred_face, face), ("deformation", pred_deformation, target_deformation)):
        if a.shape != b.shape or a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"reconstruction_loss: expected predicted and target {name} of one shape "
                             f"(B, V, 3), got {tuple(a.shape)} and {tuple(b.shape)}")
    full = F.mse_loss(pred_face, face)
    exp = F.mse_loss(pred_deformation, target_deformation)
    return alpha1 * full + alpha2 * exp, full, exp


def laplacian_loss(laplacian: Any, verts: Tensor) -> Tensor:
    """``mean_{b,v} ||(L x_b)_v||^2`` for a fixed sparse L (V, V).

    Args:
        laplacian: a :class:`facefactor.nn.FixedSparseMatrix` of shape (V, V).
        verts: (B, V, 3) float.

    Returns:
        Scalar tensor.
    """
    lx = laplacian(verts)  # (B, V, 3)
    return lx.square().sum(dim=-1).mean()


def neutral_code_loss(z_id: Tensor, z_id_hat: Tensor) -> Tensor:
    """L_neu: mean absolute difference of two (B, L_id) identity codes."""
    if z_id.shape != z_id_hat.shape:
        raise ValueError(f"neutral_code_loss: expected codes of one shape, got {tuple(z_id.shape)} "
                         f"and {tuple(z_id_hat.shape)}")
    return (z_id - z_id_hat).abs().mean()


def discriminator_loss(real_logits: Tensor, fake_logits: Tensor) -> Tensor:
    """Eq. 3.7 for D_ID: cross-entropy with label 1 on real pairs and 0 on fake pairs.

    Args:
        real_logits: (B,) logits of real pairs.
        fake_logits: (B',) logits of fake pairs.

    Returns:
        Scalar: the mean of the two halves' mean binary cross-entropies (a 1:1 weighting).
    """
    real = F.binary_cross_entropy_with_logits(real_logits, torch.ones_like(real_logits))
    fake = F.binary_cross_entropy_with_logits(fake_logits, torch.zeros_like(fake_logits))
    return 0.5 * (real + fake)


def generator_adversarial_loss(fake_logits: Tensor) -> Tensor:
    """The generator's L_DID: ``mean -log sigmoid(D(X_hat_id, X))`` (fake pairs labelled real)."""
    return F.binary_cross_entropy_with_logits(fake_logits, torch.ones_like(fake_logits))


@torch.no_grad()
def discriminator_accuracy(real_logits: Tensor, fake_logits: Tensor) -> dict[str, Tensor]:
    """Share of pairs D_ID classes right (real: logit > 0, fake: logit <= 0).

    Returns:
        ``{"acc": over both halves (1:1), "acc_real": ..., "acc_fake": ...}`` 0-d tensors.
    """
    acc_real = (real_logits > 0).float().mean()
    acc_fake = (fake_logits <= 0).float().mean()
    return {"acc": 0.5 * (acc_real + acc_fake), "acc_real": acc_real, "acc_fake": acc_fake}


def smoothness_laplacian(faces: Any, num_vertices: int) -> sp.csr_matrix:
    """The umbrella operator ``L = I - D^-1 A`` of a triangle mesh (V, V), float64.

    ``(L x)_v = x_v - mean of x over the neighbours of v``; an isolated vertex gets a zero row.

    Args:
        faces: (F, 3) int triangles.
        num_vertices: V.
    """
    from facefactor.geometry.laplacian import adjacency_matrix

    adj = adjacency_matrix(np.asarray(faces, dtype=np.int64), int(num_vertices)).astype(np.float64)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    eye = sp.diags((deg > 0).astype(np.float64))
    return sp.csr_matrix(eye - sp.diags(inv) @ adj)


def mean_face_expression_targets(vertices: Any, indices: Any, keys: Any, chunk: int = 512
                                 ) -> tuple[np.ndarray, np.ndarray]:
    """Expression targets without neutral ground truth: the expression on the global mean face.

    Gu §3.1.4: "an expression from a specific individual is considered analogous to the same
    expression on a mean face". For expression group e (an expression label, or label and
    intensity), the target deformation is ``mean_{k in e} X_k - mean_k X_k`` over the training
    samples: the mean face of the group minus the global mean face. No neutral scan is needed.

    Args:
        vertices: (N, V, 3) float array (e.g. a store's memory map).
        indices: (n,) int training sample indices.
        keys: (n,) hashable group of each of those samples (e.g. the expression label).

    Returns:
        ``(table, group)``: (G, V, 3) float32 target per group, (n,) int64 group of each sample.
    """
    from facefactor.data.tables import group_means

    idx = np.asarray(indices, dtype=np.int64)
    keys = np.asarray(keys)
    if idx.ndim != 1 or keys.shape != idx.shape or idx.size == 0:
        raise ValueError(f"mean_face_expression_targets: expected matching non-empty (n,) indices and keys, "
                         f"got {idx.shape} and {keys.shape}")
    g = group_means(vertices, keys, idx, chunk=chunk)
    return (g.means - g.overall).astype(np.float32), g.group
