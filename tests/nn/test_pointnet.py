"""PointNet: exact permutation invariance, a naive per-point reference, batching, gradients, errors."""

from __future__ import annotations

import pytest
import torch

from facefactor.nn.pointnet import PointNet


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _naive(net: PointNet, x: torch.Tensor) -> torch.Tensor:
    """Each point through the per-point MLP on its own, a running channel-wise max, then the head."""
    out = []
    for cloud in x:
        pooled = None
        for p in cloud:
            h = net.point_mlp(p[None])[0]
            pooled = h if pooled is None else torch.maximum(pooled, h)
        y = net.head_mlp(pooled[None])
        out.append(net.out(y)[0] if net.out is not None else y[0])
    return torch.stack(out)


@pytest.mark.parametrize("norm", ["none", "layer", "batch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_permutation_invariance(norm: str, dtype: torch.dtype) -> None:
    # Max pooling is exactly invariant, but the per-point layers run as one matrix product, and
    # a BLAS kernel may sum a row in another order where it sits in another tile (seen on AMD
    # EPYC in float64): invariance holds to rounding, not bitwise.
    torch.manual_seed(0)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    net = PointNet(3, [16, 32, 64], [32], out_channels=8, norm=norm).to(dtype).eval()
    for points in (1, 5, 257, 1000):
        x = torch.randn(3, points, 3, dtype=dtype)
        y = net(x)
        for _ in range(3):
            perm = torch.randperm(points)
            torch.testing.assert_close(net(x[:, perm]), y, rtol=tol, atol=tol)


def test_matches_naive_per_point_reference() -> None:
    torch.manual_seed(1)
    net = PointNet(6, [8, 16], [12, 10], out_channels=4, norm="layer").double().eval()
    x = torch.randn(2, 13, 6, dtype=torch.float64)
    torch.testing.assert_close(net(x), _naive(net, x), rtol=1e-12, atol=1e-12)
    plain = PointNet(3, [8], [], out_channels=None).double()
    x3 = torch.randn(2, 7, 3, dtype=torch.float64)
    torch.testing.assert_close(plain(x3), _naive(plain, x3), rtol=1e-12, atol=1e-12)
    assert plain(x3).shape == (2, 8)


def test_batched_equals_per_item_and_any_point_count() -> None:
    torch.manual_seed(2)
    net = PointNet(3, [16, 32], [16], out_channels=5).eval()
    x = torch.randn(4, 50, 3)
    batched = net(x)
    for b in range(4):
        torch.testing.assert_close(net(x[b]), batched[b], rtol=1e-6, atol=1e-6)
        assert net(x[b]).shape == (5,)
    assert net(torch.randn(2, 3, 3)).shape == (2, 5)
    assert net.global_feature(x).shape == (4, 32)
    assert net.point_features(x).shape == (4, 50, 32)
    # duplicating every point changes nothing: max pooling sees the same set
    assert torch.equal(net(torch.cat([x, x], dim=1)), batched)


def test_gradcheck_float64() -> None:
    torch.manual_seed(3)
    net = PointNet(3, [4, 5], [3], out_channels=2, activation="elu").double()
    x = torch.randn(2, 6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(net, (x,), eps=1e-6, atol=1e-5)


def test_errors() -> None:
    net = PointNet(3, [4], [], out_channels=2)
    with pytest.raises(ValueError, match=r"shape \(B, P, 3\)"):
        net(torch.zeros(2, 5, 4))
    with pytest.raises(ValueError, match="at least one point"):
        net(torch.zeros(2, 0, 3))
    with pytest.raises(TypeError, match="floating-point"):
        net(torch.zeros(2, 5, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        net([[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="norm must be one of"):
        PointNet(3, [4], norm="group")
    with pytest.raises(ValueError, match="activation must be one of"):
        PointNet(3, [4], activation="tanhh")
    with pytest.raises(ValueError, match="positive channel widths"):
        PointNet(3, [4, 0])
    with pytest.raises(ValueError, match="at least one layer"):
        PointNet(3, [])
