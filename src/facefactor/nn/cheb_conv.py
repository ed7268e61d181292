"""Chebyshev spectral graph convolution on a fixed mesh topology (Defferrard et al. 2016).

The filter of ChebNet, as used by CoMA (Ranjan et al. 2018) and by Jiang et al. (2019, §3.1):

    y = sum_{k=0}^{K-1} T_k(L~) x W_k + b,    L~ = 2 L / lambda_max - I,

with ``L = I - D^-1/2 A D^-1/2`` the normalised graph Laplacian, ``T_k`` the Chebyshev
polynomials (``T_0 x = x``, ``T_1 x = L~ x``, ``T_k x = 2 L~ T_{k-1} x - T_{k-2} x``) and
``W_k`` (C_in, C_out) the trained coefficients. ``T_k(L~)`` is K-1 hops local, so the layer is a
localised filter that costs K-1 sparse products per call.

On a fixed topology the scaled Laplacian is a constant, so the layer stores it once (a
:class:`~facefactor.nn.pool.FixedSparseMatrix` buffer) and evaluates the recursion as sparse CSR
times dense products on the batch laid out as (V, B * C_in): one product per term for the whole
batch, instead of gathering and scattering messages along edges per sample.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from facefactor.nn._checks import batched_features
from facefactor.nn.pool import FixedSparseMatrix

__all__ = ["ChebConv", "chebyshev_basis"]


def chebyshev_basis(laplacian: FixedSparseMatrix, x: Tensor, K: int) -> list[Tensor]:
    """The K Chebyshev terms ``T_k(L~) x`` for features laid out as (V, K_feat).

    Args:
        laplacian: the scaled Laplacian ``L~`` (V, V).
        x: (V, N) float (e.g. N = B * C, the batch side by side).
        K: number of terms (>= 1).

    Returns:
        K tensors (V, N): ``[x, L~ x, T_2(L~) x, ...]``.
    """
    terms = [x]
    if K > 1:
        terms.append(laplacian.matmul_flat(x))
    for _ in range(2, K):
        terms.append(2.0 * laplacian.matmul_flat(terms[-1]) - terms[-2])
    return terms


class ChebConv(nn.Module):
    """Chebyshev graph convolution with a fixed scaled Laplacian.

    Shapes:
        - input: (B, V, C_in) or (V, C_in) float
        - laplacian (buffer): (V, V) sparse, the scaled Laplacian ``2 L / lambda_max - I``
        - weight: (K, C_in, C_out); bias: (C_out,)
        - output: (B, V, C_out) or (V, C_out), same dtype and device as the input

    Args:
        in_channels: C_in.
        out_channels: C_out.
        K: number of Chebyshev terms (filter size; CoMA uses 6). K = 1 is a per-vertex linear map.
        laplacian: the scaled Laplacian (scipy.sparse, torch sparse or dense, e.g. the first
            result of :func:`facefactor.geometry.laplacian.chebyshev_laplacian`); or None for
            zero placeholder buffers of ``num_vertices`` and ``nnz`` (filled by load_state_dict).
        num_vertices: V, required when ``laplacian`` is None.
        nnz: stored entries of the Laplacian, required when ``laplacian`` is None.
        bias: add a learned bias.

    Raises:
        ValueError: for K < 1, non-positive channels, or a non-square Laplacian.
    """

    def __init__(self, in_channels: int, out_channels: int, K: int, laplacian: Any = None, *,
                 num_vertices: int | None = None, nnz: int | None = None, bias: bool = True):
        super().__init__()
        if K < 1:
            raise ValueError(f"expected K >= 1 Chebyshev terms, got {K}")
        if in_channels < 1 or out_channels < 1:
            raise ValueError(f"expected positive channels, got {in_channels} -> {out_channels}")
        shape = None if num_vertices is None else (num_vertices, num_vertices)
        self.laplacian = FixedSparseMatrix(laplacian, shape=shape, nnz=nnz)
        if self.laplacian.shape[0] != self.laplacian.shape[1]:
            raise ValueError(f"expected a square Laplacian, got shape {self.laplacian.shape}")
        self.in_channels, self.out_channels, self.K = in_channels, out_channels, K
        self.weight = nn.Parameter(torch.empty(K, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    @classmethod
    def from_faces(cls, in_channels: int, out_channels: int, K: int, faces: Any,
                   num_vertices: int | None = None, **kwargs: Any) -> "ChebConv":
        """Build the layer with the scaled normalised Laplacian of a triangle mesh.

        Args:
            faces: (F, 3) int triangles.
            num_vertices: V (default ``faces.max() + 1``).
        """
        from facefactor.geometry.laplacian import chebyshev_laplacian

        lap, _ = chebyshev_laplacian(faces, num_vertices)
        return cls(in_channels, out_channels, K, lap, **kwargs)

    @property
    def num_vertices(self) -> int:
        return self.laplacian.shape[0]

    def reset_parameters(self) -> None:
        """Glorot-uniform weights over the K * C_in stacked terms, zero bias.

        The layer is one linear map of the K terms side by side, so its fan-in is K * C_in:
        the output then keeps the scale of the input (a per-term Glorot init, as PyG's, grows it
        by about sqrt(K) per layer, which made deep CoMA stacks start with huge outputs)."""
        bound = math.sqrt(6.0 / (self.K * self.in_channels + self.out_channels))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, K={self.K}, num_vertices={self.num_vertices}, "
                f"bias={self.bias is not None}")

    def forward(self, x: Tensor) -> Tensor:
        x, unbatched = batched_features(x, self.num_vertices, self.in_channels)
        b, v, c = x.shape
        flat = x.transpose(0, 1).reshape(v, b * c)  # (V, B*C_in): free when x is vertex-major
        terms = chebyshev_basis(self.laplacian, flat, self.K)
        stacked = torch.stack([t.view(v, b, c) for t in terms], dim=2)  # (V, B, K, C_in)
        out = stacked.reshape(v * b, self.K * c) @ self.weight.reshape(self.K * c, self.out_channels)
        if self.bias is not None:
            out = out + self.bias
        out = out.view(v, b, self.out_channels).transpose(0, 1)  # (B, V, C_out), vertex-major
        return out[0] if unbatched else out
