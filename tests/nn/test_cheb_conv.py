"""ChebConv and FixedSparseMatrix against dense references, exact answers, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from facefactor.geometry.laplacian import chebyshev_laplacian
from facefactor.nn import ChebConv, FixedSparseMatrix, chebyshev_basis


def _grid_faces(nx: int, ny: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    return np.concatenate([np.stack([a, a + ny, a + 1], 1), np.stack([a + 1, a + ny, a + ny + 1], 1)])


def _octahedron() -> np.ndarray:
    # vertices +x, -x, +y, -y, +z, -z: every vertex has degree 4
    return np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])


def _dense_cheb(lap: np.ndarray, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Slow reference: per sample, dense matrices, the recursion written out."""
    L = torch.from_numpy(lap).to(x.dtype)
    out = []
    for xb in x:
        terms = [xb]
        if weight.shape[0] > 1:
            terms.append(L @ xb)
        for _ in range(2, weight.shape[0]):
            terms.append(2 * L @ terms[-1] - terms[-2])
        y = sum(t @ w for t, w in zip(terms, weight))
        out.append(y + bias if bias is not None else y)
    return torch.stack(out)


@pytest.mark.parametrize("K", [1, 2, 3, 6])
def test_matches_dense_reference(K: int) -> None:
    faces = _grid_faces(6, 5)
    lap, _ = chebyshev_laplacian(faces, 30)
    torch.manual_seed(0)
    conv = ChebConv(4, 7, K, lap).double()
    x = torch.randn(3, 30, 4, dtype=torch.float64)
    expected = _dense_cheb(lap.toarray(), x, conv.weight, conv.bias)
    torch.testing.assert_close(conv(x), expected, rtol=1e-12, atol=1e-12)


def test_constant_signal_on_a_regular_mesh_is_exact() -> None:
    """Octahedron: 4-regular, so L 1 = 0, L~ 1 = -1 and T_k(L~) 1 = (-1)^k 1."""
    lap, lmax = chebyshev_laplacian(_octahedron(), 6)
    conv = ChebConv(2, 3, 5, lap, bias=False).double()
    c = torch.tensor([1.5, -2.0], dtype=torch.float64)
    x = c.expand(1, 6, 2)
    signs = torch.tensor([(-1.0) ** k for k in range(5)], dtype=torch.float64)
    expected = torch.einsum("k,c,kco->o", signs, c, conv.weight).expand(1, 6, 3)
    torch.testing.assert_close(conv(x), expected, rtol=1e-12, atol=1e-12)
    assert lmax == pytest.approx(1.5)  # I - A/4 of the octahedron: eigenvalues 0, 1, 3/2


def test_batched_equals_per_item_and_unbatched() -> None:
    faces = _grid_faces(5, 5)
    conv = ChebConv.from_faces(3, 5, 4, faces, 25)
    x = torch.randn(4, 25, 3)
    y = conv(x)
    for b in range(4):
        torch.testing.assert_close(y[b], conv(x[b]), rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(y[b:b + 1], conv(x[b:b + 1]), rtol=1e-6, atol=1e-6)
    assert conv(x[0]).shape == (25, 5)


def test_gradcheck_float64() -> None:
    faces = _grid_faces(4, 3)
    conv = ChebConv.from_faces(2, 3, 4, faces, 12).double()
    x = torch.randn(2, 12, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(conv, (x,), fast_mode=True)
    assert torch.autograd.gradgradcheck(conv, (x,), fast_mode=True)
    conv(x).square().sum().backward()
    assert conv.weight.grad is not None and conv.bias.grad is not None


def test_dtype_follows_input_and_empty_batch() -> None:
    conv = ChebConv.from_faces(3, 2, 3, _grid_faces(3, 3), 9)
    assert conv.laplacian.values.dtype == torch.float64  # the exact matrix is stored
    assert conv(torch.randn(2, 9, 3)).dtype == torch.float32
    assert conv.double()(torch.randn(2, 9, 3, dtype=torch.float64)).dtype == torch.float64
    assert conv(torch.randn(0, 9, 3, dtype=torch.float64)).shape == (0, 9, 2)


def test_state_dict_into_placeholders_is_identical() -> None:
    faces = _grid_faces(5, 4)
    lap, _ = chebyshev_laplacian(faces, 20)
    conv = ChebConv(3, 4, 6, lap)
    x = torch.randn(2, 20, 3)
    empty = ChebConv(3, 4, 6, None, num_vertices=20, nnz=lap.nnz)
    with pytest.raises(ValueError, match="placeholder"):
        empty(x)
    empty.load_state_dict(conv.state_dict())
    assert torch.equal(empty(x), conv(x))
    # a cached matrix is rebuilt when new values are loaded (same pattern, lambda_max = 1.8)
    other = ChebConv(3, 4, 6, chebyshev_laplacian(faces, 20, lambda_max=1.8)[0])
    other.load_state_dict({**other.state_dict(), "weight": conv.weight, "bias": conv.bias})
    before = other(x)
    assert not torch.allclose(before, conv(x))
    other.load_state_dict(conv.state_dict())
    assert torch.equal(other(x), conv(x))


def test_bad_input() -> None:
    conv = ChebConv.from_faces(3, 2, 3, _grid_faces(3, 3), 9)
    with pytest.raises(ValueError, match=r"expected features of shape \(B, 9, 3\), got \(2, 8, 3\)"):
        conv(torch.randn(2, 8, 3))
    with pytest.raises(ValueError, match="K >= 1"):
        ChebConv(3, 2, 0, sp.identity(9))
    with pytest.raises(ValueError, match="square Laplacian"):
        ChebConv(3, 2, 2, sp.random(4, 5, density=0.5, random_state=0))
    with pytest.raises(ValueError, match="shape and nnz"):
        ChebConv(3, 2, 2, None)


def test_fixed_sparse_matrix_rectangular_and_gradients() -> None:
    rng = np.random.default_rng(0)
    a = sp.random(7, 11, density=0.3, random_state=1, format="csr")
    op = FixedSparseMatrix(a).double()
    x = torch.from_numpy(rng.normal(size=(3, 11, 2)))
    dense = torch.from_numpy(a.toarray())
    torch.testing.assert_close(op(x), torch.einsum("mn,bnc->bmc", dense, x), rtol=1e-12, atol=1e-12)
    xg = x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(op, (xg,), fast_mode=True)
    g = torch.randn(3, 7, 2, dtype=torch.float64)
    (op(xg) * g).sum().backward()
    torch.testing.assert_close(xg.grad, torch.einsum("mn,bmc->bnc", dense, g))  # A^T g
    assert op.shape == (7, 11) and op.nnz == a.nnz


def test_fixed_sparse_matrix_refuses_corrupt_buffers() -> None:
    op = FixedSparseMatrix(sp.identity(4, format="csr"))
    op.indices[1, 0] = 9
    with pytest.raises(ValueError, match="out of range"):
        op(torch.randn(1, 4, 1))
    op = FixedSparseMatrix(sp.identity(4, format="csr"))
    op.indices.copy_(op.indices.flip(1))
    with pytest.raises(ValueError, match="not sorted"):
        op(torch.randn(1, 4, 1))
    with pytest.raises(TypeError, match="scipy.sparse matrix"):
        FixedSparseMatrix([[1, 0], [0, 1]])


def test_chebyshev_basis_terms() -> None:
    lap, _ = chebyshev_laplacian(_grid_faces(4, 4), 16)
    op = FixedSparseMatrix(lap)
    x = torch.randn(16, 3, dtype=torch.float64)
    terms = chebyshev_basis(op, x, 4)
    L = torch.from_numpy(lap.toarray())
    torch.testing.assert_close(terms[3], (4 * L @ L @ L - 3 * L) @ x)  # T_3(t) = 4t^3 - 3t
