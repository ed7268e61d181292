"""The compiled geometry kernels against the NumPy paths they replace."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial.transform import Rotation

from facefactor.geometry import DRSolver, _kernels
from facefactor.geometry.deformation import DeformationGradients

from .conftest import make_sphere

needs_kernels = pytest.mark.skipif(not _kernels.AVAILABLE, reason="C kernels not built")


def test_kernels_are_built_where_a_compiler_exists():
    if os.environ.get("FACEFACTOR_NO_CKERNELS", "") not in ("", "0"):
        pytest.skip("FACEFACTOR_NO_CKERNELS is set")
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler on this machine: the NumPy paths are used")
    assert _kernels.AVAILABLE, "a C compiler exists but facefactor.geometry._ckernels did not load"


def _deformed_batch(verts: np.ndarray) -> np.ndarray:
    """Meshes that exercise every branch: small and large rotations (past pi), a reflection
    (det T < 0: the SVD fallback), anisotropic scaling, noise."""
    rng = np.random.default_rng(3)
    c = verts - verts.mean(0)
    out = [c + 0.01 * rng.normal(size=c.shape),
           c @ Rotation.from_rotvec([0.0, 0.0, 3.0]).as_matrix().T,
           c @ Rotation.from_rotvec([2.0, -2.0, 1.0]).as_matrix().T * [1.5, 0.7, 1.0],
           c * [1.0, 1.0, -1.0],  # reflection
           c + 0.2 * rng.normal(size=c.shape)]
    # a smoothly varying rotation whose angle crosses pi across the mesh
    ang = 2.0 + 2.0 * (c[:, 0] - c[:, 0].min()) / np.ptp(c[:, 0])
    rots = Rotation.from_rotvec(ang[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    out.append(np.einsum("vab,vb->va", rots, c))
    return np.stack(out)


@needs_kernels
def test_features_and_inverse_match_numpy(monkeypatch):
    verts, faces = make_sphere(2)
    meshes = _deformed_batch(verts)
    fast = DRSolver(verts, faces)
    f_fast = fast.features(meshes)
    x_fast = fast.vertices(f_fast)
    a_fast = fast.features(meshes, align_to=f_fast[0])
    monkeypatch.setattr(_kernels, "AVAILABLE", False)
    slow = DRSolver(verts, faces)
    assert slow.poisson._csolve is None
    f_slow = slow.features(meshes)
    np.testing.assert_allclose(f_fast, f_slow, atol=1e-10)
    np.testing.assert_allclose(x_fast, slow.vertices(f_slow), atol=1e-9)
    np.testing.assert_allclose(a_fast, slow.features(meshes, align_to=f_slow[0]), atol=1e-10)
    # the branch walk did something on the mesh whose angles cross pi
    assert np.linalg.norm(f_slow[-1, :, :3], axis=-1).max() > np.pi


@needs_kernels
def test_nu_matches_numpy(monkeypatch):
    verts, faces = make_sphere(1)
    meshes = _deformed_batch(verts)
    g = DeformationGradients(verts, faces)
    fast = g._nu(meshes)
    monkeypatch.setattr(_kernels, "AVAILABLE", False)
    np.testing.assert_allclose(fast, g._nu(meshes), atol=1e-12)


@needs_kernels
def test_lu_solve_matches_superlu():
    rng = np.random.default_rng(0)
    n = 300
    a = sp.random(n, n, density=0.02, random_state=1)
    a = (a + a.T + sp.identity(n) * n * 0.1).tocsc()  # symmetric, diagonally dominant
    lu = splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    b = rng.normal(size=(n, 37))  # more columns than one block, not a multiple of it
    np.testing.assert_allclose(_kernels.LUSolver(lu)(b), lu.solve(b), atol=1e-10)
    # a general (unsymmetric) factor with row pivoting too
    g = (sp.random(n, n, density=0.03, random_state=2) + sp.identity(n) * 2.0).tocsc()
    lu_g = splu(g)
    np.testing.assert_allclose(_kernels.LUSolver(lu_g)(b), lu_g.solve(b), atol=1e-9)
    with pytest.raises(ValueError, match="expected 300 rows"):
        _kernels.LUSolver(lu)(b[:10])


@needs_kernels
def test_kernel_arguments_are_checked():
    with pytest.raises(ValueError, match="kernel argument feats"):
        _kernels.stack_t(np.zeros((2, 5, 9), dtype=np.float32))
    with pytest.raises(ValueError, match="kernel argument x"):
        _kernels.nu(np.zeros((4, 6))[:, ::2], np.zeros((1, 3), dtype=np.int64), 1)
