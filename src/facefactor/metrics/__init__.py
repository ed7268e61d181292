"""Evaluation metrics, one topic per module, each with its formula and paper in its docstring.

* ``reconstruction``: E_avd, per-vertex errors, E_sed (Jiang et al. 2019, §4.2.1).
* ``decomposition``: E_id, E_exp (Jiang eq. 9), E_dis, AVD_neu (Gu 2024, eq. 3.10, 3.11).
* ``generation``: DIV, DIV-ID, DIV-EXP, SP (Taherkhani et al. 2023, §4.3).
* ``surface``: SCD and F-score between any topologies (Gu eq. 4.13).
* ``recognition``: rank-1 identification by cosine similarity of identity codes (Gu §3.2.7).
* ``regional``: per-region E_avd and SCD.
* ``curves``: cumulative error curves; compactness, generalisation, specificity.
* ``summary``: mean / median / std / n of per-mesh values.

Inputs are numpy arrays or torch tensors, computed in float64, in millimetres.
"""

from facefactor.metrics.clusters import silhouette_samples, silhouette_score
from facefactor.metrics.curves import (
    LinearModelFit,
    ModelCurves,
    PCABasis,
    cumulative_error_curve,
    fit_pca,
    model_curves,
    pca_curves,
)
from facefactor.metrics.decomposition import (
    GroupedError,
    centroid_distance,
    disentanglement_error,
    expression_error,
    identity_error,
    mesh_set_deviation,
    neutral_distance,
)
from facefactor.metrics.generation import (
    GenerationResult,
    SpecificityResult,
    diversity,
    generation_metrics,
    paired_diversity,
    specificity,
    training_diversity,
)
from facefactor.metrics.recognition import (
    RankOneResult,
    cosine_similarity,
    gallery_and_probes,
    rank1_identification,
)
from facefactor.metrics.reconstruction import (
    average_vertex_distance,
    edge_difference_deviation,
    per_vertex_error,
    relative_edge_differences,
    spatial_edge_difference,
)
from facefactor.metrics.regional import (
    DEFAULT_REGION_SAMPLES,
    check_regions,
    face_regions,
    regional_mean,
    regional_surface_metrics,
    regional_vertex_distance,
)
from facefactor.metrics.summary import summarize
from facefactor.metrics.surface import (
    DEFAULT_SURFACE_SAMPLES,
    DEFAULT_TAUS,
    SurfaceResult,
    point_set_metrics,
    surface_metrics,
    surface_points,
)

__all__ = [
    "silhouette_samples",
    "silhouette_score",
    # reconstruction
    "average_vertex_distance",
    "edge_difference_deviation",
    "per_vertex_error",
    "relative_edge_differences",
    "spatial_edge_difference",
    # decomposition
    "GroupedError",
    "centroid_distance",
    "disentanglement_error",
    "expression_error",
    "identity_error",
    "mesh_set_deviation",
    "neutral_distance",
    # generation
    "GenerationResult",
    "SpecificityResult",
    "diversity",
    "generation_metrics",
    "paired_diversity",
    "specificity",
    "training_diversity",
    # surface
    "DEFAULT_SURFACE_SAMPLES",
    "DEFAULT_TAUS",
    "SurfaceResult",
    "point_set_metrics",
    "surface_metrics",
    "surface_points",
    # recognition
    "RankOneResult",
    "cosine_similarity",
    "gallery_and_probes",
    "rank1_identification",
    # regional
    "DEFAULT_REGION_SAMPLES",
    "check_regions",
    "face_regions",
    "regional_mean",
    "regional_surface_metrics",
    "regional_vertex_distance",
    # curves
    "LinearModelFit",
    "ModelCurves",
    "PCABasis",
    "cumulative_error_curve",
    "fit_pca",
    "model_curves",
    "pca_curves",
    # summary
    "summarize",
]
