"""CoMA's training loss (Ranjan et al. 2018, §4): the L1 (or L2) error of the coordinates
normalised per vertex by the training mean and standard deviation (or, not in the paper, the
mean vertex distance in mm)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from facefactor.models.coma import Coma

__all__ = ["coma_loss"]


def coma_loss(model: "Coma", verts: Tensor, kind: str = "l1") -> tuple[Tensor, dict[str, Tensor]]:
    """CoMA's training loss on a batch and the mean vertex distance in mm.

    Args:
        model: the autoencoder.
        verts: (B, V, 3) float faces, mm.
        kind: ``"l1"`` (mean absolute error) or ``"l2"`` (mean squared error) of the normalised
            coordinates, or ``"v2v"`` (not in the paper: the mean Euclidean vertex distance in
            mm, the E_avd the benchmarks report).

    Returns:
        ``(loss, {"v2v_mm": mean Euclidean vertex error in mm})``; both means over the batch.
    """
    x = model.normalize(verts)
    pred = model.decode_normalized(model.encode_normalized(x))
    diff = pred - x
    dist = (diff * model.std.to(diff.dtype)).norm(dim=-1)  # (B, V) mm
    if kind == "v2v":
        loss = dist.mean()
    else:
        loss = diff.abs().mean() if kind == "l1" else diff.square().mean()
    v2v = dist.detach().mean()
    return loss, {"v2v_mm": v2v}
