"""Expression controls shared by the commands: intensity and action units.

Intensity
    ``scale_expression(model, codes, x)`` moves each face's expression code along the line from
    its own neutral: ``e' = n + x (e - n)``, with ``n = encode(identity_mesh(codes)).expression``
    the expression code the model gives the face's neutral. ``x = 0`` is the neutral, ``1`` the
    expression as it is, ``2`` twice as strong. For the linear model ``n = 0`` exactly, so this
    scales the expression code; for the bilinear model ``n`` is (close to) the neutral
    expression's weights, so the sum-to-one gauge of its expression weights is kept. A model with
    its own notion of intensity (an intensity-conditioned decoder) defines
    ``scale_expression(codes, intensity) -> Codes``, which is then used instead. Models without an
    expression code (PCA) raise a plain CapabilityError.

Action units
    ``--au AU12=1.0,AU6=0.5`` is parsed by :func:`parse_action_units` into ``{"AU12": 1.0,
    "AU6": 0.5}`` and handed to the model's ``condition_au(codes, aus: dict[str, float]) -> Codes``,
    which returns the codes with the expression set to those action-unit activations. Models
    without that method raise a plain CapabilityError.
"""

from __future__ import annotations

import math

import torch

from facefactor.models.base import CapabilityError, Codes, FaceModel

__all__ = ["parse_action_units", "condition_action_units", "scale_expression", "supports_intensity"]


def supports_intensity(model: FaceModel) -> bool:
    """Whether :func:`scale_expression` applies to ``model``."""
    return callable(getattr(model, "scale_expression", None)) or model.supports("disentangle")


@torch.no_grad()
def scale_expression(model: FaceModel, codes: Codes, intensity: float) -> Codes:
    """The codes with each expression's intensity scaled by ``intensity`` (see the module docstring).

    Raises:
        CapabilityError: the model has no expression code and no ``scale_expression``.
        ValueError: a non-finite intensity.
    """
    if not math.isfinite(float(intensity)):
        raise ValueError(f"intensity: expected a finite number, got {intensity!r}")
    own = getattr(model, "scale_expression", None)
    if callable(own):
        return own(codes, float(intensity))
    if not model.supports("disentangle") or codes.expression is None:
        raise CapabilityError(f"model {model.name!r} has no expression code, so its expression intensity "
                              "cannot be changed (it does not disentangle identity from expression)")
    neutral = model.encode(model.identity_mesh(codes)).expression
    e = codes.expression
    return codes.with_(expression=neutral + float(intensity) * (e - neutral))


def parse_action_units(text: str) -> dict[str, float]:
    """``"AU12=1.0,AU6=0.5"`` -> ``{"AU12": 1.0, "AU6": 0.5}``.

    Raises:
        ValueError: an item not of the form NAME=NUMBER, a repeated name, a non-finite value.
    """
    out: dict[str, float] = {}
    for item in (p.strip() for p in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"action units: expected NAME=VALUE items separated by commas "
                             f"(e.g. AU12=1.0,AU6=0.5), got {item!r}")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"action units: {name}: expected a number, got {value.strip()!r}") from None
        if not math.isfinite(v):
            raise ValueError(f"action units: {name}: expected a finite number, got {value.strip()!r}")
        if name in out:
            raise ValueError(f"action units: {name} is given twice")
        out[name] = v
    if not out:
        raise ValueError(f"action units: none given in {text!r}")
    return out


def condition_action_units(model: FaceModel, codes: Codes, aus: dict[str, float]) -> Codes:
    """``model.condition_au(codes, aus)``, or a plain CapabilityError when the model has none."""
    fn = getattr(model, "condition_au", None)
    if not callable(fn):
        raise CapabilityError(f"model {model.name!r} has no action-unit control (--au needs a model "
                              "conditioned on action units, with a condition_au method)")
    return fn(codes, dict(aus))
