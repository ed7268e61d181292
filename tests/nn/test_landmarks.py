"""Landmark generation, relative coordinates and blending against naive loops."""

from __future__ import annotations

import pytest
import torch

from facefactor.nn.landmarks import BlendWeightsNet, LandmarkNet, blend, relative_coordinates


def test_landmark_net_starts_at_its_base() -> None:
    base = torch.randn(5, 3)
    net = LandmarkNet(7, [16, 16], base)
    out = net(torch.randn(3, 7))
    assert out.shape == (3, 5, 3)
    assert torch.allclose(out, base.expand(3, 5, 3))


def test_relative_coordinates_and_blend_match_loops() -> None:
    torch.manual_seed(0)
    p, lm = torch.randn(2, 4, 3), torch.randn(2, 5, 3)
    rel = relative_coordinates(p, lm)
    assert rel.shape == (2, 4, 15)
    for b in range(2):
        for i in range(4):
            for k in range(5):
                assert torch.allclose(rel[b, i, 3 * k:3 * k + 3], p[b, i] - lm[b, k])
    local, w = torch.randn(2, 4, 5, 3), torch.softmax(torch.randn(2, 4, 5), -1)
    out = blend(local, w)
    ref = sum(w[..., k:k + 1] * local[:, :, k] for k in range(5))
    assert torch.allclose(out, ref, atol=1e-6)


def test_blend_weights_are_a_partition_of_unity() -> None:
    w = BlendWeightsNet(3, [8, 8], 5)(torch.randn(2, 10, 3))
    assert w.shape == (2, 10, 5) and bool((w >= 0).all())
    assert torch.allclose(w.sum(-1), torch.ones(2, 10))


def test_bad_input() -> None:
    with pytest.raises(ValueError, match=r"landmark base: expected shape \(K, 3\)"):
        LandmarkNet(3, [4], torch.zeros(5))
    with pytest.raises(ValueError, match="expected points"):
        relative_coordinates(torch.zeros(2, 3), torch.zeros(2, 5, 3))
