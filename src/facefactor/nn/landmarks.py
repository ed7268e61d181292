"""Landmark generation, local coordinates and blend weights (Gu 2024, §4.1.3, Fig. 4.3; after
ImFace, Zheng et al. CVPR 2022).

A deformation module predicts K landmarks from its code (:class:`LandmarkNet`, table B.3: a
LeakyReLU MLP), expresses every point relative to each of them (:func:`relative_coordinates`) and
blends the K local fields it predicts there with softmax weights of the point
(:class:`BlendWeightsNet`, table B.4).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

__all__ = ["LandmarkNet", "BlendWeightsNet", "relative_coordinates", "blend"]


def _leaky_mlp(widths: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for k in range(len(widths) - 2):
        layers += [nn.Linear(widths[k], widths[k + 1]), nn.LeakyReLU(0.2)]
    layers.append(nn.Linear(widths[-2], widths[-1]))
    return nn.Sequential(*layers)


class LandmarkNet(nn.Module):
    """K landmarks from a code: ``base + MLP(z)`` (LeakyReLU hidden layers, linear output).

    ``base`` (K, 3) is a buffer (e.g. the template's landmarks), so the output starts near it;
    the last layer starts at zero.

    Shapes:
        - input: (B, latent)
        - output: (B, K, 3)

    Args:
        latent: code size.
        hidden: hidden widths (table B.3: 256, 256).
        base: (K, 3) float initial landmarks.
    """

    def __init__(self, latent: int, hidden: Sequence[int], base: Tensor):
        super().__init__()
        if base.ndim != 2 or base.shape[1] != 3:
            raise ValueError(f"landmark base: expected shape (K, 3), got {tuple(base.shape)}")
        self.register_buffer("base", base.detach().clone().float())
        self.mlp = _leaky_mlp([latent, *hidden, base.numel()])
        with torch.no_grad():
            self.mlp[-1].weight.zero_()
            self.mlp[-1].bias.zero_()

    @property
    def num_landmarks(self) -> int:
        return int(self.base.shape[0])

    def forward(self, z: Tensor) -> Tensor:
        out = self.mlp(z).reshape(z.shape[0], -1, 3)  # (B, K, 3)
        return out + self.base.to(out.dtype)


class BlendWeightsNet(nn.Module):
    """Softmax blend weights of K local fields at each point (LeakyReLU MLP, softmax output).

    Shapes:
        - input: (..., in_features)
        - output: (..., K), non-negative, summing to 1 over the last dimension

    Args:
        in_features: 3 for point coordinates (table B.4).
        hidden: hidden widths (table B.4: 128, 128).
        num_fields: K.
    """

    def __init__(self, in_features: int, hidden: Sequence[int], num_fields: int):
        super().__init__()
        self.mlp = _leaky_mlp([in_features, *hidden, num_fields])

    def forward(self, x: Tensor) -> Tensor:
        return torch.softmax(self.mlp(x), dim=-1)


def relative_coordinates(points: Tensor, landmarks: Tensor) -> Tensor:
    """Every point relative to every landmark, concatenated.

    Args:
        points: (B, P, 3).
        landmarks: (B, K, 3).

    Returns:
        (B, P, 3K): ``[p - l_1, ..., p - l_K]``.
    """
    if points.ndim != 3 or landmarks.ndim != 3 or points.shape[0] != landmarks.shape[0]:
        raise ValueError(f"expected points (B, P, 3) and landmarks (B, K, 3), got {tuple(points.shape)} "
                         f"and {tuple(landmarks.shape)}")
    rel = points[:, :, None, :] - landmarks[:, None, :, :]  # (B, P, K, 3)
    return rel.reshape(points.shape[0], points.shape[1], -1)


def blend(local: Tensor, weights: Tensor) -> Tensor:
    """``sum_k w_k f_k`` of K local fields.

    Args:
        local: (B, P, K, C) the fields.
        weights: (B, P, K).

    Returns:
        (B, P, C).
    """
    return torch.einsum("bpkc,bpk->bpc", local, weights)
