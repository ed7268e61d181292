"""Sampling: whole faces, one factor, seeds, intensity, action units."""

from __future__ import annotations

import pytest
import torch

from facefactor.apps import parse_action_units, sample_codes, sample_faces
from facefactor.models import CapabilityError


def test_same_seed_same_faces_and_whole_faces_decode_the_prior(toy) -> None:
    a, b = sample_faces(toy, 6, seed=3), sample_faces(toy, 6, seed=3)
    assert a.shape == (6, toy.num_vertices, 3) and torch.equal(a, b)
    assert not torch.equal(a, sample_faces(toy, 6, seed=4))
    codes = toy.sample(6, torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, toy.decode(codes))


def test_factor_identity_varies_only_the_identity(toy) -> None:
    out = sample_faces(toy, 8, factor="identity", seed=1)
    codes = toy.encode(out)
    torch.testing.assert_close(codes.expression, torch.zeros(8, 2, dtype=torch.float64), rtol=0, atol=1e-9)
    assert codes.identity.std(dim=0).min() > 0.5
    torch.testing.assert_close(codes.identity, toy.sample(8, torch.Generator().manual_seed(1)).identity,
                               rtol=0, atol=1e-9)


def test_factor_expression_varies_only_the_expression(toy) -> None:
    out = sample_faces(toy, 8, factor="expression", seed=1)
    codes = toy.encode(out)
    torch.testing.assert_close(codes.identity, torch.zeros(8, 3, dtype=torch.float64), rtol=0, atol=1e-9)
    assert codes.expression.std(dim=0).min() > 0.2


def test_intensity_scales_the_sampled_expression(toy) -> None:
    base = sample_codes(toy, 5, seed=2)
    for x in (0.0, 0.5, 3.0):
        codes = toy.encode(sample_faces(toy, 5, seed=2, intensity=x))
        torch.testing.assert_close(codes.expression, x * base.expression, rtol=0, atol=1e-9)
        torch.testing.assert_close(codes.identity, base.identity, rtol=0, atol=1e-9)
    codes = toy.encode(sample_faces(toy, 5, factor="expression", seed=2, intensity=2.0))
    torch.testing.assert_close(codes.expression, 2.0 * base.expression, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="--factor identity gives neutral faces"):
        sample_faces(toy, 5, factor="identity", intensity=2.0)


def test_action_units_go_to_condition_au(toy, kit) -> None:
    assert parse_action_units("AU12=1.0, AU6=0.5") == {"AU12": 1.0, "AU6": 0.5}
    for bad, msg in (("AU12", "NAME=VALUE"), ("AU1=x", "AU1: expected a number"), ("AU1=1,AU1=2", "given twice"),
                     ("AU1=inf", "finite"), (",", "none given")):
        with pytest.raises(ValueError, match=msg):
            parse_action_units(bad)
    with pytest.raises(CapabilityError, match="model '_toy_linear' has no action-unit control"):
        sample_faces(toy, 2, aus={"AU1": 1.0})
    au = kit.make_toy("_toy_au")
    codes = au.encode(sample_faces(au, 3, seed=0, aus={"AU2": 1.5}))
    torch.testing.assert_close(codes.expression, torch.tensor([[0.0, 1.5]] * 3, dtype=torch.float64),
                               rtol=0, atol=1e-9)
    codes = au.encode(sample_faces(au, 3, seed=0, aus={"AU1": 1.0}, intensity=2.0))
    torch.testing.assert_close(codes.expression, torch.tensor([[2.0, 0.0]] * 3, dtype=torch.float64),
                               rtol=0, atol=1e-9)


def test_sample_capability_and_argument_errors(toy, toy_pca) -> None:
    assert sample_faces(toy_pca, 2, seed=0).shape == (2, toy_pca.num_vertices, 3)
    with pytest.raises(CapabilityError, match="does not disentangle"):
        sample_faces(toy_pca, 2, factor="identity")
    with pytest.raises(CapabilityError, match="has no expression code"):
        sample_faces(toy_pca, 2, intensity=1.5)
    with pytest.raises(ValueError, match="factor must be one of identity, expression"):
        sample_faces(toy, 2, factor="nose")
    with pytest.raises(ValueError, match="n >= 1"):
        sample_faces(toy, 0)
    toy.capabilities = frozenset({"reconstruct", "disentangle"})
    with pytest.raises(CapabilityError, match="cannot sample"):
        sample_faces(toy, 2)


def test_generate_needs_a_conditional_generator(toy):
    from facefactor.apps.sample import generate_faces
    from facefactor.models import CapabilityError

    with pytest.raises(CapabilityError, match="has no conditional generator"):
        generate_faces(toy, 2, identity="s0")
