"""ctypes bindings of the compiled geometry kernels (``_ckernels.c``), with checked arguments.

The shared object is built by ``pip install`` (``setup.py``; optional: without a C compiler
the package installs without it). :data:`AVAILABLE` says whether it loaded; every caller keeps
its NumPy path as the fallback and as the reference the tests compare against. Set
``FACEFACTOR_NO_CKERNELS=1`` to force the NumPy paths.

Every wrapper checks dtype, shape and C-contiguity before handing raw pointers to C: a wrong
array here would be memory corruption, not an exception.
"""

from __future__ import annotations

import ctypes
import os

import numpy as np

__all__ = ["AVAILABLE", "nu", "features", "branch_walk", "stack_t", "LUSolver"]

_F64 = np.float64
_I64 = np.int64


def _load():
    if os.environ.get("FACEFACTOR_NO_CKERNELS", "") not in ("", "0"):
        return None
    try:
        from . import _ckernels  # noqa: PLC0415 - the module only locates the shared object
    except ImportError:
        return None
    lib = ctypes.CDLL(_ckernels.__file__)
    i64, ptr, dbl = ctypes.c_int64, ctypes.c_void_p, ctypes.c_double
    lib.ff_nu.argtypes = [i64, i64, i64, ptr, ptr, ptr]
    lib.ff_nu.restype = None
    lib.ff_features.argtypes = [i64, i64, ptr, ptr, ptr, ptr, ptr, dbl]
    lib.ff_features.restype = i64
    lib.ff_branch_walk.argtypes = [i64, i64, i64, ptr, i64, ptr, ptr]
    lib.ff_branch_walk.restype = None
    lib.ff_stack_t.argtypes = [i64, i64, ptr, ptr]
    lib.ff_stack_t.restype = None
    lib.ff_lsolve_unit.argtypes = [i64, i64, ptr, ptr, ptr, ptr]
    lib.ff_lsolve_unit.restype = None
    lib.ff_usolve.argtypes = [i64, i64, ptr, ptr, ptr, ptr]
    lib.ff_usolve.restype = i64
    return lib


_LIB = _load()
#: Whether the compiled kernels are in use.
AVAILABLE = _LIB is not None


def _p(a: np.ndarray, dtype, shape: tuple[int, ...], name: str) -> int:
    if a.dtype != dtype or a.shape != shape or not a.flags.c_contiguous:
        raise ValueError(f"kernel argument {name}: expected C-contiguous {np.dtype(dtype)} "
                         f"{shape}, got {a.dtype} {a.shape}")
    return a.ctypes.data


def nu(x: np.ndarray, faces: np.ndarray, b: int) -> np.ndarray:
    """``n / sqrt|n|`` vertex normals: x (V, 3B) [i, a * B + batch], faces (F, 3) -> (V, 3, B)."""
    nv = x.shape[0]
    out = np.empty((nv, 3, b))
    _LIB.ff_nu(nv, b, len(faces), _p(x, _F64, (nv, 3 * b), "x"),
               _p(faces, _I64, (len(faces), 3), "faces"), out.ctypes.data)
    return out


def features(y: np.ndarray, nu_: np.ndarray | None, h: np.ndarray, tol: float):
    """DR features (B, V, 9) and the (V, B) mask of entries that need the SVD polar.

    ``y`` (3, V, 3, B) is the one-ring product ``[c, i, a, batch]``, ``nu_`` (V, 3, B) or None,
    ``h`` (V, 3); rows flagged in the mask are left uninitialised.
    """
    _, nv, _, b = y.shape
    out = np.empty((b, nv, 9))
    bad = np.empty((nv, b), dtype=np.uint8)
    nu_ptr = None if nu_ is None else _p(nu_, _F64, (nv, 3, b), "nu")
    _LIB.ff_features(nv, b, _p(y, _F64, (3, nv, 3, b), "y"), nu_ptr, _p(h, _F64, (nv, 3), "h"),
                     out.ctypes.data, bad.ctypes.data, float(tol))
    return out, bad.view(bool)


def branch_walk(feats: np.ndarray, order: np.ndarray, parent: np.ndarray) -> None:
    """In place: rotation branches of (K, V, C >= 3) features along a BFS order."""
    k, nv, c = feats.shape
    m = len(order)
    _LIB.ff_branch_walk(k, nv, c, _p(feats, _F64, (k, nv, c), "feats"), m,
                        _p(order, _I64, (m,), "order"), _p(parent, _I64, (m,), "parent"))


def stack_t(feats: np.ndarray) -> np.ndarray:
    """``T = exp(w) S`` of (B, V, 9) features stacked (3V, 3B): ``[3 i + c, 3 k + a]``."""
    b, nv, _ = feats.shape
    out = np.empty((3 * nv, 3 * b))
    _LIB.ff_stack_t(b, nv, _p(feats, _F64, (b, nv, 9), "feats"), out.ctypes.data)
    return out


class LUSolver:
    """Multi-right-hand-side solves with a SuperLU factor ``Pr A Pc = L U`` (``perm_r``,
    ``perm_c``), by the compiled CSR triangular solves.

    Args:
        lu: a ``scipy.sparse.linalg.SuperLU``.
    """

    def __init__(self, lu):
        low, up = lu.L.tocsr(), lu.U.tocsr()
        self.n = lu.shape[0]
        self._l = (low.indptr.astype(_I64), low.indices.astype(_I64), low.data.astype(_F64))
        self._u = (up.indptr.astype(_I64), up.indices.astype(_I64), up.data.astype(_F64))
        self._perm_r = np.asarray(lu.perm_r, dtype=_I64)
        self._perm_c = np.asarray(lu.perm_c, dtype=_I64)

    def __call__(self, rhs: np.ndarray) -> np.ndarray:
        """(n, m) float64 -> (n, m) float64 solution of ``A x = rhs``."""
        n, m = rhs.shape
        if n != self.n:
            raise ValueError(f"expected {self.n} rows, got {n}")
        x = np.empty((n, m))
        x[self._perm_r] = rhs
        ip, ix, d = self._l
        _LIB.ff_lsolve_unit(n, m, ip.ctypes.data, ix.ctypes.data, d.ctypes.data, x.ctypes.data)
        ip, ix, d = self._u
        bad = _LIB.ff_usolve(n, m, ip.ctypes.data, ix.ctypes.data, d.ctypes.data, x.ctypes.data)
        if bad >= 0:
            raise ValueError(f"the factorised system has a zero pivot at row {bad}")
        return x[self._perm_c]
