"""Tiny models of our own (registered under test-only names) and stores for the application tests.

``_toy_linear``: ``x = mean + B_id c_id + B_exp c_exp`` with the stacked basis orthonormal, so
encoding is exact projection and every face made from codes re-encodes to those codes (float64).
``_toy_pca``: one entangled code. ``_toy_parts``: identity, expression and a "nose" part code.
``_toy_au``: ``_toy_linear`` plus a ``condition_au`` that sets expression dims from AU1 / AU2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from facefactor.models.base import Codes, FaceModel, register_model

NX, NY = 5, 4
V = NX * NY
L_ID, L_EXP, L_NOSE = 3, 2, 2
N_ID, N_EXP = 4, 3


def grid_faces(nx: int = NX, ny: int = NY) -> np.ndarray:
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    return np.concatenate([np.stack([a, a + ny, a + 1], 1), np.stack([a + 1, a + ny, a + ny + 1], 1)]).astype(np.int64)


class _ToyBase(FaceModel):
    def _buf(self, name: str, *shape: int) -> None:
        self.register_buffer(name, torch.zeros(*shape, dtype=torch.float64))

    def _flat(self, c: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
        return (c @ basis.T).reshape(c.shape[0], -1, 3)


@register_model("_toy_linear")
class ToyLinear(_ToyBase):
    capabilities = frozenset({"reconstruct", "disentangle", "sample"})

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        v, li, le = int(config["num_vertices"]), int(config["latent_id"]), int(config["latent_exp"])
        self.register_buffer("faces_buf", torch.zeros(int(config["num_faces"]), 3, dtype=torch.int64))
        self._buf("mean", v, 3)
        self._buf("basis_id", 3 * v, li)
        self._buf("basis_exp", 3 * v, le)
        self._buf("id_std", li)
        self._buf("exp_std", le)

    def encode(self, verts: torch.Tensor) -> Codes:
        x = (verts - self.mean).reshape(verts.shape[0], -1)
        return Codes(identity=x @ self.basis_id, expression=x @ self.basis_exp)

    def decode(self, codes: Codes) -> torch.Tensor:
        return self.mean + self._flat(codes.identity, self.basis_id) + self._flat(codes.expression, self.basis_exp)

    def identity_mesh(self, codes: Codes) -> torch.Tensor:
        return self.mean + self._flat(codes.identity, self.basis_id)

    def expression_mesh(self, codes: Codes) -> torch.Tensor:
        return self.mean + self._flat(codes.expression, self.basis_exp)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        zi = torch.randn(n, self.id_std.numel(), generator=generator, dtype=torch.float64)
        ze = torch.randn(n, self.exp_std.numel(), generator=generator, dtype=torch.float64)
        return Codes(identity=zi * self.id_std, expression=ze * self.exp_std)


@register_model("_toy_pca")
class ToyPCA(_ToyBase):
    capabilities = frozenset({"reconstruct", "sample"})

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        v, lat = int(config["num_vertices"]), int(config["latent"])
        self.register_buffer("faces_buf", torch.zeros(int(config["num_faces"]), 3, dtype=torch.int64))
        self._buf("mean", v, 3)
        self._buf("basis", 3 * v, lat)
        self._buf("std", lat)

    def encode(self, verts: torch.Tensor) -> Codes:
        return Codes(latent=(verts - self.mean).reshape(verts.shape[0], -1) @ self.basis)

    def decode(self, codes: Codes) -> torch.Tensor:
        return self.mean + self._flat(codes.latent, self.basis)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        return Codes(latent=torch.randn(n, self.std.numel(), generator=generator, dtype=torch.float64) * self.std)


@register_model("_toy_parts")
class ToyParts(ToyLinear):
    capabilities = frozenset({"reconstruct", "disentangle", "sample", "parts"})

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        self._buf("basis_nose", 3 * int(config["num_vertices"]), int(config["latent_nose"]))

    def encode(self, verts: torch.Tensor) -> Codes:
        codes = super().encode(verts)
        x = (verts - self.mean).reshape(verts.shape[0], -1)
        return codes.with_(parts={"nose": x @ self.basis_nose})

    def decode(self, codes: Codes) -> torch.Tensor:
        return super().decode(codes) + self._flat(codes.parts["nose"], self.basis_nose)


@register_model("_toy_au")
class ToyAU(ToyLinear):
    AUS = ("AU1", "AU2")

    def condition_au(self, codes: Codes, aus: dict[str, float]) -> Codes:
        unknown = sorted(set(aus) - set(self.AUS))
        if unknown:
            raise ValueError(f"unknown action unit {unknown[0]}")
        e = torch.zeros_like(codes.expression)
        for k, name in enumerate(self.AUS):
            e[:, k] = aus.get(name, 0.0)
        return codes.with_(expression=e)


def _orthonormal(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(rows, cols)))
    return q


def _mean_face(rng: np.random.Generator) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(-1, 1, NX), np.linspace(-1, 1, NY), indexing="ij")
    base = np.stack([40 * u.ravel(), 50 * v.ravel(), 20 * np.exp(-(u.ravel() ** 2 + v.ravel() ** 2))], 1)
    return base + rng.normal(scale=0.5, size=base.shape)


def make_toy(kind: str = "_toy_linear", seed: int = 0) -> FaceModel:
    """A toy model with random orthonormal bases (float64)."""
    rng = np.random.default_rng(seed)
    faces = grid_faces()
    common = {"num_vertices": V, "num_faces": len(faces)}
    if kind == "_toy_pca":
        model = ToyPCA({**common, "latent": L_ID + L_EXP})
        model.basis.copy_(torch.from_numpy(_orthonormal(rng, 3 * V, L_ID + L_EXP)))
        model.std.copy_(torch.linspace(6.0, 2.0, L_ID + L_EXP, dtype=torch.float64))
    else:
        cls = {"_toy_linear": ToyLinear, "_toy_parts": ToyParts, "_toy_au": ToyAU}[kind]
        extra = {"latent_nose": L_NOSE} if kind == "_toy_parts" else {}
        model = cls({**common, "latent_id": L_ID, "latent_exp": L_EXP, **extra})
        q = _orthonormal(rng, 3 * V, L_ID + L_EXP + L_NOSE)
        model.basis_id.copy_(torch.from_numpy(q[:, :L_ID]))
        model.basis_exp.copy_(torch.from_numpy(q[:, L_ID:L_ID + L_EXP]))
        if kind == "_toy_parts":
            model.basis_nose.copy_(torch.from_numpy(q[:, L_ID + L_EXP:]))
        model.id_std.copy_(torch.tensor([8.0, 5.0, 3.0], dtype=torch.float64))
        model.exp_std.copy_(torch.tensor([4.0, 2.0], dtype=torch.float64))
    model.faces_buf.copy_(torch.from_numpy(faces))
    model.mean.copy_(torch.from_numpy(_mean_face(rng)))
    return model.eval()


def toy_codes(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Identity codes (N_ID, L_ID) far apart, expression codes (N_EXP, L_EXP) with 0 the neutral."""
    rng = np.random.default_rng(seed)
    ids = rng.normal(scale=6.0, size=(N_ID, L_ID)) + 10.0 * np.eye(N_ID, L_ID)
    exps = rng.normal(scale=3.0, size=(N_EXP, L_EXP))
    exps[0] = 0.0
    return ids, exps


def write_toy_store(path: Path, model: FaceModel, seed: int = 1) -> Path:
    """A store of ``model.decode`` of every (identity, expression) pair, identity-major."""
    from facefactor.data import StoreWriter

    ids, exps = toy_codes(seed)
    with StoreWriter(path, name="toy", faces=grid_faces(), num_vertices=V) as w:
        for i in range(N_ID):
            for e in range(N_EXP):
                codes = Codes(identity=torch.from_numpy(ids[i:i + 1]), expression=torch.from_numpy(exps[e:e + 1]))
                w.add(model.decode(codes)[0].numpy(), identity=f"id{i}", expression=f"e{e}", is_neutral=e == 0)
        w.add_split("default", train=np.arange(N_EXP, N_ID * N_EXP), test=np.arange(N_EXP))
    return path


@pytest.fixture
def toy() -> FaceModel:
    return make_toy()


@pytest.fixture
def toy_pca() -> FaceModel:
    return make_toy("_toy_pca")


@pytest.fixture
def toy_run(tmp_path: Path, toy: FaceModel) -> Path:
    return toy.save(tmp_path / "run")


@pytest.fixture
def toy_store(tmp_path: Path, toy: FaceModel) -> Path:
    return write_toy_store(tmp_path / "store", toy)


@pytest.fixture(scope="session")
def kit() -> Any:
    """The helpers of this conftest, for test modules (which cannot import it in importlib mode)."""
    from types import SimpleNamespace

    return SimpleNamespace(V=V, L_ID=L_ID, L_EXP=L_EXP, L_NOSE=L_NOSE, N_ID=N_ID, N_EXP=N_EXP,
                           grid_faces=grid_faces, make_toy=make_toy, toy_codes=toy_codes,
                           write_toy_store=write_toy_store)
