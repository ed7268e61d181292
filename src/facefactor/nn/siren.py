"""SIREN: multilayer perceptrons with sine activations (Sitzmann et al., NeurIPS 2020).

Each hidden layer computes ``sin(omega_0 * (W x + b))``; the last layer is linear. The
initialisation of Sitzmann et al. (§3.2) keeps the pre-activations of every layer distributed
alike whatever the depth:

- first layer: ``W ~ U(-1 / n_in, 1 / n_in)`` (so ``omega_0 W x`` spans several periods);
- every later layer: ``W ~ U(-sqrt(6 / n_in) / omega_0, sqrt(6 / n_in) / omega_0)``;
- biases as ``nn.Linear`` (``U(-1 / sqrt(n_in), 1 / sqrt(n_in))``).

``omega_0 = 30`` in every layer, as in the paper's code. The module :class:`Siren` owns its
parameters; :func:`siren_forward` runs the same network with weights given per batch item (as a
hyper-network produces them, :mod:`facefactor.nn.hypernet`), so one call evaluates B different
SIRENs on B point sets.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

__all__ = ["SineLayer", "Siren", "siren_layer_sizes", "siren_init_", "siren_forward"]


def siren_init_(weight: Tensor, first: bool, omega_0: float = 30.0) -> Tensor:
    """Fill ``weight`` (out, in) in place with Sitzmann et al.'s uniform initialisation.

    Args:
        weight: (out, in) float tensor.
        first: the first layer (``U(-1/in, 1/in)``) or a later one (``U(-sqrt(6/in)/omega_0, ...)``).
        omega_0: the frequency factor of the sine.

    Returns:
        ``weight``.
    """
    n_in = weight.shape[-1]
    bound = 1.0 / n_in if first else math.sqrt(6.0 / n_in) / omega_0
    with torch.no_grad():
        return weight.uniform_(-bound, bound)


class SineLayer(nn.Module):
    """``sin(omega_0 * (W x + b))`` with SIREN initialisation.

    Shapes:
        - input: (..., in_features)
        - output: (..., out_features)

    Args:
        in_features, out_features: widths.
        first: initialise as the first layer of a SIREN.
        omega_0: frequency factor (30 in Sitzmann et al.).
    """

    def __init__(self, in_features: int, out_features: int, first: bool = False, omega_0: float = 30.0):
        super().__init__()
        self.omega_0 = float(omega_0)
        self.first = bool(first)
        self.linear = nn.Linear(in_features, out_features)
        siren_init_(self.linear.weight, self.first, self.omega_0)

    def forward(self, x: Tensor) -> Tensor:
        return torch.sin(self.omega_0 * self.linear(x))


def siren_layer_sizes(in_features: int, hidden: int, num_hidden: int, out_features: int) -> list[tuple[int, int]]:
    """The (out, in) weight shapes of a SIREN: ``num_hidden`` sine layers of width ``hidden``
    (the first from ``in_features``) and a last linear layer to ``out_features``.

    Gu (2024, table B.1) uses ``num_hidden = 4`` (five fully connected layers).
    """
    if num_hidden < 1:
        raise ValueError(f"a SIREN needs at least one sine layer, got num_hidden={num_hidden}")
    for name, value in (("in_features", in_features), ("hidden", hidden), ("out_features", out_features)):
        if value < 1:
            raise ValueError(f"SIREN {name}: expected >= 1, got {value}")
    sizes = [(hidden, in_features)] + [(hidden, hidden)] * (num_hidden - 1) + [(out_features, hidden)]
    return sizes


class Siren(nn.Module):
    """A SIREN: ``num_hidden`` :class:`SineLayer` and a last linear layer.

    Shapes:
        - input: (..., in_features)
        - output: (..., out_features)

    Args:
        in_features, hidden, num_hidden, out_features: see :func:`siren_layer_sizes`.
        omega_0: frequency factor of every sine layer.
        last_scale: the last layer's SIREN-initialised weights and biases are multiplied by this
            (e.g. 0.01 so that a deformation field starts near zero).
    """

    def __init__(self, in_features: int, hidden: int, num_hidden: int, out_features: int,
                 omega_0: float = 30.0, last_scale: float = 1.0):
        super().__init__()
        sizes = siren_layer_sizes(in_features, hidden, num_hidden, out_features)
        self.omega_0 = float(omega_0)
        self.layers = nn.ModuleList(SineLayer(i, o, first=k == 0, omega_0=omega_0)
                                    for k, (o, i) in enumerate(sizes[:-1]))
        self.last = nn.Linear(hidden, out_features)
        siren_init_(self.last.weight, False, omega_0)
        with torch.no_grad():
            self.last.weight.mul_(last_scale)
            self.last.bias.mul_(last_scale)

    @property
    def sizes(self) -> list[tuple[int, int]]:
        return [tuple(layer.linear.weight.shape) for layer in self.layers] + [tuple(self.last.weight.shape)]

    def params(self) -> tuple[list[Tensor], list[Tensor]]:
        """This network's weights and biases in :func:`siren_forward`'s order."""
        weights = [layer.linear.weight for layer in self.layers] + [self.last.weight]
        biases = [layer.linear.bias for layer in self.layers] + [self.last.bias]
        return weights, biases

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x)
        return self.last(x)


def siren_forward(x: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor], omega_0: float = 30.0) -> Tensor:
    """A SIREN whose weights are given per batch item.

    Args:
        x: (B, P, in) float points.
        weights: per layer (B, out, in).
        biases: per layer (B, out).
        omega_0: frequency factor of the sine layers (all but the last).

    Returns:
        (B, P, out) float.
    """
    if len(weights) != len(biases) or not weights:
        raise ValueError(f"expected as many weights as biases (>= 1), got {len(weights)} and {len(biases)}")
    if x.ndim != 3 or x.shape[-1] != weights[0].shape[-1]:
        raise ValueError(f"expected points of shape (B, P, {weights[0].shape[-1]}), got {tuple(x.shape)}")
    last = len(weights) - 1
    for k, (w, b) in enumerate(zip(weights, biases)):
        x = torch.baddbmm(b[:, None, :], x, w.transpose(1, 2))  # (B, P, out)
        if k < last:
            x = torch.sin(omega_0 * x)
    return x
