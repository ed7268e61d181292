"""Random faces from a model's prior (``FaceModel.sample``), whole or one factor at a time.

- ``factor=None``: ``decode(sample(n))``, random identities with random expressions.
- ``factor="identity"``: only the identity varies: ``identity_mesh(sample(n))``, each sampled
  identity's neutral (the expression held at the neutral, not at the mean expression code).
- ``factor="expression"``: only the expression varies: ``expression_mesh(sample(n))``, each sampled
  expression on the mean face (the identity held at the mean, Jiang et al. 2019 §3.2).

``intensity`` scales the sampled expressions (facefactor.apps.controls.scale_expression; not with
``factor="identity"``, whose faces are neutral), ``aus`` conditions them on action units through
the model's ``condition_au`` (facefactor.apps.controls). The draws come from a
``torch.Generator`` seeded with ``seed``: the same seed gives the same faces.
"""

from __future__ import annotations

import torch
from torch import Tensor

from facefactor.apps.controls import condition_action_units, scale_expression
from facefactor.apps.inputs import model_device
from facefactor.models.base import CapabilityError, Codes, FaceModel

__all__ = ["SAMPLE_FACTORS", "generate_faces", "sample_codes", "sample_faces"]

#: The factors ``sample_faces`` can vary alone.
SAMPLE_FACTORS = ("identity", "expression")


@torch.no_grad()
def sample_codes(model: FaceModel, n: int, seed: int = 0, intensity: float | None = None,
                 aus: dict[str, float] | None = None) -> Codes:
    """``n`` codes from the model's prior, then conditioned on ``aus`` and scaled by ``intensity``.

    Raises:
        CapabilityError: the model cannot sample, has no expression code (intensity) or no
            action-unit control (aus).
        ValueError: n < 1.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"sample: expected a number of faces n >= 1, got {n!r}")
    model.require("sample")
    gen = torch.Generator(device=model_device(model)).manual_seed(int(seed))
    codes = model.sample(n, generator=gen)
    if aus:
        codes = condition_action_units(model, codes, aus)
    if intensity is not None:
        codes = scale_expression(model, codes, intensity)
    return codes


@torch.no_grad()
def sample_faces(model: FaceModel, n: int, factor: str | None = None, seed: int = 0,
                 intensity: float | None = None, aus: dict[str, float] | None = None) -> Tensor:
    """``n`` random faces (n, V, 3); see the module docstring for ``factor``.

    Raises:
        CapabilityError: the model cannot sample, or does not disentangle (a factor, intensity).
        ValueError: an unknown factor, intensity or aus with ``factor="identity"``.
    """
    if factor is not None and factor not in SAMPLE_FACTORS:
        raise ValueError(f"sample: factor must be one of {', '.join(SAMPLE_FACTORS)} (or none), got {factor!r}")
    if factor == "identity" and (intensity is not None or aus):
        raise ValueError("sample: --factor identity gives neutral faces; --intensity and --au apply to "
                         "expressions (use --factor expression or no --factor)")
    if factor is not None:
        model.require("disentangle")
    codes = sample_codes(model, n, seed, intensity, aus)
    if factor == "identity":
        return model.identity_mesh(codes)
    if factor == "expression":
        return model.expression_mesh(codes)
    return model.decode(codes)


def generate_faces(model: FaceModel, n: int, identity: str | int, expression: str | int | None = None,
                   intensity: float | None = None, aus: dict[str, float] | None = None,
                   seed: int = 0) -> Tensor:
    """``n`` faces (n, V, 3) of one identity class and one expression condition, from a model with
    a conditional generator (``model.generate``, e.g. sae-cgan).

    Args:
        identity: an identity class of the model's training data (name or index).
        expression: an expression class (name or index); or give ``aus`` (action-unit
            activations, for models conditioned on action units); or neither (the model's default).
        intensity: expression intensity (1 = as trained).
        seed: seeds the generator's noise.

    Raises:
        CapabilityError: the model has no conditional generator.
        ValueError: both ``expression`` and ``aus`` given.
    """
    generate = getattr(model, "generate", None)
    if not callable(generate):
        raise CapabilityError(f"model {model.name!r} has no conditional generator: --identity / "
                              "--expression need one (e.g. sae-cgan)")
    if expression is not None and aus:
        raise ValueError("sample: give --expression or --au, not both")
    g = torch.Generator(device=model_device(model)).manual_seed(int(seed))
    with torch.no_grad():
        return generate(identity, aus if aus else expression, 1.0 if intensity is None else intensity, n, g)
