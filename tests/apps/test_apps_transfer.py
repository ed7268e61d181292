"""Expression transfer and neutralisation: their effect on the codes, and capability errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.apps import neutralize, scale_expression, transfer_codes, transfer_expression
from facefactor.models import CapabilityError, Codes


def _faces(model, ids: np.ndarray, exps: np.ndarray) -> torch.Tensor:
    return model.decode(Codes(identity=torch.as_tensor(ids, dtype=torch.float64),
                              expression=torch.as_tensor(exps, dtype=torch.float64)))


def test_transfer_keeps_identity_of_a_and_takes_expression_of_b(toy, kit) -> None:
    ids, exps = kit.toy_codes()
    a = _faces(toy, ids[:2], exps[1:3])
    b = _faces(toy, ids[2:4], exps[[2, 1]])
    out = transfer_expression(toy, a, b)
    codes = toy.encode(out)
    torch.testing.assert_close(codes.identity, torch.from_numpy(ids[:2]), rtol=0, atol=1e-9)
    torch.testing.assert_close(codes.expression, torch.from_numpy(exps[[2, 1]]), rtol=0, atol=1e-9)
    # the naive reference: mean + B_id c_id(A) + B_exp c_exp(B)
    ref = toy.mean + (torch.from_numpy(ids[:2]) @ toy.basis_id.T + torch.from_numpy(exps[[2, 1]]) @ toy.basis_exp.T
                      ).reshape(2, -1, 3)
    torch.testing.assert_close(out, ref)
    # one expression face applied to a batch
    one = transfer_expression(toy, a, b[:1])
    torch.testing.assert_close(toy.encode(one).expression, torch.from_numpy(exps[[2, 2]]), rtol=0, atol=1e-9)


def test_transfer_with_intensity_scales_the_expression_code(toy, kit) -> None:
    ids, exps = kit.toy_codes()
    a, b = _faces(toy, ids[:1], exps[1:2]), _faces(toy, ids[1:2], exps[2:3])
    out = transfer_expression(toy, a, b, intensity=0.5)
    torch.testing.assert_close(toy.encode(out).expression, 0.5 * torch.from_numpy(exps[2:3]), rtol=0, atol=1e-9)
    torch.testing.assert_close(toy.encode(out).identity, torch.from_numpy(ids[:1]), rtol=0, atol=1e-9)


def test_transfer_codes_takes_declared_expression_extras(toy) -> None:
    a = Codes(identity=torch.zeros(2, 3), expression=torch.zeros(2, 2),
              extra={"intensity": torch.zeros(2), "scale": torch.zeros(2)})
    b = Codes(identity=torch.ones(2, 3), expression=torch.ones(2, 2),
              extra={"intensity": torch.ones(2), "scale": torch.ones(2)})
    out = transfer_codes(toy, a, b)
    assert out.extra["intensity"].sum() == 0 and out.expression.sum() == 4 and out.identity.sum() == 0
    toy.expression_extras = ("intensity",)
    out = transfer_codes(toy, a, b)
    assert out.extra["intensity"].sum() == 2 and out.extra["scale"].sum() == 0
    with pytest.raises(ValueError, match="2 identity faces but 3 expression faces"):
        transfer_codes(toy, a, Codes(identity=torch.ones(3, 3), expression=torch.ones(3, 2)))


def test_neutralize_equals_identity_mesh(toy, kit) -> None:
    ids, exps = kit.toy_codes()
    faces = _faces(toy, ids[:3], exps[[1, 2, 1]])
    out = neutralize(toy, faces)
    torch.testing.assert_close(out, toy.identity_mesh(toy.encode(faces)))
    torch.testing.assert_close(out, _faces(toy, ids[:3], np.zeros((3, 2))), rtol=0, atol=1e-9)


def test_scale_expression_generic_and_own(toy, kit) -> None:
    ids, exps = kit.toy_codes()
    codes = toy.encode(_faces(toy, ids[:2], exps[1:3]))
    for x in (0.0, 1.0, 2.5):
        got = scale_expression(toy, codes, x)
        torch.testing.assert_close(got.expression, x * codes.expression, rtol=0, atol=1e-9)
        assert got.identity is codes.identity
    toy.scale_expression = lambda c, x: c.with_(expression=c.expression + x)
    torch.testing.assert_close(scale_expression(toy, codes, 1.0).expression, codes.expression + 1)
    with pytest.raises(ValueError, match="finite"):
        scale_expression(toy, codes, float("nan"))


def test_pca_cannot_transfer_or_neutralize(toy_pca) -> None:
    faces = toy_pca.mean[None].repeat(2, 1, 1)
    with pytest.raises(CapabilityError, match="model '_toy_pca' does not disentangle identity from expression"):
        transfer_expression(toy_pca, faces[:1], faces[1:])
    with pytest.raises(CapabilityError, match="does not disentangle"):
        neutralize(toy_pca, faces)
    with pytest.raises(CapabilityError, match="has no expression code"):
        scale_expression(toy_pca, toy_pca.encode(faces), 2.0)
