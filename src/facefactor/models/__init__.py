"""Models: the shared interface, the registry, the baselines and the seed methods.

Importing this package registers every built-in model.
"""

from facefactor.models.base import (
    MODEL_FORMAT_VERSION,
    CapabilityError,
    Codes,
    FaceModel,
    available_models,
    get_model_class,
    load_model,
    register_model,
)
from facefactor.models.refine import REFINE_METHODS, RefineResult, refine_codes
from facefactor.models import bilinear, coma, dr_vae, linear, parts_sdf, pca, sae_cgan, vae_gan  # noqa: F401 (registers)

__all__ = [
    "MODEL_FORMAT_VERSION",
    "CapabilityError",
    "Codes",
    "FaceModel",
    "available_models",
    "get_model_class",
    "load_model",
    "register_model",
    "REFINE_METHODS",
    "RefineResult",
    "refine_codes",
]
