"""Named factors of a model's codes: read one, replace one, say plainly when a model has none.

A factor is one of

- ``"identity"``, ``"expression"``: ``Codes.identity`` / ``Codes.expression`` (models with the
  "disentangle" capability);
- ``"latent"``: ``Codes.latent`` (models with one entangled code: PCA, autoencoders);
- a part name (``"nose"``, ``"mouth"``, ...): ``Codes.parts[name]`` (models with "parts");
- ``"all"`` (interpolation only): every floating code tensor at once.
"""

from __future__ import annotations

from torch import Tensor

from facefactor.models.base import CapabilityError, Codes, FaceModel

__all__ = ["ALL", "CODE_FACTORS", "factor_names", "get_factor", "with_factor", "require_factor"]

#: The factors that are fields of ``Codes``; part names come from ``Codes.parts``.
CODE_FACTORS = ("identity", "expression", "latent")
#: Every floating code tensor at once.
ALL = "all"


def factor_names(codes: Codes) -> list[str]:
    """The factors ``codes`` holds, in the order identity, expression, latent, then parts."""
    return [n for n in CODE_FACTORS if getattr(codes, n) is not None] + list(codes.parts)


def require_factor(model: FaceModel, codes: Codes, factor: str) -> None:
    """Raise a plain CapabilityError unless ``codes`` (of ``model``) hold ``factor``."""
    if factor == ALL:
        return
    have = factor_names(codes)
    if factor in have:
        return
    why = ""
    if factor in ("identity", "expression") and not model.supports("disentangle"):
        why = " (it does not disentangle identity from expression)"
    elif factor not in CODE_FACTORS and not model.supports("parts"):
        why = " (it has no part codes)"
    raise CapabilityError(f"model {model.name!r} has no {factor!r} code{why}; its codes: "
                          f"{', '.join(have) or 'none'}")


def get_factor(codes: Codes, factor: str) -> Tensor:
    """The code tensor (B, L) of ``factor``.

    Raises:
        ValueError: ``codes`` do not hold it ("all" is not a single tensor).
    """
    if factor in CODE_FACTORS:
        value = getattr(codes, factor)
    else:
        value = codes.parts.get(factor)
    if value is None:
        raise ValueError(f"codes hold no {factor!r} code; they hold: {', '.join(factor_names(codes)) or 'none'}")
    return value


def with_factor(codes: Codes, factor: str, value: Tensor) -> Codes:
    """A copy of ``codes`` with ``factor`` replaced by ``value`` (B, L); the others are shared."""
    get_factor(codes, factor)
    if factor in CODE_FACTORS:
        return codes.with_(**{factor: value})
    return codes.with_(parts={**codes.parts, factor: value})
