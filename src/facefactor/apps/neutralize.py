"""Neutralisation: a face's expression removed, its identity kept (``FaceModel.identity_mesh``).

Needs the "disentangle" capability (PCA cannot neutralise and raises a plain CapabilityError).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from facefactor.apps.inputs import to_model
from facefactor.models.base import FaceModel

__all__ = ["neutralize"]


@torch.no_grad()
def neutralize(model: FaceModel, verts: Any) -> Tensor:
    """The neutral faces ``identity_mesh(encode(verts))``.

    Args:
        model: a model with the "disentangle" capability.
        verts: (B, V, 3) float faces, mm.

    Returns:
        (B, V, 3) the faces' neutrals as the model sees them, in the model's dtype.

    Raises:
        CapabilityError: the model does not disentangle identity from expression.
    """
    model.require("disentangle")
    return model.identity_mesh(model.encode(to_model(model, verts)))
