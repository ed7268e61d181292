"""MLP: a stack of fully connected layers, the block the code-to-mesh decoders and the code
networks of the seed methods are made of."""

from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

from facefactor.nn.pointnet import ACTIVATIONS

__all__ = ["MLP"]


class MLP(nn.Module):
    """``Linear -> act -> ... -> Linear``: a fully connected net, no activation at the end.

    Args:
        in_features: input width.
        hidden: widths of the hidden layers (each followed by the activation); empty: one Linear.
        out_features: output width.
        activation: a key of :data:`facefactor.nn.pointnet.ACTIVATIONS` ("relu", "leaky_relu"
            (slope 0.2), "elu").

    Attributes:
        hidden: the hidden layers (``nn.Sequential``).
        out: the last ``nn.Linear``.

    Shapes:
        - input: (B, in_features)
        - output: (B, out_features)
    """

    def __init__(self, in_features: int, hidden: Sequence[int], out_features: int, activation: str = "relu"):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"MLP: activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        widths = [int(in_features), *[int(h) for h in hidden]]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(widths[-1], int(out_features))

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.hidden(x))
