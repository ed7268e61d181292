"""Interpolation along one factor: endpoints are reconstructions, the midpoint is the code average."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.apps import interpolate, interpolate_codes, interpolation_weights
from facefactor.models import CapabilityError, Codes


def _pair(model, kit):
    ids, exps = kit.toy_codes()
    a = Codes(identity=torch.from_numpy(ids[:1]), expression=torch.from_numpy(exps[1:2]))
    b = Codes(identity=torch.from_numpy(ids[2:3]), expression=torch.from_numpy(exps[2:3]))
    return a, b, model.decode(a), model.decode(b)


@pytest.mark.parametrize("factor", ["identity", "expression"])
def test_endpoints_and_midpoint(toy, kit, factor: str) -> None:
    ca, cb, a, b = _pair(toy, kit)
    out = interpolate(toy, a, b, factor, 5)
    assert out.shape == (5, kit.V, 3)
    torch.testing.assert_close(out[0], toy.reconstruct(a)[0])
    other = "expression" if factor == "identity" else "identity"
    end = ca.with_(**{factor: getattr(cb, factor)})
    torch.testing.assert_close(out[-1], toy.decode(end)[0])
    codes = toy.encode(out)
    mid = 0.5 * (getattr(ca, factor) + getattr(cb, factor))
    torch.testing.assert_close(getattr(codes, factor)[2:3], mid, rtol=0, atol=1e-9)
    torch.testing.assert_close(getattr(codes, other), getattr(ca, other).expand(5, -1), rtol=0, atol=1e-9)
    # every step against the naive per-step loop
    for s, t in enumerate(interpolation_weights(5)):
        step = ca.with_(**{factor: (1 - t) * getattr(ca, factor) + t * getattr(cb, factor)})
        torch.testing.assert_close(out[s], toy.decode(step)[0])


def test_all_factor_ends_at_b(toy, kit) -> None:
    _, _, a, b = _pair(toy, kit)
    out = interpolate(toy, a[0], b[0], "all", 3)
    torch.testing.assert_close(out[-1], toy.reconstruct(b)[0])
    torch.testing.assert_close(out[1], 0.5 * (out[0] + out[-1]))


def test_latent_of_pca_and_part_codes(toy_pca, kit) -> None:
    g = torch.Generator().manual_seed(0)
    a, b = toy_pca.decode(toy_pca.sample(1, g)), toy_pca.decode(toy_pca.sample(1, g))
    out = interpolate(toy_pca, a, b, "latent", 4)
    torch.testing.assert_close(out[0], toy_pca.reconstruct(a)[0])
    torch.testing.assert_close(out[-1], toy_pca.reconstruct(b)[0])
    with pytest.raises(CapabilityError, match=r"model '_toy_pca' has no 'expression' code \(it does not "
                                              r"disentangle identity from expression\); its codes: latent"):
        interpolate(toy_pca, a, b, "expression", 3)

    parts = kit.make_toy("_toy_parts")
    ca = parts.encode(a.to(torch.float64))
    cb = ca.with_(parts={"nose": ca.parts["nose"] + torch.tensor([[4.0, -2.0]], dtype=torch.float64)})
    out = interpolate(parts, parts.decode(ca), parts.decode(cb), "nose", 3)
    codes = parts.encode(out)
    torch.testing.assert_close(codes.parts["nose"][1], ca.parts["nose"][0] + torch.tensor([2.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(codes.identity, ca.identity.expand(3, -1))
    with pytest.raises(CapabilityError, match=r"no 'mouth' code; its codes: identity, expression, nose"):
        interpolate(parts, a, b, "mouth", 3)
    with pytest.raises(CapabilityError, match=r"no 'nose' code \(it has no part codes\)"):
        interpolate(kit.make_toy(), a, b, "nose", 3)


def test_interpolate_codes_and_bad_steps(toy, kit) -> None:
    ca, cb, a, b = _pair(toy, kit)
    got = interpolate_codes(ca, cb, "identity", torch.tensor([0.0, 0.25, 1.0]))
    np.testing.assert_allclose(got.identity[1].numpy(), 0.75 * ca.identity[0].numpy() + 0.25 * cb.identity[0].numpy())
    assert torch.equal(got.expression, ca.expression.expand(3, -1))
    for bad in (1, 0, 2.5, True):
        with pytest.raises(ValueError, match="steps: expected an integer >= 2"):
            interpolate(toy, a, b, "identity", bad)
    with pytest.raises(ValueError, match="codes of one face each"):
        interpolate_codes(Codes.cat([ca, ca]), cb, "identity", [0.0, 1.0])
