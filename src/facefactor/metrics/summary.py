"""Summaries of per-mesh (or per-group) metric values: mean, median, standard deviation, count."""

from __future__ import annotations

from typing import Any

import numpy as np

from facefactor.metrics._common import check_finite, to_numpy

__all__ = ["summarize"]


def summarize(values: Any) -> dict[str, float | int]:
    """Mean, median and standard deviation of metric values, as the papers report them.

    Args:
        values: any array-like of numbers (flattened), e.g. (B,) per-mesh E_avd.

    Returns:
        ``{"mean": float, "median": float, "std": float, "n": int}``; ``std`` is the population
        standard deviation (ddof=0), 0 for a single value. Plain Python types (JSON-ready).

    Raises:
        ValueError: no values, or a NaN / inf among them.
    """
    arr = to_numpy(values, "values").ravel()
    if arr.size == 0:
        raise ValueError("summarize: expected at least one value, got none")
    check_finite(arr, "values")
    return {"mean": float(arr.mean()), "median": float(np.median(arr)), "std": float(arr.std()),
            "n": int(arr.size)}
