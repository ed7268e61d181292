"""Reusable neural network layers: mesh convolutions and pooling, PointNet, SIREN, hyper-networks."""

from facefactor.nn.cheb_conv import ChebConv, chebyshev_basis
from facefactor.nn.hypernet import HyperNet, HyperSiren
from facefactor.nn.landmarks import BlendWeightsNet, LandmarkNet, blend, relative_coordinates
from facefactor.nn.pointnet import PointNet
from facefactor.nn.pool import FixedSparseMatrix, as_coo_arrays, sparse_mm
from facefactor.nn.siren import SineLayer, Siren, siren_forward, siren_init_, siren_layer_sizes

__all__ = ["BlendWeightsNet", "ChebConv", "FixedSparseMatrix", "HyperNet", "HyperSiren", "LandmarkNet",
           "PointNet", "SineLayer", "Siren", "as_coo_arrays", "blend", "chebyshev_basis", "relative_coordinates",
           "siren_forward", "siren_init_", "siren_layer_sizes", "sparse_mm"]
