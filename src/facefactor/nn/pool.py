"""Fixed sparse matrices applied to batched vertex features: mesh down- and up-sampling.

CoMA (Ranjan et al. 2018) pools a mesh by a fixed sparse matrix ``D`` (Vc, Vf) that keeps a
subset of the vertices, and unpools by ``U`` (Vf, Vc) that places each removed vertex by the
barycentric coordinates of its projection onto the coarse mesh. Both are "multiply the features of
every sample by one fixed sparse matrix", which is what :class:`FixedSparseMatrix` does; the
Chebyshev convolution (:mod:`facefactor.nn.cheb_conv`) uses it for its Laplacian too.

Storage: torch sparse tensors cannot go into safetensors, so the matrix lives in two ordinary
buffers, ``indices`` (2, nnz) int64 (rows, cols; sorted row-major) and ``values`` (nnz,) float;
the torch sparse CSR tensor (and its transpose, for the backward pass) is built lazily from them
and cached per device and dtype. Loading a state dict into the buffers invalidates the cache.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["FixedSparseMatrix", "sparse_mm", "as_coo_arrays"]


def as_coo_arrays(matrix: Any) -> tuple[tuple[int, int], np.ndarray, np.ndarray]:
    """Shape, (2, nnz) int64 indices sorted row-major (duplicates summed) and (nnz,) values.

    Args:
        matrix: a scipy.sparse matrix, a torch tensor (sparse or dense, 2-D) or a 2-D numpy array.

    Returns:
        ``(shape, indices, values)`` with values as float64 numpy.

    Raises:
        TypeError: for anything else.
        ValueError: for a matrix that is not 2-D or has non-finite values.
    """
    import scipy.sparse as sp

    if isinstance(matrix, Tensor):
        if matrix.layout != torch.strided:
            matrix = matrix.to_dense()
        matrix = matrix.detach().cpu().double().numpy()
    if isinstance(matrix, np.ndarray):
        if matrix.ndim != 2:
            raise ValueError(f"expected a 2-D matrix, got shape {matrix.shape}")
        matrix = sp.coo_matrix(matrix)
    if not sp.issparse(matrix):
        raise TypeError(f"expected a scipy.sparse matrix, a torch tensor or a numpy array, "
                        f"got {type(matrix).__name__}")
    csr = sp.csr_matrix(matrix, dtype=np.float64)
    csr.sum_duplicates()
    csr.sort_indices()
    csr.eliminate_zeros()
    if not np.isfinite(csr.data).all():
        raise ValueError("sparse matrix has non-finite values")
    coo = csr.tocoo()
    indices = np.vstack([coo.row, coo.col]).astype(np.int64)
    return (int(csr.shape[0]), int(csr.shape[1])), indices, coo.data.astype(np.float64)


class _SparseMM(torch.autograd.Function):
    """``a @ x`` for a constant sparse ``a`` whose transpose ``a_t`` is precomputed."""

    @staticmethod
    def forward(ctx, a: Tensor, a_t: Tensor, x: Tensor) -> Tensor:  # noqa: D401 - autograd API
        ctx.a, ctx.a_t = a, a_t
        return a @ x

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: D401 - autograd API
        # Written with the Function itself, so the backward is differentiable too.
        return None, None, _SparseMM.apply(ctx.a_t, ctx.a, grad.contiguous())


def sparse_mm(a: Tensor, a_t: Tensor, x: Tensor) -> Tensor:
    """Differentiable product of a constant sparse matrix and a dense one.

    Args:
        a: (M, N) torch sparse (CSR or COO), no gradient.
        a_t: (N, M) its transpose, same layout (used by the backward pass).
        x: (N, K) dense float, same dtype and device.

    Returns:
        (M, K) dense.
    """
    return _SparseMM.apply(a, a_t, x.contiguous())


class FixedSparseMatrix(nn.Module):
    """A fixed (not trained) sparse matrix ``A`` (M, N) applied to every sample of a batch.

    Used for mesh pooling (``A`` = CoMA's down-sampling (Vc, Vf) or up-sampling (Vf, Vc)
    matrix) and, inside :class:`~facefactor.nn.ChebConv`, for the scaled Laplacian.

    Shapes:
        - input: (B, N, C) or (N, C) float
        - output: (B, M, C) or (M, C), same dtype and device as the input

    The product runs as one sparse CSR times dense product on the features reshaped to
    (N, B * C), so one call handles the whole batch. The result is returned as a transposed view
    of an (M, B, C) tensor: the next fixed-topology layer reads it without a copy.

    Args:
        matrix: the matrix (scipy.sparse, torch sparse or dense tensor, or numpy array); or None
            to make zero placeholder buffers of ``shape`` and ``nnz`` for ``load_state_dict``.
        shape: (M, N), required when ``matrix`` is None.
        nnz: number of stored entries, required when ``matrix`` is None.
        dtype: float dtype of the ``values`` buffer (default float64, so the exact matrix is kept;
            products run in the dtype of the features, converted once and cached).

    Raises:
        ValueError: for a ``matrix`` with a wrong rank, or missing ``shape``/``nnz``.
    """

    indices: Tensor
    values: Tensor

    def __init__(self, matrix: Any = None, *, shape: tuple[int, int] | None = None,
                 nnz: int | None = None, dtype: torch.dtype | None = None):
        super().__init__()
        dtype = torch.float64 if dtype is None else dtype
        if matrix is None:
            if shape is None or nnz is None:
                raise ValueError("FixedSparseMatrix needs a matrix, or shape and nnz to make placeholders")
            self.shape = (int(shape[0]), int(shape[1]))
            indices = torch.zeros(2, int(nnz), dtype=torch.int64)
            values = torch.zeros(int(nnz), dtype=dtype)
        else:
            self.shape, idx, val = as_coo_arrays(matrix)
            if shape is not None and tuple(shape) != self.shape:
                raise ValueError(f"expected a matrix of shape {tuple(shape)}, got {self.shape}")
            indices = torch.from_numpy(idx)
            values = torch.from_numpy(val).to(dtype)
        self.register_buffer("indices", indices)
        self.register_buffer("values", values)
        self._cache: dict[Any, tuple[Tensor, Tensor]] = {}

    @property
    def nnz(self) -> int:
        return int(self.values.numel())

    def extra_repr(self) -> str:
        return f"shape={self.shape}, nnz={self.nnz}"

    def _key(self, dtype: torch.dtype, device: torch.device) -> tuple:
        return (dtype, device, self.values.data_ptr(), self.values._version,
                self.indices.data_ptr(), self.indices._version)

    def sparse(self, dtype: torch.dtype | None = None, device: torch.device | None = None
               ) -> tuple[Tensor, Tensor]:
        """The matrix and its transpose as torch sparse CSR tensors (cached).

        Args:
            dtype: float dtype (default: that of ``values``).
            device: device (default: that of ``values``).

        Returns:
            ``(A, A_T)``: (M, N) and (N, M) ``torch.sparse_csr`` tensors.

        Raises:
            ValueError: if the buffers do not hold a valid row-major sorted matrix of ``shape``
                (e.g. a corrupt checkpoint).
        """
        dtype = self.values.dtype if dtype is None else dtype
        device = self.values.device if device is None else torch.device(device)
        key = self._key(dtype, device)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        m, n = self.shape
        rows, cols = self.indices[0].cpu(), self.indices[1].cpu()
        vals = self.values.detach().cpu().to(dtype)
        if rows.numel():
            if int(rows.min()) < 0 or int(rows.max()) >= m or int(cols.min()) < 0 or int(cols.max()) >= n:
                raise ValueError(f"sparse matrix indices out of range for shape {self.shape}")
            flat = rows * n + cols
            if not bool((flat[1:] > flat[:-1]).all()):
                raise ValueError("sparse matrix indices are not sorted row-major without duplicates "
                                 "(placeholder buffers that no state dict was loaded into?)")
        a = _csr(rows, cols, vals, (m, n), device)
        order = torch.argsort(cols * m + rows)
        a_t = _csr(cols[order], rows[order], vals[order], (n, m), device)
        self._cache.clear()  # one entry: a model lives on one device and dtype at a time
        self._cache[key] = (a, a_t)
        return a, a_t

    def matmul_flat(self, x: Tensor) -> Tensor:
        """``A @ x`` for features already laid out as (N, K) (K = B * C). Returns (M, K)."""
        if x.ndim != 2 or x.shape[0] != self.shape[1]:
            raise ValueError(f"expected features of shape ({self.shape[1]}, K), got {tuple(x.shape)}")
        a, a_t = self.sparse(x.dtype, x.device)
        return sparse_mm(a, a_t, x)

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim == 2:
            return self.forward(x.unsqueeze(0)).squeeze(0)
        if x.ndim != 3 or x.shape[1] != self.shape[1]:
            raise ValueError(f"expected features of shape (B, {self.shape[1]}, C), got {tuple(x.shape)}")
        b, n, c = x.shape
        flat = x.transpose(0, 1).reshape(n, b * c)  # (N, B*C): free when x is vertex-major
        out = self.matmul_flat(flat)  # (M, B*C)
        return out.view(self.shape[0], b, c).transpose(0, 1)


def _csr(rows: Tensor, cols: Tensor, vals: Tensor, shape: tuple[int, int], device: torch.device) -> Tensor:
    counts = torch.bincount(rows, minlength=shape[0])
    crow = torch.zeros(shape[0] + 1, dtype=torch.int64)
    torch.cumsum(counts, 0, out=crow[1:])
    with warnings.catch_warnings():  # "sparse CSR support is in beta": it works for A @ dense
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, cols.contiguous(), vals.contiguous(), size=shape,
                                       check_invariants=False).to(device)
