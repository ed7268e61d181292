"""summarize: mean, median, std, n."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.metrics import summarize


def test_known_values():
    s = summarize([1.0, 2.0, 3.0, 10.0])
    assert s == {"mean": 4.0, "median": 2.5, "std": pytest.approx(np.std([1, 2, 3, 10])), "n": 4}
    assert all(type(v) in (float, int) for v in s.values())
    assert summarize(torch.tensor([[2.0]])) == {"mean": 2.0, "median": 2.0, "std": 0.0, "n": 1}


def test_bad_values():
    with pytest.raises(ValueError, match="at least one value"):
        summarize([])
    with pytest.raises(ValueError, match="NaN or inf"):
        summarize([1.0, float("nan")])
