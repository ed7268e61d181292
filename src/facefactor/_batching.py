"""Batches over a sequence of samples (an index array, a memmap, a tensor): the one loop behind
every chunked read, encode or decode of the package."""

from __future__ import annotations

from typing import Any, Iterator

__all__ = ["batch_slices", "batches"]


def batch_slices(n: int, size: int) -> Iterator[slice]:
    """``slice(s, min(s + size, n))`` for s = 0, size, 2 size, ... < n (nothing for n = 0)."""
    if size < 1:
        raise ValueError(f"batch size must be >= 1, got {size}")
    for start in range(0, int(n), int(size)):
        yield slice(start, min(start + int(size), int(n)))


def batches(items: Any, size: int) -> Iterator[Any]:
    """``items[s:s + size]`` over consecutive slices of anything with ``len`` and slicing."""
    for sl in batch_slices(len(items), size):
        yield items[sl]
