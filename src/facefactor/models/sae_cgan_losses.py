"""The losses of SAE-cGAN (Taherkhani et al., WACV 2023, §3.1), as functions tests can call alone.

The supervised autoencoder minimises ``sae_loss``: the reconstruction MSE of the offsets plus the
identity cross-entropy of the identity code and the expression term of the expression code
(cross-entropy of the class, or MSE of the standardised AU vector). The discriminator of the
conditional GAN minimises ``discriminator_loss`` (BCE real / fake + the classification terms on
both), the generators ``generator_loss`` (non-saturating BCE + the classification terms of the
fakes); see :mod:`facefactor.models.sae_cgan`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["NO_CLASS", "discriminator_loss", "generator_loss", "sae_loss"]

#: The identity class of a sample of no training identity (a part-swapped composite): left out
#: of the identity cross-entropy.
NO_CLASS = -100


def sae_loss(recon: Tensor, target: Tensor, id_logits: Tensor, id_class: Tensor, exp_out: Tensor,
             exp_target: Tensor, weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
             ) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 1: L1 reconstruction + identity CE + expression CE (or MSE for AU vectors).

    Args:
        recon, target: (B, D) normalised offsets; the L1 is the mean over samples and coordinates.
        id_logits: (B, C_id); id_class: (B,) int64, :data:`NO_CLASS` for a sample of no training
            identity (left out: the identity term is the mean over the others, 0 without any).
        exp_out: (B, C_exp) logits with ``exp_target`` (B,) int64 classes, or (B, K) AU
            predictions with ``exp_target`` (B, K) float (then mean squared error).
        weights: (recon, id, exp).

    Returns:
        (total, {"l1", "id_ce", "exp"}).
    """
    l1 = (recon - target).abs().mean()
    known = id_class != NO_CLASS
    if bool(known.all()):
        id_ce = F.cross_entropy(id_logits, id_class)
    elif bool(known.any()):
        id_ce = F.cross_entropy(id_logits[known], id_class[known])
    else:
        id_ce = id_logits.sum() * 0.0
    exp = _exp_loss(exp_out, exp_target)
    total = weights[0] * l1 + weights[1] * id_ce + weights[2] * exp
    return total, {"l1": l1, "id_ce": id_ce, "exp": exp}


def _exp_loss(out: Tensor, target: Tensor) -> Tensor:
    if target.dtype == torch.int64:
        return F.cross_entropy(out, target)
    return F.mse_loss(out, target.to(out.dtype))


def _exp_weight(exp_target: Tensor, class_weight: float, au_weight: float | None) -> float:
    if exp_target.dtype == torch.int64 or au_weight is None:
        return float(class_weight)
    return float(au_weight)


def discriminator_loss(real: tuple[Tensor, Tensor, Tensor], fake: tuple[Tensor, Tensor, Tensor],
                       id_class: Tensor, exp_target: Tensor, class_weight: float = 1.0,
                       au_weight: float | None = None) -> Tensor:
    """AC-GAN discriminator loss (eq. 2-4 maximised): BCE of the source + class terms on both.

    Args:
        real, fake: discriminator outputs (source logit (B,), identity logits (B, C_id),
            expression logits (B, C_exp) or AU predictions (B, K)) of real and fake codes.
        id_class: (B,) identity classes of both (the fakes were generated for the reals' classes).
        exp_target: (B,) expression classes or (B, K) AU vectors (standardised), likewise.
        class_weight: weight of the identity terms and of the expression class terms.
        au_weight: weight of the two AU mean-squared-error terms when ``exp_target`` is float
            (None: ``class_weight``).
    """
    src = F.binary_cross_entropy_with_logits(real[0], torch.ones_like(real[0])) + \
        F.binary_cross_entropy_with_logits(fake[0], torch.zeros_like(fake[0]))
    ids = F.cross_entropy(real[1], id_class) + F.cross_entropy(fake[1], id_class)
    exp = _exp_loss(real[2], exp_target) + _exp_loss(fake[2], exp_target)
    return src + class_weight * ids + _exp_weight(exp_target, class_weight, au_weight) * exp


def generator_loss(fake: tuple[Tensor, Tensor, Tensor], id_class: Tensor, exp_target: Tensor,
                   class_weight: float = 1.0, au_weight: float | None = None) -> Tensor:
    """The generators' loss: non-saturating BCE (fake judged real) + class terms of the fakes
    (the AU term weighted by ``au_weight`` when ``exp_target`` is float; None: ``class_weight``)."""
    src = F.binary_cross_entropy_with_logits(fake[0], torch.ones_like(fake[0]))
    return src + class_weight * F.cross_entropy(fake[1], id_class) + \
        _exp_weight(exp_target, class_weight, au_weight) * _exp_loss(fake[2], exp_target)
