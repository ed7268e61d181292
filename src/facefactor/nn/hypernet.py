"""A hyper-network that maps latent codes to the weights of a SIREN (Sitzmann et al. 2020, §4.4).

Gu (2024, §4.1.3, table B.2) maps each deformation module's latent code through a ReLU MLP to
every weight and bias of that module's SIREN Deform-Net::

    theta = H(z) = W_3 relu(W_2 relu(W_1 z + b_1) + b_2) + b_3,      theta in R^{N_w}

and runs the Deform-Net with ``theta`` (:func:`facefactor.nn.siren.siren_forward`), so a batch of
B codes gives B different networks in one call.

Initialisation: the last layer's weights are the default ``nn.Linear`` initialisation divided by
``weight_scale_down`` (100, as Sitzmann et al.'s hyper-network initialisation) and its bias is
set so that the zero code generates exactly the flattened parameters of a freshly
SIREN-initialised network; a code perturbs it, the more the smaller ``weight_scale_down``.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from facefactor.nn.siren import Siren, siren_forward

__all__ = ["HyperNet", "HyperSiren"]


class HyperNet(nn.Module):
    """ReLU MLP from a code to a flat parameter vector, split into per-layer weights and biases.

    Shapes:
        - input: (B, latent)
        - output of :meth:`forward`: per layer (B, out, in) weights and (B, out) biases

    Args:
        latent: code size L.
        hidden: widths of the hidden ReLU layers (table B.2: two of width L).
        sizes: (out, in) weight shapes of the target network.
        init_params: the flat initial target parameters (the last layer's bias), N_w values.
        weight_scale_down: the last layer's weights are divided by this.
    """

    def __init__(self, latent: int, hidden: Sequence[int], sizes: Sequence[tuple[int, int]],
                 init_params: Tensor | None = None, weight_scale_down: float = 100.0):
        super().__init__()
        if latent < 1:
            raise ValueError(f"hyper-network latent size: expected >= 1, got {latent}")
        self.sizes = [tuple(int(v) for v in s) for s in sizes]
        self.num_params = sum(o * i + o for o, i in self.sizes)
        layers: list[nn.Module] = []
        width = latent
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Linear(width, self.num_params)
        with torch.no_grad():
            self.out.weight.div_(weight_scale_down)
            if init_params is not None:
                if init_params.shape != (self.num_params,):
                    raise ValueError(f"init_params: expected shape ({self.num_params},), got {tuple(init_params.shape)}")
                # the zero code gives exactly ``init_params``: the bias takes away what the hidden
                # layers' relu(bias) passes through the last layer, so a smaller scale-down (a
                # network that depends on its code more from the start) leaves the start intact
                h0 = self.mlp(torch.zeros(1, latent))
                self.out.bias.copy_(init_params - (h0 @ self.out.weight.T)[0])
        self.latent = latent

    def flat(self, z: Tensor) -> Tensor:
        """(B, N_w) flat parameters of the target network."""
        if z.ndim != 2 or z.shape[1] != self.latent:
            raise ValueError(f"expected codes of shape (B, {self.latent}), got {tuple(z.shape)}")
        return self.out(self.mlp(z))

    def split(self, theta: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """Per-layer weights (B, out, in) and biases (B, out) of flat parameters (B, N_w).

        The order is, per layer, its weight (row major) then its bias.
        """
        weights, biases = [], []
        at = 0
        B = theta.shape[0]
        for o, i in self.sizes:
            weights.append(theta[:, at:at + o * i].reshape(B, o, i))
            at += o * i
            biases.append(theta[:, at:at + o])
            at += o
        return weights, biases

    def forward(self, z: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        return self.split(self.flat(z))


def _flatten_params(weights: Sequence[Tensor], biases: Sequence[Tensor]) -> Tensor:
    return torch.cat([t for w, b in zip(weights, biases) for t in (w.reshape(-1), b.reshape(-1))])


class HyperSiren(nn.Module):
    """A SIREN whose parameters a :class:`HyperNet` generates from a code.

    Shapes:
        - codes: (B, latent)
        - points: (B, P, in_features)
        - output: (B, P, out_features)

    Args:
        latent: code size.
        hyper_hidden: hidden widths of the hyper-network.
        in_features, hidden, num_hidden, out_features: the SIREN (see :class:`Siren`).
        omega_0: frequency factor.
        last_scale: scale of the SIREN's initial last layer (0.01: a field that starts near zero).
        weight_scale_down: the hyper-network's last layer's weights are divided by this (100).
    """

    def __init__(self, latent: int, hyper_hidden: Sequence[int], in_features: int, hidden: int,
                 num_hidden: int, out_features: int, omega_0: float = 30.0, last_scale: float = 1.0,
                 weight_scale_down: float = 100.0):
        super().__init__()
        template = Siren(in_features, hidden, num_hidden, out_features, omega_0=omega_0, last_scale=last_scale)
        init = _flatten_params(*template.params()).detach()
        self.hyper = HyperNet(latent, hyper_hidden, template.sizes, init_params=init,
                              weight_scale_down=weight_scale_down)
        self.omega_0 = float(omega_0)

    def forward(self, points: Tensor, z: Tensor) -> Tensor:
        weights, biases = self.hyper(z)
        return siren_forward(points, weights, biases, self.omega_0)
