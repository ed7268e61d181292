"""PointNet: a shared per-point MLP, max pooling and fully connected layers (Qi et al., CVPR 2017).

The classification branch of PointNet without its input and feature transforms (T-Nets), which
is what Gu (2024, §3.1, Figure B.1) uses as the encoder of the VAE-GAN and as the base of its
identity discriminator::

    h_p = mlp_point(x_p)            for every point p (the same weights for all points)
    g   = max_p h_p                 (channel-wise max over the points)
    y   = mlp_head(g)

Because every point goes through the same MLP on its own and the max is taken per channel,
``y`` does not depend on the order of the points: permuting them permutes the rows of ``h`` and
leaves ``g`` and ``y`` bit for bit unchanged (tested with ``torch.equal``; batch normalisation in
training mode, which averages over the points, is the one exception). Nor does it depend on
their number, so a model trained on registered meshes can encode a point cloud of any size.
"""

from __future__ import annotations

from typing import Sequence

from torch import Tensor, nn

__all__ = ["PointNet", "NORMS", "ACTIVATIONS"]

#: Normalisation after each hidden layer: "none", "batch" (BatchNorm1d over channels; its
#: training-mode statistics pool over batch and points) or "layer" (LayerNorm over the channels of
#: each point / feature vector, so it is per point and order independent in training too).
NORMS = ("none", "batch", "layer")
ACTIVATIONS = {"relu": nn.ReLU, "leaky_relu": lambda: nn.LeakyReLU(0.2), "elu": nn.ELU}


class _ChannelNorm(nn.Module):
    """Normalise the last dimension of (..., C) features (BatchNorm1d or LayerNorm)."""

    def __init__(self, kind: str, channels: int):
        super().__init__()
        self.kind = kind
        self.norm = nn.BatchNorm1d(channels) if kind == "batch" else nn.LayerNorm(channels)

    def forward(self, x: Tensor) -> Tensor:
        if self.kind == "batch":
            shape = x.shape
            return self.norm(x.reshape(-1, shape[-1])).reshape(shape)
        return self.norm(x)


def _mlp(channels: Sequence[int], norm: str, activation: str) -> nn.Sequential:
    """Linear -> norm -> activation for each consecutive pair of widths."""
    layers: list[nn.Module] = []
    for k in range(len(channels) - 1):
        layers.append(nn.Linear(channels[k], channels[k + 1]))
        if norm != "none":
            layers.append(_ChannelNorm(norm, channels[k + 1]))
        layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class PointNet(nn.Module):
    """Permutation-invariant point-set network: per-point MLP, max pooling, fully connected head.

    The per-point MLP is a stack of ``nn.Linear`` applied to the last dimension of (B, P, C),
    the same map as PointNet's 1x1 ``Conv1d``; every hidden layer is followed by the norm (if any)
    and the activation. The head's last layer is plain linear when ``out_channels`` is given.

    Shapes:
        - input: (B, P, C_in) or (P, C_in) float, P >= 1 points in any order
        - per-point features (:meth:`point_features`): (B, P, point_channels[-1])
        - global feature (:meth:`global_feature`): (B, point_channels[-1])
        - output: (B, C_out) or (C_out,), with C_out = ``out_channels`` if given, else
          ``head_channels[-1]`` (else ``point_channels[-1]``)

    Args:
        in_channels: C_in (3 for xyz; 6 for a per-vertex concatenated pair of faces).
        point_channels: widths of the shared per-point MLP (PointNet: 64, 128, 1024).
        head_channels: widths of the hidden fully connected layers after pooling (PointNet:
            512, 256); may be empty.
        out_channels: width of a last plain linear layer; None for none.
        norm: one of :data:`NORMS`.
        activation: one of :data:`ACTIVATIONS` ("relu", "leaky_relu", "elu").

    Raises:
        ValueError: for non-positive widths, an empty ``point_channels`` or an unknown norm or
            activation.
    """

    def __init__(self, in_channels: int, point_channels: Sequence[int] = (64, 128, 1024),
                 head_channels: Sequence[int] = (512, 256), out_channels: int | None = None,
                 norm: str = "none", activation: str = "relu"):
        super().__init__()
        point_channels, head_channels = [int(c) for c in point_channels], [int(c) for c in head_channels]
        if not point_channels:
            raise ValueError("PointNet: point_channels must name at least one layer")
        widths = [int(in_channels), *point_channels, *head_channels]
        widths += [] if out_channels is None else [int(out_channels)]
        if any(c < 1 for c in widths):
            raise ValueError(f"PointNet: expected positive channel widths, got {widths}")
        if norm not in NORMS:
            raise ValueError(f"PointNet: norm must be one of {NORMS}, got {norm!r}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"PointNet: activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.in_channels = int(in_channels)
        self.out_channels = widths[-1]
        self.point_mlp = _mlp([self.in_channels, *point_channels], norm, activation)
        head = [point_channels[-1], *head_channels]
        self.head_mlp = _mlp(head, norm, activation)
        self.out = nn.Linear(head[-1], int(out_channels)) if out_channels is not None else None

    def _check(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"PointNet: expected a torch.Tensor of points, got {type(x).__name__}")
        if x.ndim != 3 or x.shape[-1] != self.in_channels:
            raise ValueError(f"PointNet: expected points of shape (B, P, {self.in_channels}), got {tuple(x.shape)}")
        if x.shape[1] < 1:
            raise ValueError("PointNet: expected at least one point per set, got P = 0")
        if not x.is_floating_point():
            raise TypeError(f"PointNet: expected floating-point points, got {x.dtype}")
        return x

    def point_features(self, x: Tensor) -> Tensor:
        """Per-point features (B, P, point_channels[-1]) of points x (B, P, C_in)."""
        return self.point_mlp(self._check(x))

    def global_feature(self, x: Tensor) -> Tensor:
        """The max-pooled feature (B, point_channels[-1]) of points x (B, P, C_in)."""
        return self.point_features(x).amax(dim=1)

    def forward(self, x: Tensor) -> Tensor:
        """The set's output (B, C_out) of points x (B, P, C_in); (P, C_in) gives (C_out,)."""
        if isinstance(x, Tensor) and x.ndim == 2:
            return self.forward(x.unsqueeze(0)).squeeze(0)
        y = self.head_mlp(self.global_feature(x))
        return self.out(y) if self.out is not None else y
