"""Interpolation between two faces along one factor of their codes (Jiang et al. 2019, Fig. 4).

Step ``s`` of ``S`` has ``t = s / (S - 1)`` and the codes of A with the chosen factor replaced by
``(1 - t) c_A + t c_B``; every other code stays A's. So step 0 is A's reconstruction and the last
step is the reconstruction of A's other codes with B's factor (B's own reconstruction when the
factor is "latent" of a one-code model, or "all"). Factors: "identity", "expression", "latent", a
part name, or "all" (every floating code tensor at once); see facefactor.apps.factors.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from facefactor.apps.factors import ALL, get_factor, require_factor, with_factor
from facefactor.apps.inputs import to_model
from facefactor.models.base import Codes, FaceModel

__all__ = ["interpolate", "interpolate_codes", "interpolation_weights"]


def interpolation_weights(steps: int) -> list[float]:
    """``t`` of each of ``steps`` >= 2 steps, from 0 to 1 inclusive."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 2:
        raise ValueError(f"steps: expected an integer >= 2 (the two endpoints included), got {steps!r}")
    return [s / (steps - 1) for s in range(steps)]


def _lerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    shape = (-1,) + (1,) * (a.dim() - 1)
    t = t.to(a.dtype).reshape(shape)
    return (1 - t) * a + t * b


def interpolate_codes(a: Codes, b: Codes, factor: str, t: Any) -> Codes:
    """Codes of A with ``factor`` interpolated towards B's, one row per weight in ``t``.

    Args:
        a, b: codes of one face each (batch size 1).
        factor: a factor held by both, or "all".
        t: (S,) interpolation weights (0 is A, 1 is B).

    Returns:
        Codes with S rows.

    Raises:
        ValueError: batch sizes other than 1, a factor the codes lack.
    """
    if a.batch_size != 1 or b.batch_size != 1:
        raise ValueError(f"interpolate_codes: expected the codes of one face each, got batches of "
                         f"{a.batch_size} and {b.batch_size}")
    t = torch.as_tensor(t).reshape(-1)
    s = t.shape[0]
    rep = a.map(lambda x: x.expand(s, *x.shape[1:]).clone())
    if factor == ALL:
        bt = b.tensors()
        return Codes.from_tensors({k: _lerp(v, bt[k].expand_as(v), t) if v.is_floating_point()
                                   else v for k, v in rep.tensors().items()})
    ca, cb = get_factor(rep, factor), get_factor(b, factor)
    return with_factor(rep, factor, _lerp(ca, cb.expand_as(ca), t))


@torch.no_grad()
def interpolate(model: FaceModel, a: Any, b: Any, factor: str, steps: int) -> Tensor:
    """Faces from A towards B along ``factor``, ``steps`` of them endpoints included.

    Args:
        model: any model that encodes and decodes.
        a, b: (V, 3) or (1, V, 3) float faces, mm.
        factor: "identity", "expression", "latent", a part name, or "all".
        steps: number of faces >= 2.

    Returns:
        (steps, V, 3) faces, in the model's dtype.

    Raises:
        CapabilityError: the model has no such factor (e.g. PCA asked for "expression").
        ValueError: steps < 2.
    """
    t = interpolation_weights(steps)
    ta, tb = to_model(model, a), to_model(model, b)
    ta, tb = (x[None] if x.dim() == 2 else x for x in (ta, tb))
    ca, cb = model.encode(ta), model.encode(tb)
    require_factor(model, ca, factor)
    return model.decode(interpolate_codes(ca, cb, factor, torch.tensor(t, dtype=torch.float64)))
