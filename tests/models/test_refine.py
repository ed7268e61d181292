"""Test-time code refinement (facefactor.models.refine): known answers on a linear model, a tiny
CoMA and a toy model with every kind of code; the decoder left as it was; bad step counts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from facefactor.config import resolve_config
from facefactor.data import Store
from facefactor.data.synth import SynthConfig, synthesize
from facefactor.models import Codes, FaceModel, load_model, refine_codes
from facefactor.models.coma import Coma, ComaConfig
from facefactor.models.refine import REFINE_METHODS, central_difference_jacobian
from facefactor.workflow import train_run

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    path = tmp_path_factory.mktemp("refine") / "fw"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=8, resolution=24), path, progress=lambda _m: None)
    return Store.open(path)


@pytest.fixture(scope="module")
def linear(store, tmp_path_factory):
    run = train_run("linear", store.path, tmp_path_factory.mktemp("runs") / "linear",
                    overrides=["latent_id=5", "latent_exp=8"])
    return load_model(run)


@pytest.fixture(scope="module")
def coma(store, tmp_path_factory) -> Coma:
    cfg = resolve_config(ComaConfig, REPO / "configs" / "coma-tiny.yaml", ["epochs=2", "latent=6"])
    model = Coma.train_model(store, store.split("default").train, cfg, tmp_path_factory.mktemp("coma"))
    return model.eval()


def _faces(store: Store, part: str, n: int = 12) -> torch.Tensor:
    idx = np.asarray(getattr(store.split("default"), part))[:n]
    return torch.as_tensor(np.asarray(store.vertices[idx]), dtype=torch.float32)


def _e_avd(model: FaceModel, codes: Codes, verts: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return (model.decode(codes) - verts).double().norm(dim=-1).mean(-1)


def _state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def test_central_differences_are_exact_for_an_affine_map() -> None:
    gen = torch.Generator().manual_seed(0)
    a, c = torch.randn(7, 3, generator=gen, dtype=torch.float64), torch.randn(7, dtype=torch.float64)
    z = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    jac = central_difference_jacobian(lambda x: x @ a.T + c, z, 0.1, max_rows=6)  # two faces per call
    assert jac.shape == (5, 7, 3)
    torch.testing.assert_close(jac, a.expand(5, 7, 3), rtol=0, atol=1e-12)


@pytest.mark.parametrize("method", REFINE_METHODS)
def test_linear_least_squares_codes_are_kept(linear, store, method) -> None:
    verts = _faces(store, "test")
    with torch.no_grad():
        plain = linear.encode(verts)
    res = refine_codes(linear, verts, plain, steps=10, method=method)
    with torch.no_grad():
        moved = (linear.decode(res.codes) - linear.decode(plain)).norm(dim=-1).max()
    assert float(moved) <= 1e-4  # mm: the least-squares codes are the optimum already
    assert torch.all(res.mse <= res.start_mse) and torch.all(res.e_avd <= res.start_e_avd)


def test_perturbed_linear_codes_return_to_least_squares(linear, store) -> None:
    verts = _faces(store, "test")
    with torch.no_grad():
        best = linear.encode(verts)
    gen = torch.Generator().manual_seed(1)
    start = best.map(lambda t: t + 0.5 * torch.randn(t.shape, generator=gen))
    res = refine_codes(linear, verts, start, steps=2, method="gauss-newton")  # exact in one step
    for name in ("identity", "expression"):  # both kinds moved, onto the least-squares answer
        assert float((res.codes.tensors()[name] - start.tensors()[name]).abs().max()) > 0.1
    with torch.no_grad():
        gap = (linear.decode(res.codes) - linear.decode(best)).norm(dim=-1).max()
    assert float(gap) <= 1e-3


def test_coma_refinement_lowers_held_out_error_and_leaves_the_decoder(coma, store) -> None:
    verts = _faces(store, "test")
    coma.train()  # refinement switches to eval and back
    grads = [p.requires_grad for p in coma.parameters()]
    before = _state(coma)
    old_grads = [None if p.grad is None else p.grad.clone() for p in coma.parameters()]
    with torch.no_grad():
        plain = coma.encode(verts)
    refined = coma.encode(verts, refine=8)
    assert coma.training and [p.requires_grad for p in coma.parameters()] == grads
    after = coma.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # bit for bit
    for p, g in zip(coma.parameters(), old_grads):  # no gradient reached the decoder
        assert (p.grad is None and g is None) or torch.equal(p.grad, g)
    coma.eval()
    e_plain, e_ref = _e_avd(coma, plain, verts), _e_avd(coma, refined, verts)
    assert torch.all(e_ref <= e_plain + 1e-9)
    assert float(e_ref.mean()) < 0.95 * float(e_plain.mean())
    assert float((refined.latent - plain.latent).abs().max()) > 0


@pytest.mark.parametrize("method", ("adam", "gauss-newton"))
def test_other_optimisers_never_make_a_face_worse(coma, store, method) -> None:
    verts = _faces(store, "test", 6)
    res = refine_codes(coma, verts, steps=15, method=method)
    assert torch.all(res.e_avd <= res.start_e_avd) and torch.all(res.mse <= res.start_mse)
    assert float(res.mse.mean()) < float(res.start_mse.mean())


class _Toy(FaceModel):
    """A nonlinear decoder of identity, expression, latent, two parts and a scalar extra."""

    capabilities = frozenset({"reconstruct"})

    def __init__(self, config):
        super().__init__(config)
        gen = torch.Generator().manual_seed(0)
        self.mix = nn.Parameter(torch.randn(11, 3 * config["num_vertices"], generator=gen) * 0.3)
        self.base = nn.Parameter(torch.randn(config["num_vertices"], 3, generator=gen) * 10)

    def _flat(self, c: Codes) -> torch.Tensor:
        return torch.cat([c.identity, c.expression, c.latent, c.parts["nose"], c.parts["mouth"],
                          c.extra["scale"][:, None]], 1)

    def encode(self, verts: torch.Tensor) -> Codes:  # a poor encoder: one guess for every face
        z = verts.new_full((verts.shape[0], 2), 0.1)
        return Codes(identity=z, expression=z.clone(), latent=z.clone(), parts={"nose": z.clone(), "mouth": z.clone()},
                     extra={"scale": verts.new_ones(verts.shape[0]), "label": torch.zeros(verts.shape[0], dtype=torch.long)})

    def decode(self, codes: Codes) -> torch.Tensor:
        v = torch.tanh(self._flat(codes)) @ self.mix
        return self.base + v.view(v.shape[0], -1, 3) * codes.extra["scale"][:, None, None]


def test_every_kind_of_code_moves_batched_as_one_by_one() -> None:
    toy = _Toy({"num_vertices": 20}).eval()
    gen = torch.Generator().manual_seed(3)
    truth = Codes(identity=torch.randn(4, 2, generator=gen) * 0.5, expression=torch.randn(4, 2, generator=gen) * 0.5,
                  latent=torch.randn(4, 2, generator=gen) * 0.5,
                  parts={"nose": torch.randn(4, 2, generator=gen) * 0.5, "mouth": torch.randn(4, 2, generator=gen) * 0.5},
                  extra={"scale": 1 + 0.2 * torch.rand(4, generator=gen), "label": torch.zeros(4, dtype=torch.long)})
    with torch.no_grad():
        verts = toy.decode(truth)
    start = toy.encode(verts)
    refined = toy.encode(verts, refine=30)  # the subclass's own encode takes refine=K
    for name, value in refined.tensors().items():
        if name == "extra.label":  # integer extras are carried, not optimised
            assert torch.equal(value, start.tensors()[name])
        else:
            assert float((value - start.tensors()[name]).abs().min()) > 0, name
    assert float(_e_avd(toy, refined, verts).max()) < 0.05 * float(_e_avd(toy, start, verts).min())
    # Levenberg-Marquardt is per face: faces refined alone get the same codes as in the batch
    batch = refine_codes(toy, verts, start, steps=10, method="gauss-newton").codes
    one = Codes.cat([refine_codes(toy, verts[i:i + 1], start[i:i + 1], steps=10, method="gauss-newton").codes
                     for i in range(4)])
    for name, value in batch.tensors().items():
        torch.testing.assert_close(value, one.tensors()[name], rtol=1e-4, atol=1e-4)


def test_the_prior_pulls_toward_the_start(coma, store) -> None:
    verts = _faces(store, "test", 6)
    free = refine_codes(coma, verts, steps=8)
    held = refine_codes(coma, verts, steps=8, prior_weight=100.0)
    with torch.no_grad():
        start = coma.encode(verts).latent
    assert float((held.codes.latent - start).norm()) < float((free.codes.latent - start).norm())
    assert torch.all(held.e_avd <= held.start_e_avd)


def test_bad_step_counts_are_refused(coma, store) -> None:
    verts = _faces(store, "test", 2)
    with pytest.raises(ValueError, match=r"coma.encode: refine: expected a non-negative integer .* got -1"):
        coma.encode(verts, refine=-1)
    for bad in (2.5, "3", True, None):
        with pytest.raises(TypeError, match=r"refine: expected a non-negative integer number of refinement steps"):
            coma.encode(verts, refine=bad)
    with pytest.raises(ValueError, match="method: expected one of lbfgs, gauss-newton, adam"):
        refine_codes(coma, verts, steps=1, method="sgd")
    with pytest.raises(ValueError, match="prior_weight: expected a finite number >= 0"):
        refine_codes(coma, verts, steps=1, prior_weight=-1.0)
    assert torch.equal(coma.encode(verts, refine=0).latent, coma.encode(verts).latent)
