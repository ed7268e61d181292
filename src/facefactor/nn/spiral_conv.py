"""Spiral convolution on a fixed mesh topology (SpiralNet++, Gong et al. 2019, eq. 2).

Each vertex gathers the features of its spiral (a fixed-length, ordered sequence of itself and
its rings, :func:`facefactor.geometry.spirals.spiral_sequences`), concatenates them and applies
one linear layer:

    y_v = W [x_{s(v,1)} || x_{s(v,2)} || ... || x_{s(v,S)}] + b.

Because the order is fixed per vertex, the filter is anisotropic (unlike ChebConv's, which sees
only ring distances), and the layer is a gather plus one dense product: no sparse algebra.
Padding entries (-1) read as zero features.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from facefactor.nn._checks import batched_features

__all__ = ["SpiralConv"]


class SpiralConv(nn.Module):
    """Spiral convolution with a fixed spiral index table.

    Shapes:
        - input: (B, V, C_in) or (V, C_in) float
        - indices (buffer): (V, S) int64, entries in [-1, V); -1 is padding (zero features)
        - weight: (S * C_in, C_out) as an ``nn.Linear``; bias: (C_out,)
        - output: (B, V, C_out) or (V, C_out), same dtype and device as the input

    Args:
        in_channels: C_in.
        out_channels: C_out.
        indices: (V, S) int spiral table (numpy or torch), or None for a zero placeholder of
            ``num_vertices`` x ``length`` (filled by load_state_dict).
        num_vertices: V, required when ``indices`` is None.
        length: S, required when ``indices`` is None.
        bias: add a learned bias.

    Raises:
        ValueError: for non-positive channels, a table that is not 2-D, or entries outside [-1, V).
    """

    def __init__(self, in_channels: int, out_channels: int, indices: Any = None, *,
                 num_vertices: int | None = None, length: int | None = None, bias: bool = True):
        super().__init__()
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"expected positive channels, got {in_channels} -> {out_channels}")
        if indices is None:
            if num_vertices is None or length is None:
                raise ValueError("SpiralConv: give indices, or num_vertices and length for a placeholder")
            table = torch.zeros(num_vertices, length, dtype=torch.int64)
        else:
            table = torch.as_tensor(np.asarray(indices), dtype=torch.int64)
            if table.ndim != 2 or table.shape[1] < 1:
                raise ValueError(f"indices: expected shape (V, S) with S >= 1, got {tuple(table.shape)}")
            v = table.shape[0]
            if table.numel() and (int(table.min()) < -1 or int(table.max()) >= v):
                raise ValueError(f"indices: expected entries in [-1, {v}), got "
                                 f"[{int(table.min())}, {int(table.max())}]")
        self.in_channels, self.out_channels = in_channels, out_channels
        # padding (-1) points at an extra zero row appended to the features
        self.register_buffer("indices", torch.where(table < 0, table.shape[0], table))
        self.linear = nn.Linear(table.shape[1] * in_channels, out_channels, bias=bias)
        self.reset_parameters()

    @classmethod
    def from_faces(cls, in_channels: int, out_channels: int, faces: Any, length: int,
                   num_vertices: int | None = None, dilation: int = 1, **kwargs: Any) -> "SpiralConv":
        """Build the layer with the spirals of a triangle mesh (see ``spiral_sequences``)."""
        from facefactor.geometry.spirals import spiral_sequences

        table = spiral_sequences(faces, length, num_vertices, dilation=dilation)
        return cls(in_channels, out_channels, table, **kwargs)

    @property
    def num_vertices(self) -> int:
        return self.indices.shape[0]

    @property
    def length(self) -> int:
        return self.indices.shape[1]

    def reset_parameters(self) -> None:
        """Glorot-uniform over the S * C_in gathered inputs (the layer's true fan-in), zero bias."""
        fan_in = self.length * self.in_channels
        bound = math.sqrt(6.0 / (fan_in + self.out_channels))
        nn.init.uniform_(self.linear.weight, -bound, bound)
        if self.linear.bias is not None:
            nn.init.zeros_(self.linear.bias)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, length={self.length}, "
                f"num_vertices={self.num_vertices}, bias={self.linear.bias is not None}")

    def forward(self, x: Tensor) -> Tensor:
        x, unbatched = batched_features(x, self.num_vertices, self.in_channels)
        b, v, c = x.shape
        padded = torch.cat([x, x.new_zeros(b, 1, c)], dim=1)  # (B, V + 1, C_in): row V is padding
        # index_select, not advanced indexing: on CPU its forward and backward (index_add_) take
        # about a third of the time of ``padded[:, idx]`` and its index_put_ backward
        gathered = torch.index_select(padded, 1, self.indices.reshape(-1))  # (B, V * S, C_in)
        out = self.linear(gathered.reshape(b, v, self.length * c))
        return out[0] if unbatched else out
