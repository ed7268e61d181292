"""Reusable neural network layers: mesh convolutions and pooling, PointNet, SIREN, hyper-networks."""

from facefactor.nn.cheb_conv import ChebConv, chebyshev_basis
from facefactor.nn.hypernet import HyperNet, HyperSiren
from facefactor.nn.landmarks import BlendWeightsNet, LandmarkNet, blend, relative_coordinates
from facefactor.nn.mesh_conv import BACKBONES, MeshConvFactory
from facefactor.nn.mlp import MLP
from facefactor.nn.normalize import denormalize, normalize
from facefactor.nn.pointnet import PointNet
from facefactor.nn.pool import FixedSparseMatrix, as_coo_arrays, sparse_mm
from facefactor.nn.siren import SineLayer, Siren, siren_forward, siren_init_, siren_layer_sizes
from facefactor.nn.spiral_conv import SpiralConv

__all__ = ["BACKBONES", "BlendWeightsNet", "ChebConv", "FixedSparseMatrix", "HyperNet", "HyperSiren", "LandmarkNet",
           "MLP", "MeshConvFactory", "PointNet", "SineLayer", "Siren", "SpiralConv", "as_coo_arrays", "blend",
           "chebyshev_basis", "denormalize", "normalize", "relative_coordinates", "siren_forward", "siren_init_",
           "siren_layer_sizes", "sparse_mm"]
