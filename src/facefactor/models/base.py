"""The interface every facefactor model implements, and the registry that names them.

A model maps registered meshes (B, V, 3) in millimetres to ``Codes`` and back. Models that
disentangle identity from expression fill ``Codes.identity`` and ``Codes.expression``; models that
do not (PCA, the CoMA autoencoder) fill ``Codes.latent`` and say so through ``capabilities``, so
the evaluation measures them only on what they support.

Every model is a ``torch.nn.Module`` whose fitted state (bases, templates, network weights) lives in
parameters and buffers, so one checkpoint format serves all of them: ``save(dir)`` writes
``model.safetensors`` (the state dict) and ``model.json`` (method name, format version, the
JSON config that rebuilds the module); ``load_model(dir)`` reads them back without running any
code from the files (no pickle).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterable, TypeVar

import torch
from torch import Tensor, nn

from facefactor._atomic import atomic_path
from facefactor._jsonfile import read_json
from facefactor.nn.normalize import denormalize, normalize

__all__ = [
    "Codes",
    "FaceModel",
    "CapabilityError",
    "register_model",
    "get_model_class",
    "available_models",
    "load_model",
    "MODEL_FORMAT_VERSION",
]

MODEL_FORMAT_VERSION = 1


class CapabilityError(ValueError):
    """A model was asked for something it cannot do (e.g. PCA asked for an identity mesh)."""


@dataclass
class Codes:
    """Latent codes of a batch of faces.

    Attributes:
        identity: (B, L_id) float, or None for models without an identity factor.
        expression: (B, L_exp) float, or None.
        parts: per-part codes, name -> (B, L_part) (e.g. "nose", "eyes", "mouth", "rest").
        latent: (B, L) float for models with one entangled code (PCA, CoMA AE).
        extra: anything else a model needs to decode (e.g. intensity (B,)); tensors with batch first.
    """

    identity: Tensor | None = None
    expression: Tensor | None = None
    parts: dict[str, Tensor] = field(default_factory=dict)
    latent: Tensor | None = None
    extra: dict[str, Tensor] = field(default_factory=dict)

    def tensors(self) -> dict[str, Tensor]:
        """All tensors by a flat name ("identity", "parts.nose", "extra.intensity", ...)."""
        out: dict[str, Tensor] = {}
        for name in ("identity", "expression", "latent"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        out.update({f"parts.{k}": v for k, v in self.parts.items()})
        out.update({f"extra.{k}": v for k, v in self.extra.items()})
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor]) -> "Codes":
        codes = cls()
        for name, value in tensors.items():
            if name.startswith("parts."):
                codes.parts[name[6:]] = value
            elif name.startswith("extra."):
                codes.extra[name[6:]] = value
            elif name in ("identity", "expression", "latent"):
                setattr(codes, name, value)
            else:
                raise ValueError(f"unknown code name {name!r}")
        return codes

    @property
    def batch_size(self) -> int:
        for value in self.tensors().values():
            return int(value.shape[0])
        return 0

    def map(self, fn: Callable[[Tensor], Tensor]) -> "Codes":
        """A new Codes with ``fn`` applied to every tensor."""
        return Codes.from_tensors({k: fn(v) for k, v in self.tensors().items()})

    def __getitem__(self, index: Any) -> "Codes":
        return self.map(lambda t: t[index])

    def to(self, *args: Any, **kwargs: Any) -> "Codes":
        return self.map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> "Codes":
        return self.map(lambda t: t.detach())

    def with_(self, **changes: Any) -> "Codes":
        """A copy with some fields replaced, e.g. ``codes.with_(expression=other.expression)``."""
        return replace(self, **changes)

    @staticmethod
    def cat(items: Iterable["Codes"]) -> "Codes":
        items = list(items)
        if not items:
            raise ValueError("Codes.cat needs at least one Codes")
        keys = items[0].tensors().keys()
        return Codes.from_tensors({k: torch.cat([c.tensors()[k] for c in items]) for k in keys})


M = TypeVar("M", bound="FaceModel")

_REGISTRY: dict[str, type["FaceModel"]] = {}


def register_model(name: str) -> Callable[[type[M]], type[M]]:
    """Class decorator: make a model available by ``name`` (CLI, load_model)."""

    def deco(cls: type[M]) -> type[M]:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"model name {name!r} registered twice")
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _import_builtin_models() -> None:
    # Importing the package registers the built-in models.
    import facefactor.models  # noqa: F401


def available_models() -> list[str]:
    _import_builtin_models()
    return sorted(_REGISTRY)


def get_model_class(name: str) -> type["FaceModel"]:
    _import_builtin_models()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(sorted(_REGISTRY))}") from None


class FaceModel(nn.Module):
    """Base class of every facefactor model.

    Subclasses set ``capabilities`` (a subset of ``ALL_CAPABILITIES``), build their parameters and
    buffers from the JSON-able ``config`` given to ``__init__`` (so ``load_model`` can rebuild the
    module and then load its state dict), and implement the methods their capabilities promise.

    Capabilities:
        "reconstruct": encode + decode.
        "disentangle": identity and expression codes, ``identity_mesh`` and ``expression_mesh``.
        "sample": ``sample(n)`` draws codes from the model's prior.
        "parts": per-part codes.
    """

    name: ClassVar[str] = "base"
    ALL_CAPABILITIES: ClassVar[frozenset[str]] = frozenset({"reconstruct", "disentangle", "sample", "parts"})
    capabilities: ClassVar[frozenset[str]] = frozenset({"reconstruct"})
    #: Names of the (center, scale) buffers of a model that works on normalised inputs
    #: (``normalize`` / ``denormalize``); None for one that does not.
    normalization: ClassVar[tuple[str, str] | None] = None

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = dict(config)

    def normalize(self, x: Tensor) -> Tensor:
        """``(x - center) / scale`` with the buffers named by ``normalization`` (dtype of ``x``)."""
        if self.normalization is None:
            raise CapabilityError(f"model {self.name!r} has no input normalisation")
        return normalize(x, getattr(self, self.normalization[0]), getattr(self, self.normalization[1]))

    def denormalize(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`normalize`."""
        if self.normalization is None:
            raise CapabilityError(f"model {self.name!r} has no input normalisation")
        return denormalize(x, getattr(self, self.normalization[0]), getattr(self, self.normalization[1]))

    # -- the interface -------------------------------------------------------------------------
    def encode(self, verts: Tensor) -> Codes:
        """Codes of faces. verts: (B, V, 3) float, mm."""
        raise CapabilityError(f"model {self.name!r} cannot encode")

    def decode(self, codes: Codes) -> Tensor:
        """Faces (B, V, 3) from codes."""
        raise CapabilityError(f"model {self.name!r} cannot decode")

    def reconstruct(self, verts: Tensor) -> Tensor:
        return self.decode(self.encode(verts))

    def identity_mesh(self, codes: Codes) -> Tensor:
        """The face with its expression removed: the subject's neutral (B, V, 3)."""
        raise CapabilityError(f"model {self.name!r} does not disentangle identity from expression")

    def expression_mesh(self, codes: Codes) -> Tensor:
        """The expression placed on the mean face (Jiang et al. 2019, §3.2) (B, V, 3)."""
        raise CapabilityError(f"model {self.name!r} does not disentangle identity from expression")

    def sample(self, n: int, generator: torch.Generator | None = None) -> Codes:
        """``n`` codes drawn from the model's prior."""
        raise CapabilityError(f"model {self.name!r} cannot sample")

    # -- training ------------------------------------------------------------------------------
    #: The dataclass of this method's training config (defaults in code; YAML and key=value
    #: overrides on top, see facefactor.config). ``facefactor train METHOD`` resolves it.
    Config: ClassVar[type | None] = None

    @classmethod
    def train_model(cls: type[M], store: Any, train_indices: Any, config: Any, run_dir: Path) -> M:
        """Fit or train a model of this class on ``store`` samples ``train_indices``.

        Linear models solve least squares here; neural models run the shared trainer
        (facefactor.train). ``run_dir`` exists and already holds the resolved config; the model
        may write logs and checkpoints there. The CLI saves the returned model into ``run_dir``.
        """
        raise CapabilityError(f"model {cls.name!r} cannot be trained")

    def supports(self, capability: str) -> bool:
        return capability in self.capabilities

    def require(self, capability: str) -> None:
        if capability not in self.capabilities:
            what = {"disentangle": "does not disentangle identity from expression",
                    "sample": "cannot sample", "parts": "has no part codes"}.get(capability, f"lacks {capability}")
            raise CapabilityError(f"model {self.name!r} {what}")

    @property
    def faces(self) -> Tensor:
        """(F, 3) int64 triangles of the model's topology (a buffer named ``faces_buf``)."""
        return self.get_buffer("faces_buf")

    @property
    def num_vertices(self) -> int:
        return int(self.config["num_vertices"])

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write ``model.safetensors`` and ``model.json`` into ``directory`` (each atomically)."""
        from safetensors.torch import save_file

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        with atomic_path(directory / "model.safetensors") as tmp:
            save_file(state, str(tmp))
        doc = {"method": self.name, "format_version": MODEL_FORMAT_VERSION, "config": self.config,
               **(extra or {})}
        with atomic_path(directory / "model.json") as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n")
        return directory

    @classmethod
    def load(cls: type[M], directory: str | os.PathLike) -> M:
        model = load_model(directory)
        if not isinstance(model, cls):
            raise ValueError(f"{directory} holds a {model.name!r} model, not {cls.name!r}")
        return model


def load_model(directory: str | os.PathLike, map_location: str = "cpu") -> FaceModel:
    """Rebuild a model saved by ``FaceModel.save``. Runs no code from the files."""
    from safetensors.torch import load_file

    directory = Path(directory)
    meta_path = directory / "model.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{directory}: no model.json (not a saved facefactor model)")
    doc = read_json(meta_path)
    if doc.get("format_version") != MODEL_FORMAT_VERSION:
        raise ValueError(f"{meta_path}: format_version {doc.get('format_version')!r}, "
                         f"expected {MODEL_FORMAT_VERSION}")
    cls = get_model_class(doc.get("method", "?"))
    model = cls(doc["config"])
    state = load_file(str(directory / "model.safetensors"), device=map_location)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{directory}: checkpoint does not match model {cls.name!r}: "
                         f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
    model.eval()
    return model


