import numpy as np
import pytest

from facefactor.geometry import DeformationTransfer, deformation_transfer, rotation_exp


def _bumpy(sphere_mesh, seed, amp=0.05):
    verts, faces = sphere_mesh
    rng = np.random.default_rng(seed)
    return verts * (1 + amp * rng.normal(size=(len(verts), 1))), faces


def test_identity_deformation_returns_the_target(sphere_mesh):
    src, faces = _bumpy(sphere_mesh, 0)
    tgt, _ = _bumpy(sphere_mesh, 1)
    out = deformation_transfer(src, src, tgt, faces)
    np.testing.assert_allclose(out, tgt, atol=1e-10)
    out_gao = deformation_transfer(src, src, tgt, faces, method="gao")
    np.testing.assert_allclose(out_gao, tgt, atol=1e-10)


def test_rigid_and_scaling_transfer(sphere_mesh):
    src, faces = _bumpy(sphere_mesh, 0)
    tgt, _ = _bumpy(sphere_mesh, 1)
    rot = rotation_exp(np.array([0.2, -0.5, 1.1]))
    moved = 1.5 * src @ rot.T + np.array([3.0, 0, 1])
    out = deformation_transfer(src, moved, tgt, faces)
    c = tgt.mean(0)
    want = 1.5 * (tgt - c) @ rot.T + c + (moved.mean(0) - src.mean(0))
    np.testing.assert_allclose(out, want, atol=1e-9)


def test_transfer_onto_the_source_reproduces_the_expression(sphere_mesh):
    src, faces = _bumpy(sphere_mesh, 0)
    expr = src + 0.1 * np.stack([np.sin(3 * src[:, 1]), src[:, 0] ** 2, np.cos(src[:, 2])], axis=1)
    dt = DeformationTransfer(src, faces, gao_weight=0.0)
    np.testing.assert_allclose(dt(src, expr), expr, atol=1e-9)


def test_batched_equals_per_item_and_cache(sphere_mesh):
    src, faces = _bumpy(sphere_mesh, 0)
    tgt, _ = _bumpy(sphere_mesh, 1)
    rng = np.random.default_rng(2)
    batch = src[None] + 0.03 * rng.normal(size=(3,) + src.shape)
    dt = DeformationTransfer(tgt, faces)
    out = dt(src, batch)
    assert out.shape == batch.shape and out.dtype == np.float64
    op = dt.source_operator(src)
    for k in range(3):
        np.testing.assert_allclose(out[k], dt(src, batch[k]), atol=1e-11)
    assert dt.source_operator(src.copy()) is op  # same source neutral: not rebuilt
    other, _ = _bumpy(sphere_mesh, 3)
    assert dt.source_operator(other) is not op
    with pytest.raises(ValueError, match=r"src_neutral of shape \(162, 3\)"):
        dt(src[:5], batch)


def test_ict_expression_depends_on_the_face(ict):
    rng = np.random.default_rng(0)
    ident = ict.neutral + np.tensordot(rng.normal(size=10), ict.identity_modes[:10], axes=1)
    jaw = ict.expressions()[list(ict.expression_names).index("jawOpen")]
    out = deformation_transfer(ict.neutral, jaw, ident, ict.faces)
    offset = ident + (jaw - ict.neutral)  # the linear model's answer
    diff = np.linalg.norm(out - offset, axis=1)
    moved = np.linalg.norm(jaw - ict.neutral, axis=1)
    # close to the linear answer (same expression) but not equal to it (it depends on the face)
    assert diff.mean() < 0.1 * moved.mean() and diff.max() > 0.5
