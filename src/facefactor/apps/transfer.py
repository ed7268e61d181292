"""Expression transfer: the identity of one face with the expression of another.

``transfer_expression(model, A, B)`` encodes both faces and decodes ``Codes(identity of A,
expression of B)``: every other code (parts, latent) comes from A; ``Codes.extra`` entries come
from A, except those the model names in a class attribute ``expression_extras`` (a tuple of
``Codes.extra`` keys that belong to the expression, e.g. an intensity), which come from B.
Needs the "disentangle" capability: PCA, whose one code mixes identity and expression, cannot
transfer an expression and raises a plain CapabilityError.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from facefactor.apps.controls import scale_expression
from facefactor.apps.inputs import to_model
from facefactor.models.base import Codes, FaceModel

__all__ = ["transfer_codes", "transfer_expression"]


def transfer_codes(model: FaceModel, identity_codes: Codes, expression_codes: Codes) -> Codes:
    """``identity_codes`` with the expression (and expression extras) of ``expression_codes``.

    Both hold B faces, or ``expression_codes`` holds one face, applied to all B.

    Raises:
        CapabilityError: the model does not disentangle identity from expression.
        ValueError: batch sizes that do not match.
    """
    model.require("disentangle")
    b, be = identity_codes.batch_size, expression_codes.batch_size
    if be not in (b, 1):
        raise ValueError(f"transfer: {b} identity faces but {be} expression faces (give as many, or one)")
    expr = expression_codes if be == b else expression_codes.map(lambda t: t.expand(b, *t.shape[1:]))
    keys = tuple(getattr(model, "expression_extras", ()))
    extra = {**identity_codes.extra, **{k: v for k, v in expr.extra.items() if k in keys}}
    return identity_codes.with_(expression=expr.expression, extra=extra)


@torch.no_grad()
def transfer_expression(model: FaceModel, identity_verts: Any, expression_verts: Any,
                        intensity: float | None = None) -> Tensor:
    """Faces with the identity of ``identity_verts`` and the expression of ``expression_verts``.

    Args:
        model: a model with the "disentangle" capability.
        identity_verts: (B, V, 3) float, mm: the faces giving the identity (A).
        expression_verts: (B, V, 3) or (1, V, 3) float, mm: the faces giving the expression (B).
        intensity: if given, the transferred expression's intensity is scaled by it
            (facefactor.apps.controls.scale_expression).

    Returns:
        (B, V, 3) decoded faces, in the model's dtype.

    Raises:
        CapabilityError: the model does not disentangle identity from expression.
    """
    model.require("disentangle")
    codes = transfer_codes(model, model.encode(to_model(model, identity_verts)),
                           model.encode(to_model(model, expression_verts)))
    if intensity is not None:
        codes = scale_expression(model, codes, intensity)
    return model.decode(codes)
