"""SIREN: Sitzmann et al.'s initialisation bounds and statistics, a naive reference, batched weights."""

from __future__ import annotations

import math

import pytest
import torch

from facefactor.nn.siren import Siren, siren_forward, siren_layer_sizes


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_init_bounds_and_uniform_variance() -> None:
    torch.manual_seed(0)
    net = Siren(3, 256, 4, 1)
    first = net.layers[0].linear.weight.detach()
    assert first.abs().max() <= 1 / 3
    # U(-a, a) has variance a^2 / 3
    assert float(first.var()) == pytest.approx((1 / 3) ** 2 / 3, rel=0.1)
    bound = math.sqrt(6 / 256) / 30
    for layer in net.layers[1:]:
        w = layer.linear.weight.detach()
        assert w.abs().max() <= bound
        assert float(w.var()) == pytest.approx(bound ** 2 / 3, rel=0.05)
    assert net.last.weight.abs().max() <= bound


def test_activations_keep_arcsine_distribution_through_depth() -> None:
    # Sitzmann et al. §3.2: with this init every sine layer's output is arcsine distributed on
    # [-1, 1] (variance 1/2), whatever the depth.
    torch.manual_seed(0)
    net = Siren(3, 256, 5, 1)
    h = torch.rand(5000, 3) * 2 - 1
    with torch.no_grad():
        for layer in net.layers:
            h = layer(h)
            assert float(h.var()) == pytest.approx(0.5, abs=0.06)


def test_forward_matches_naive_formula() -> None:
    torch.manual_seed(1)
    net = Siren(3, 8, 2, 2).double()
    x = torch.randn(5, 3, dtype=torch.float64)
    h = x
    for layer in net.layers:
        h = torch.sin(30.0 * (h @ layer.linear.weight.T + layer.linear.bias))
    ref = h @ net.last.weight.T + net.last.bias
    assert torch.allclose(net(x), ref)


def test_siren_forward_batched_equals_each_network() -> None:
    torch.manual_seed(2)
    nets = [Siren(15, 16, 3, 15).double() for _ in range(3)]
    x = torch.randn(3, 7, 15, dtype=torch.float64)
    params = [n.params() for n in nets]
    weights = [torch.stack([p[0][k] for p in params]) for k in range(4)]
    biases = [torch.stack([p[1][k] for p in params]) for k in range(4)]
    out = siren_forward(x, weights, biases)
    for b, net in enumerate(nets):
        assert torch.allclose(out[b], net(x[b]))


def test_last_scale_and_sizes() -> None:
    torch.manual_seed(0)
    net = Siren(3, 16, 4, 1, last_scale=0.01)
    assert net.last.weight.abs().max() <= 0.01 * math.sqrt(6 / 16) / 30
    assert siren_layer_sizes(15, 48, 4, 15) == [(48, 15), (48, 48), (48, 48), (48, 48), (15, 48)]
    assert net.sizes == siren_layer_sizes(3, 16, 4, 1)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="at least one sine layer"):
        siren_layer_sizes(3, 8, 0, 1)
    net = Siren(3, 8, 2, 1)
    w, b = net.params()
    with pytest.raises(ValueError, match=r"expected points of shape \(B, P, 3\)"):
        siren_forward(torch.randn(4, 3), [t[None] for t in w], [t[None] for t in b])
