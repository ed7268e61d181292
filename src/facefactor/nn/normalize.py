"""Affine normalisation of coordinates or features and its inverse, the one pair every model that
trains on normalised inputs uses (``center`` and ``scale`` are its buffers, broadcast to ``x``)."""

from __future__ import annotations

from torch import Tensor

__all__ = ["denormalize", "normalize"]


def normalize(x: Tensor, center: Tensor, scale: Tensor) -> Tensor:
    """``(x - center) / scale`` in the dtype of ``x``.

    Shapes:
        - x: (..., C) (e.g. (B, V, 3) vertices or (B, V, C) features)
        - center, scale: broadcastable to ``x`` ((V, C), (C,) or ())
    """
    return (x - center.to(x.dtype)) / scale.to(x.dtype)


def denormalize(x: Tensor, center: Tensor, scale: Tensor) -> Tensor:
    """``x * scale + center``: the inverse of :func:`normalize`."""
    return x * scale.to(x.dtype) + center.to(x.dtype)
