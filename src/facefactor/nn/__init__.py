"""Reusable neural network layers for meshes of a fixed topology."""

from facefactor.nn.cheb_conv import ChebConv, chebyshev_basis
from facefactor.nn.mlp import MLP
from facefactor.nn.pointnet import PointNet
from facefactor.nn.pool import FixedSparseMatrix, as_coo_arrays, sparse_mm

__all__ = ["ChebConv", "FixedSparseMatrix", "MLP", "PointNet", "as_coo_arrays", "chebyshev_basis", "sparse_mm"]
