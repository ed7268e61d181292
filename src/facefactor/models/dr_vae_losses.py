"""The losses of the DR-VAE decomposition and fusion model (Jiang et al. 2019, eq. 3-6).

All feature tensors are the model's normalised per-vertex features (B, V, C) (C = 9 for the
deformation representation, 3 for the Euclidean ablation). ``||.||_1`` is the mean absolute error
over every entry of the batch (as Keras' mean absolute error, so the loss does not grow with V):

- eq. 3, the branches: ``L_id = ||G_id - D_id(z_id)||_1`` and ``L_exp = ||G_exp - D_exp(z_exp)||_1``
  with ``z ~ Q(z | G)`` (reparameterised), and the KL terms
  ``KL(Q(z | G) || N(0, I)) = 1/2 sum_l (sigma_l^2 + mu_l^2 - 1 - log sigma_l^2)``, a mean over
  the batch of the sum over latent dimensions.
- eq. 4, the fusion: ``L_rec = ||F([G^_id, G^_exp]) - G_ori||_1``.
- eq. 5, disentangling: ``L_dis = ||D_exp(E_exp(G^_id)) - G_bar||_1 + ||D_id(E_id(G^_exp)) - G_bar||_1``:
  the expression branch applied to the identity branch's output (a neutral face) and the identity
  branch applied to the expression branch's output (an expression on the mean face) both return
  the mean neutral face's feature ``G_bar``.
- eq. 6: ``L_total = L_rec + L_dis + L_id + L_exp + alpha_id KL_id + alpha_exp KL_exp``
  (alpha = 1e-5, §4.1); the weights of the other terms are 1 in the paper and configurable here.

The model the phase losses receive (:class:`facefactor.models.dr_vae.DRVAE`) provides
``branch(name, x, verts)`` -> a branch's pass ``(g, mu, logvar, z, lin)`` (``name`` "id" or
"exp"; ``verts`` the faces whose features ``x`` are, which a ``residual="linear"`` model encodes
with its linear model, else ignored), ``fuse_outputs(o_id, o_exp)`` -> the fused features,
``branch_vertices(name, out)`` -> the mesh of a branch's output (None when the model does not
need it to encode) and the buffer ``mean_feature`` (V, C). Batches are dicts with ``"x"`` (the
input's features, which are also the fusion target G_ori), ``"id"`` (the identity mesh's),
``"exp"`` (the expression mesh's) and, for a ``residual="linear"`` model, ``"verts"`` (the faces).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import torch
from torch import Tensor, nn

__all__ = [
    "LossWeights",
    "PHASES",
    "l1_loss",
    "kl_divergence",
    "branch_loss",
    "reconstruction_loss",
    "disentangling_loss",
    "total_loss",
    "phase_loss",
]

#: Training phases in order (§3.4): identity branch, expression branch, fusion, end to end.
PHASES = ("id", "exp", "fusion", "joint")


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms of eq. 6 (paper: 1 for every term, 1e-5 for the KL terms)."""

    rec: float = 1.0
    dis: float = 1.0
    id: float = 1.0
    exp: float = 1.0
    kl_id: float = 1e-5
    kl_exp: float = 1e-5


def l1_loss(pred: Tensor, target: Tensor) -> Tensor:
    """``||pred - target||_1`` as the mean absolute difference over all entries.

    Args:
        pred: (B, V, C) float.
        target: (B, V, C) or broadcastable (e.g. (V, C) for the mean face).

    Returns:
        0-d tensor.
    """
    return (pred - target).abs().mean()


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """``KL(N(mu, diag(exp(logvar))) || N(0, I))``, summed over latent dimensions, mean over the batch.

    Args:
        mu: (B, L) float.
        logvar: (B, L) float log-variances.

    Returns:
        0-d tensor (0 exactly for mu = 0, logvar = 0).
    """
    return 0.5 * (logvar.exp() + mu * mu - 1.0 - logvar).sum(dim=-1).mean()


def branch_loss(pred: Tensor, target: Tensor, mu: Tensor, logvar: Tensor, kl_weight: float
                ) -> tuple[Tensor, dict[str, Tensor]]:
    """One branch of eq. 3: ``||target - pred||_1 + kl_weight KL``.

    Returns:
        ``(loss, {"l1": ..., "kl": ...})``.
    """
    l1 = l1_loss(pred, target)
    kl = kl_divergence(mu, logvar)
    return l1 + kl_weight * kl, {"l1": l1.detach(), "kl": kl.detach()}


def reconstruction_loss(fused: Tensor, original: Tensor) -> Tensor:
    """Eq. 4: ``||F(G_cat) - G_ori||_1``."""
    return l1_loss(fused, original)


def disentangling_loss(model: nn.Module, o_id: Any, o_exp: Any, mean_feature: Tensor) -> Tensor:
    """Eq. 5: each branch applied to the other branch's output returns the mean face's feature.

    Args:
        model: provides ``branch`` and ``branch_vertices`` (see the module docstring).
        o_id: the identity branch's pass (its ``g`` (B, V, C), the identity mesh's features).
        o_exp: the expression branch's pass.
        mean_feature: (V, C) the mean neutral face's feature ``G_bar``.

    Returns:
        0-d tensor.
    """
    exp_of_id = model.branch("exp", o_id[0], model.branch_vertices("id", o_id))[0]
    id_of_exp = model.branch("id", o_exp[0], model.branch_vertices("exp", o_exp))[0]
    return l1_loss(exp_of_id, mean_feature) + l1_loss(id_of_exp, mean_feature)


def total_loss(model: nn.Module, x: Tensor, g_id_target: Tensor, g_exp_target: Tensor,
               weights: LossWeights = LossWeights(), verts: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 6, the end-to-end loss on a batch.

    Args:
        model: the DR-VAE.
        x: (B, V, C) input features (also the fusion target G_ori).
        g_id_target: (B, V, C) the identity meshes' features G_id.
        g_exp_target: (B, V, C) the expression meshes' features G_exp.
        weights: the term weights.
        verts: (B, V, 3) the input faces (for a ``residual="linear"`` model).

    Returns:
        ``(loss, logs)`` with logs ``rec``, ``dis``, ``id``, ``exp``, ``kl_id``, ``kl_exp``.
    """
    o_id = model.branch("id", x, verts)
    o_exp = model.branch("exp", x, verts)
    rec = reconstruction_loss(model.fuse_outputs(o_id, o_exp), x)
    dis = disentangling_loss(model, o_id, o_exp, model.mean_feature.to(x.dtype))
    l_id = l1_loss(o_id[0], g_id_target)
    l_exp = l1_loss(o_exp[0], g_exp_target)
    kl_id = kl_divergence(o_id[1], o_id[2])
    kl_exp = kl_divergence(o_exp[1], o_exp[2])
    loss = (weights.rec * rec + weights.dis * dis + weights.id * l_id + weights.exp * l_exp
            + weights.kl_id * kl_id + weights.kl_exp * kl_exp)
    logs = {"rec": rec, "dis": dis, "id": l_id, "exp": l_exp, "kl_id": kl_id, "kl_exp": kl_exp}
    return loss, {k: v.detach() for k, v in logs.items()}


LossFn = Callable[[nn.Module, Mapping[str, Any], Any], "tuple[Tensor, dict[str, Tensor]]"]


def phase_loss(phase: str, weights: LossWeights = LossWeights()) -> LossFn:
    """The Trainer loss function ``loss_fn(model, batch, info)`` of one training phase (§3.4).

    - ``"id"``: eq. 3's identity terms (batch ``x``, ``id``).
    - ``"exp"``: eq. 3's expression terms (batch ``x``, ``exp``).
    - ``"fusion"``: eq. 4 with both branches frozen (their outputs computed without gradients).
    - ``"joint"``: eq. 6, everything trained.

    Raises:
        ValueError: for an unknown phase.
    """
    if phase not in PHASES:
        raise ValueError(f"unknown DR-VAE training phase {phase!r}; expected one of {', '.join(PHASES)}")

    def loss_id(model: nn.Module, batch: Mapping[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        pred, mu, lv = model.branch("id", batch["x"], batch.get("verts"))[:3]
        return branch_loss(pred, batch["id"], mu, lv, weights.kl_id)

    def loss_exp(model: nn.Module, batch: Mapping[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        pred, mu, lv = model.branch("exp", batch["x"], batch.get("verts"))[:3]
        return branch_loss(pred, batch["exp"], mu, lv, weights.kl_exp)

    def loss_fusion(model: nn.Module, batch: Mapping[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        x = batch["x"]
        with torch.no_grad():
            o_id = model.branch("id", x, batch.get("verts"))
            o_exp = model.branch("exp", x, batch.get("verts"))
        rec = reconstruction_loss(model.fuse_outputs(o_id, o_exp), x)
        return rec, {"rec": rec.detach()}

    def loss_joint(model: nn.Module, batch: Mapping[str, Any], info: Any) -> tuple[Tensor, dict[str, Tensor]]:
        return total_loss(model, batch["x"], batch["id"], batch["exp"], weights, batch.get("verts"))

    return {"id": loss_id, "exp": loss_exp, "fusion": loss_fusion, "joint": loss_joint}[phase]
