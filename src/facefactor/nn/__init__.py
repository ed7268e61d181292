"""Reusable neural network layers for meshes of a fixed topology."""

from facefactor.nn.cheb_conv import ChebConv, chebyshev_basis
from facefactor.nn.pointnet import PointNet
from facefactor.nn.pool import FixedSparseMatrix, as_coo_arrays, sparse_mm
from facefactor.nn.spiral_conv import SpiralConv

__all__ = ["ChebConv", "FixedSparseMatrix", "PointNet", "SpiralConv", "as_coo_arrays", "chebyshev_basis", "sparse_mm"]
