"""The input check the mesh convolutions share."""

from __future__ import annotations

from torch import Tensor

__all__ = ["batched_features"]


def batched_features(x: Tensor, num_vertices: int, channels: int) -> tuple[Tensor, bool]:
    """``x`` as (B, V, C) features, and whether it came unbatched as (V, C).

    Raises:
        ValueError: for any other shape.
    """
    unbatched = x.ndim == 2
    if unbatched:
        x = x.unsqueeze(0)
    if x.ndim != 3 or x.shape[1] != num_vertices or x.shape[2] != channels:
        shape = tuple(x.shape[1:]) if unbatched else tuple(x.shape)
        raise ValueError(f"expected features of shape (B, {num_vertices}, {channels}), got {shape}")
    return x, unbatched
