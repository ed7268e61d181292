"""SpiralConv against a naive per-vertex loop, padding, batching, gradients, state round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.geometry import spiral_sequences
from facefactor.nn import SpiralConv

OCTAHEDRON = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def _naive(conv: SpiralConv, table: np.ndarray, x: torch.Tensor) -> torch.Tensor:
    """Per sample and vertex: concatenate the spiral's features (zeros for -1), one affine map."""
    w, b = conv.linear.weight, conv.linear.bias
    out = torch.zeros(x.shape[0], x.shape[1], w.shape[0], dtype=x.dtype)
    for s in range(x.shape[0]):
        for v in range(x.shape[1]):
            feats = [x[s, i] if i >= 0 else torch.zeros(x.shape[2], dtype=x.dtype) for i in table[v]]
            out[s, v] = w @ torch.cat(feats) + (b if b is not None else 0)
    return out


@pytest.mark.parametrize("length", [1, 4, 9])
def test_matches_naive_reference_with_padding(length: int) -> None:
    table = spiral_sequences(OCTAHEDRON, length)
    torch.manual_seed(0)
    conv = SpiralConv(3, 5, table).double()
    x = torch.randn(2, 6, 3, dtype=torch.float64)
    torch.testing.assert_close(conv(x), _naive(conv, table, x), rtol=1e-12, atol=1e-12)


def test_strided_input_and_its_gradient_match_the_naive_reference() -> None:
    # the layer reads pooled features, which FixedSparseMatrix returns as a transposed view
    table = spiral_sequences(OCTAHEDRON, 7)  # 7 > 1 + 4 neighbours + ...: padded rows included
    assert (table < 0).any()
    torch.manual_seed(1)
    conv = SpiralConv(3, 4, table).double()
    base = torch.randn(6, 2, 3, dtype=torch.float64, requires_grad=True)
    x = base.transpose(0, 1)  # (2, 6, 3), not contiguous
    assert not x.is_contiguous()
    out = conv(x)
    ref = _naive(conv, table, x.detach().clone().requires_grad_(True))
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    weights = torch.randn_like(out)
    (grad,) = torch.autograd.grad((out * weights).sum(), base)
    x_ref = x.detach().clone().requires_grad_(True)
    (grad_ref,) = torch.autograd.grad((_naive(conv, table, x_ref) * weights).sum(), x_ref)
    torch.testing.assert_close(grad.transpose(0, 1), grad_ref, rtol=1e-12, atol=1e-12)


def test_length_one_is_a_per_vertex_linear_map_and_unbatched_input_works() -> None:
    conv = SpiralConv(4, 2, spiral_sequences(OCTAHEDRON, 1), bias=False).double()
    x = torch.randn(3, 6, 4, dtype=torch.float64)
    torch.testing.assert_close(conv(x), x @ conv.linear.weight.T, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(conv(x[1]), conv(x)[1], rtol=0, atol=0)


def test_gradients_and_state_round_trip() -> None:
    table = spiral_sequences(OCTAHEDRON, 5)
    conv = SpiralConv(2, 3, table).double()
    x = torch.randn(2, 6, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(conv, (x,))
    clone = SpiralConv(2, 3, num_vertices=6, length=5).double()
    clone.load_state_dict(conv.state_dict())
    torch.testing.assert_close(clone(x), conv(x), rtol=0, atol=0)


def test_init_keeps_the_scale_of_the_input() -> None:
    # a 12 x 12 lattice, 9-entry spirals, 16 channels: Glorot over the S * C_in fan-in
    n = 12
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    torch.manual_seed(0)
    conv = SpiralConv.from_faces(16, 16, faces, 9)
    x = torch.randn(64, n * n, 16)
    ratio = conv(x).std().item() / x.std().item()
    expected = np.sqrt(2 * 9 * 16 / (9 * 16 + 16) / 3 * 3)  # Var(y) = fan_in * bound^2 / 3
    assert 0.8 * expected < ratio < 1.2 * expected


def test_bad_input_is_refused() -> None:
    table = spiral_sequences(OCTAHEDRON, 3)
    with pytest.raises(ValueError, match=r"indices: expected entries in \[-1, 6\)"):
        SpiralConv(2, 2, np.where(table == 1, 6, table))
    with pytest.raises(ValueError, match=r"expected features of shape \(B, 6, 2\)"):
        SpiralConv(2, 2, table)(torch.zeros(1, 5, 2))
    with pytest.raises(ValueError, match="give indices, or num_vertices and length"):
        SpiralConv(2, 2)
