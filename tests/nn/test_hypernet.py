"""HyperNet / HyperSiren: parameter layout, SIREN initialisation at z = 0, batched == unbatched."""

from __future__ import annotations

import pytest
import torch

from facefactor.nn.hypernet import HyperNet, HyperSiren
from facefactor.nn.siren import siren_layer_sizes


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_split_layout_is_weight_then_bias_per_layer() -> None:
    sizes = [(4, 3), (2, 4)]
    net = HyperNet(5, [6], sizes)
    assert net.num_params == 4 * 3 + 4 + 2 * 4 + 2
    theta = torch.arange(2 * net.num_params, dtype=torch.float32).reshape(2, -1)
    w, b = net.split(theta)
    assert torch.equal(w[0][1], torch.arange(net.num_params, net.num_params + 12.0).reshape(4, 3))
    assert torch.equal(b[0][0], torch.arange(12.0, 16.0))
    assert torch.equal(w[1][0], torch.arange(16.0, 24.0).reshape(2, 4))
    assert torch.equal(b[1][0], torch.arange(24.0, 26.0))


def test_zero_code_gives_a_siren_initialised_network() -> None:
    torch.manual_seed(0)
    hs = HyperSiren(8, [8, 8], 3, 64, 4, 1)
    w, b = hs.hyper(torch.zeros(1, 8))
    # z = 0: the hidden ReLU layers give relu(bias), the last layer's weights are 100x smaller
    # than default, so the generated weights are within 2% of the SIREN-initialised template's bounds
    assert w[0].abs().max() <= (1 / 3) * 1.02 + 0.02
    bound = (6 / 64) ** 0.5 / 30
    assert w[1].abs().max() <= bound * 1.02 + 0.02
    # codes perturb the network, not replace it
    w2, _ = hs.hyper(torch.randn(1, 8))
    rel = (w2[1] - w[1]).norm() / w[1].norm()
    assert 0 < float(rel) < 0.5


def test_zero_code_gives_the_template_exactly_at_any_scale_down() -> None:
    from facefactor.nn.hypernet import _flatten_params
    from facefactor.nn.siren import Siren

    for down, lo, hi in ((100.0, 0.0, 0.05), (1.0, 0.05, 5.0)):
        torch.manual_seed(1)  # HyperSiren draws its template SIREN first, with these arguments
        init = _flatten_params(*Siren(3, 16, 3, 2, omega_0=30.0).params()).detach()
        torch.manual_seed(1)
        hs = HyperSiren(8, [8, 8], 3, 16, 3, 2, weight_scale_down=down)
        w, b = hs.hyper(torch.zeros(1, 8))
        assert torch.allclose(_flatten_params([x[0] for x in w], [x[0] for x in b]), init, atol=1e-6)
        # a code of entries ~0.1 moves the generated weights by ~1e-3 (100) or ~0.1 (1) of their size
        w2, _ = hs.hyper(0.1 * torch.randn(1, 8))
        rel = float((w2[1] - w[1]).norm() / w[1].norm())
        assert lo < rel < hi, (down, rel)


def test_batched_equals_unbatched() -> None:
    torch.manual_seed(3)
    hs = HyperSiren(6, [6, 6], 15, 12, 4, 15).double()
    z = torch.randn(4, 6, dtype=torch.float64)
    x = torch.randn(4, 9, 15, dtype=torch.float64)
    out = hs(x, z)
    assert out.shape == (4, 9, 15)
    for b in range(4):
        assert torch.allclose(out[b:b + 1], hs(x[b:b + 1], z[b:b + 1]))
    # and against a loop over layers with the generated weights
    w, bias = hs.hyper(z)
    h = x[1]
    for k in range(len(w)):
        h = h @ w[k][1].T + bias[k][1]
        if k < len(w) - 1:
            h = torch.sin(30 * h)
    assert torch.allclose(out[1], h)


def test_gradients_reach_the_codes() -> None:
    torch.manual_seed(0)
    hs = HyperSiren(4, [4], 3, 8, 2, 1).double()
    z = torch.randn(2, 4, dtype=torch.float64, requires_grad=True)
    x = torch.randn(2, 5, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda zz: hs(x, zz), (z,))


def test_bad_input() -> None:
    with pytest.raises(ValueError, match=r"expected codes of shape \(B, 4\)"):
        HyperNet(4, [4], siren_layer_sizes(3, 4, 1, 1)).flat(torch.randn(2, 5))
    with pytest.raises(ValueError, match="init_params: expected shape"):
        HyperNet(4, [4], [(2, 2)], init_params=torch.zeros(3))
