"""Geometry on arrays: topology, Laplacians, deformation gradients, DR features, transfer.

Functions take numpy arrays (torch where stated), batched over B meshes sharing one topology
``faces (F, 3)``. Geometry is float64: float32 input is accepted and float64 returned.
"""

from ._checks import check_faces
from .topology import (
    boundary_edges,
    boundary_loops,
    boundary_vertices,
    edges,
    isolated_vertices,
    vertex_degrees,
    vertex_faces,
    vertex_neighbors,
)
from .laplacian import (
    adjacency_matrix,
    chebyshev_laplacian,
    cotangent_laplacian,
    cotangent_weights,
    cotangents,
    mass_matrix,
    normalized_laplacian,
    to_torch_sparse,
    uniform_laplacian,
)
from .deformation import (
    WEIGHT_KINDS,
    DeformationGradients,
    deformation_gradients,
    polar_decomposition,
    polar_decomposition_torch,
    rotation_exp,
    rotation_exp_torch,
    rotation_log,
    rotation_log_torch,
    vertex_normals,
)
from .dr import (
    FEATURE_NAMES,
    IDENTITY_FEATURE,
    DRSolver,
    PoissonSolver,
    dr_features,
    dr_features_torch,
    dr_to_vertices,
    dr_to_vertices_torch,
)
from .transfer import DeformationTransfer, deformation_transfer

__all__ = [
    # topology
    "boundary_edges",
    "boundary_loops",
    "boundary_vertices",
    "check_faces",
    "edges",
    "isolated_vertices",
    "vertex_degrees",
    "vertex_faces",
    "vertex_neighbors",
    # laplacians
    "adjacency_matrix",
    "chebyshev_laplacian",
    "cotangent_laplacian",
    "cotangent_weights",
    "cotangents",
    "mass_matrix",
    "normalized_laplacian",
    "to_torch_sparse",
    "uniform_laplacian",
    # deformation gradients, polar decomposition, rotations
    "WEIGHT_KINDS",
    "DeformationGradients",
    "deformation_gradients",
    "polar_decomposition",
    "polar_decomposition_torch",
    "rotation_exp",
    "rotation_exp_torch",
    "rotation_log",
    "rotation_log_torch",
    "vertex_normals",
    # deformation representation
    "FEATURE_NAMES",
    "IDENTITY_FEATURE",
    "DRSolver",
    "PoissonSolver",
    "dr_features",
    "dr_features_torch",
    "dr_to_vertices",
    "dr_to_vertices_torch",
    # deformation transfer
    "DeformationTransfer",
    "deformation_transfer",
]

# --- alignment, sampling, decimation, editing (another module's names): append below ---
from .alignment import (
    ICPResult,
    ProcrustesResult,
    affine_fit,
    apply_transform,
    icp,
    procrustes_align,
    rigid_fit,
    similarity_fit,
)
from .sampling import (
    ChamferResult,
    FScoreResult,
    MeshProjection,
    MeshProjector,
    barycentric_interpolate,
    chamfer_distance,
    closest_points_on_mesh,
    closest_points_on_triangles,
    face_areas,
    fscore,
    sample_points,
    sample_surface,
)
from .decimation import MeshHierarchy, MeshLevel, decimate, mesh_hierarchy, sampling_matrices
from .editing import LaplacianEditor, laplacian_edit

__all__ += [
    # alignment
    "ICPResult",
    "ProcrustesResult",
    "affine_fit",
    "apply_transform",
    "icp",
    "procrustes_align",
    "rigid_fit",
    "similarity_fit",
    # sampling
    "ChamferResult",
    "FScoreResult",
    "MeshProjection",
    "MeshProjector",
    "barycentric_interpolate",
    "chamfer_distance",
    "closest_points_on_mesh",
    "closest_points_on_triangles",
    "face_areas",
    "fscore",
    "sample_points",
    "sample_surface",
    # decimation
    "MeshHierarchy",
    "MeshLevel",
    "decimate",
    "mesh_hierarchy",
    "sampling_matrices",
    # editing
    "LaplacianEditor",
    "laplacian_edit",
]
