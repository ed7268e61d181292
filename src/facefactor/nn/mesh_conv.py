"""The choice of graph convolution on a fixed mesh: ChebConv or SpiralConv, by name.

Methods whose networks are stacks of mesh convolutions (CoMA, the DR-VAE branches) take a
``backbone`` config switch; :class:`MeshConvFactory` turns it, with the operator that backbone
needs (the scaled Laplacian, or the spiral table), into layers ``factory(c_in, c_out)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn

from facefactor.nn.cheb_conv import ChebConv
from facefactor.nn.spiral_conv import SpiralConv

__all__ = ["BACKBONES", "MeshConvFactory"]

BACKBONES = ("cheb", "spiral")


@dataclass
class MeshConvFactory:
    """Makes the mesh convolutions of one topology.

    Attributes:
        backbone: ``"cheb"`` (:class:`ChebConv`, Defferrard et al. 2016) or ``"spiral"``
            (:class:`SpiralConv`, Gong et al. 2019).
        num_vertices: V.
        K: Chebyshev terms (cheb).
        laplacian: the scaled Laplacian (cheb), or None for placeholders of ``nnz`` entries.
        nnz: entries of the Laplacian when ``laplacian`` is None (cheb).
        spirals: (V, S) spiral table (spiral), or None for placeholders of ``length`` entries.
        length: S, entries per spiral (spiral).
    """

    backbone: str
    num_vertices: int
    K: int = 3
    laplacian: Any = None
    nnz: int | None = None
    spirals: Any = None
    length: int = 9

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone: expected one of {list(BACKBONES)}, got {self.backbone!r}")

    def __call__(self, in_channels: int, out_channels: int) -> nn.Module:
        if self.backbone == "spiral":
            return SpiralConv(in_channels, out_channels, self.spirals, num_vertices=self.num_vertices,
                              length=self.length)
        return ChebConv(in_channels, out_channels, self.K, self.laplacian, num_vertices=self.num_vertices,
                        nnz=self.nnz)
