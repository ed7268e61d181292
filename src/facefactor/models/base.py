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

import functools
import inspect
import json
import math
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
        "implicit": a signed distance field, not meshes of a fixed topology: ``sdf(points, codes)``
            and ``extract_mesh(codes, resolution)`` (marching cubes) instead of ``decode``; codes
            of a new face by auto-decoding (parts-sdf).
    """

    name: ClassVar[str] = "base"
    ALL_CAPABILITIES: ClassVar[frozenset[str]] = frozenset({"reconstruct", "disentangle", "sample", "parts",
                                                            "implicit"})
    capabilities: ClassVar[frozenset[str]] = frozenset({"reconstruct"})
    #: Names of the (center, scale) buffers of a model that works on normalised inputs
    #: (``normalize`` / ``denormalize``); None for one that does not.
    normalization: ClassVar[tuple[str, str] | None] = None
    #: True when ``decode`` is affine in the codes (linear models): its Jacobian is then the same
    #: at every code, and fitting (facefactor.apps.fit) computes it once.
    affine_decode: ClassVar[bool] = False

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = dict(config)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        # Every ``encode`` a subclass defines takes ``refine=K`` (test-time code refinement,
        # facefactor.models.refine), so that no method has to write it.
        super().__init_subclass__(**kwargs)
        enc = cls.__dict__.get("encode")
        if callable(enc) and not getattr(enc, "_takes_refine", False):
            cls.encode = _with_refine(enc)  # type: ignore[method-assign]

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
    def encode(self, verts: Tensor, *, refine: int = 0) -> Codes:
        """Codes of faces. verts: (B, V, 3) float, mm.

        ``refine=K`` (every model's ``encode`` takes it): the encoder's codes refined for K steps
        with the decoder frozen (:func:`facefactor.models.refine.refine_codes`).
        """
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
    def open_training_store(cls, path: str | os.PathLike) -> Any:
        """What ``facefactor train METHOD STORE`` trains on: the dataset store at ``path`` (implicit
        models also take SDF sample directories)."""
        from facefactor.data import Store

        return Store.open(path)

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


def _with_refine(encode: Callable[..., Codes]) -> Callable[..., Codes]:
    """``encode`` with a keyword ``refine=K``: its codes refined for K steps (K = 0: unchanged)."""

    @functools.wraps(encode)
    def wrapper(self: FaceModel, verts: Tensor, *args: Any, refine: int = 0, **kwargs: Any) -> Codes:
        if type(refine) is int and refine == 0:
            return encode(self, verts, *args, **kwargs)
        from facefactor.models.refine import check_refine_steps, refine_codes

        steps = check_refine_steps(refine, f"{self.name}.encode: refine")
        codes = encode(self, verts, *args, **kwargs)
        return codes if steps == 0 else refine_codes(self, verts, codes, steps=steps).codes

    sig = inspect.signature(encode)
    if "refine" not in sig.parameters:
        params = list(sig.parameters.values())
        at = next((i for i, p in enumerate(params) if p.kind is inspect.Parameter.VAR_KEYWORD), len(params))
        params.insert(at, inspect.Parameter("refine", inspect.Parameter.KEYWORD_ONLY, default=0, annotation="int"))
        wrapper.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    wrapper.__doc__ = (encode.__doc__ or "Codes of faces.").rstrip() + (
        "\n\n        ``refine=K``: the codes refined for K steps with the decoder frozen "
        "(facefactor.models.refine).\n")
    wrapper._takes_refine = True  # type: ignore[attr-defined]
    return wrapper


FaceModel.encode._takes_refine = True  # type: ignore[attr-defined]


#: Bounds of a saved model's topology (model.json ``config``), checked before anything is built.
MAX_MODEL_VERTICES = 10_000_000
MAX_MODEL_FACES = 40_000_000
#: The largest model.json read.
MAX_MODEL_JSON_BYTES = 64 << 20

_TORCH_DTYPES = {torch.bool: "BOOL", torch.uint8: "U8", torch.int8: "I8", torch.int16: "I16",
                 torch.float16: "F16", torch.bfloat16: "BF16", torch.int32: "I32", torch.float32: "F32",
                 torch.int64: "I64", torch.float64: "F64"}


def _read_model_json(meta_path: Path) -> dict[str, Any]:
    """model.json, validated against its schema (types and ranges); every message names the file
    and the field."""
    size = meta_path.stat().st_size
    if size > MAX_MODEL_JSON_BYTES:
        raise ValueError(f"{meta_path}: {size} bytes, over the limit of {MAX_MODEL_JSON_BYTES} for a model.json")
    doc = read_json(meta_path)
    if not isinstance(doc, dict):
        raise ValueError(f"{meta_path}: expected a JSON object, got a JSON {type(doc).__name__}")
    if doc.get("format_version") != MODEL_FORMAT_VERSION:
        raise ValueError(f"{meta_path}: format_version {doc.get('format_version')!r}, "
                         f"expected {MODEL_FORMAT_VERSION}")
    if not isinstance(doc.get("method"), str):
        raise ValueError(f"{meta_path}: method: expected a model name (a string), got {doc.get('method')!r}")
    config = doc.get("config")
    if not isinstance(config, dict):
        raise ValueError(f"{meta_path}: config: expected an object, got {type(config).__name__}")
    stack = [("config", config)]
    while stack:  # every number JSON-safe and finite (no 10**30 for a size, no NaN for a weight)
        where, node = stack.pop()
        if isinstance(node, dict):
            stack.extend((f"{where}.{k}", v) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((f"{where}[{i}]", v) for i, v in enumerate(node))
        elif (type(node) is int and abs(node) > 2**53) or (type(node) is float and not math.isfinite(node)):
            raise ValueError(f"{meta_path}: {where}: {node!r} is out of range")
    try:
        implicit = "implicit" in get_model_class(doc["method"]).capabilities
    except ValueError:
        implicit = False  # an unknown method is load_model's to report
    for key, low, high in (("num_vertices", 3, MAX_MODEL_VERTICES), ("num_faces", 1, MAX_MODEL_FACES)):
        value = config.get(key)
        if implicit and value is None:  # an implicit surface (e.g. parts-sdf) has no fixed topology
            continue
        if type(value) is not int or not low <= value <= high:
            raise ValueError(f"{meta_path}: config.{key}: expected an integer in [{low}, {high}], got {value!r}")
    return doc


def _expected_state(cls: type[FaceModel], config: dict[str, Any], meta_path: Path) -> dict[str, TensorInfoT] | None:
    """The (dtype, shape) of each tensor that ``cls(config)`` has, found without allocating (torch's
    meta device); None when the class cannot be built there (then the file's shapes are checked
    against the real model after it is built)."""
    try:
        with torch.device("meta"):
            model = cls(config)
    except (ValueError, TypeError, KeyError, IndexError, OverflowError) as err:
        raise ValueError(f"{meta_path}: config: {_one_line(err)}") from None
    except Exception:  # noqa: BLE001 - a constructor that needs real tensors (RuntimeError, NotImplementedError)
        return None
    return {k: (_TORCH_DTYPES.get(v.dtype, str(v.dtype)), tuple(v.shape)) for k, v in model.state_dict().items()}


TensorInfoT = tuple[str, tuple[int, ...]]


def _one_line(err: BaseException) -> str:
    """The first line of an exception's message (torch appends C++ frames), or its type's name."""
    text = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    first = text.strip().splitlines()[0] if text.strip() else ""
    return first[:300] or type(err).__name__


def _check_state_shapes(expected: dict[str, TensorInfoT], found: dict[str, TensorInfoT], weights: Path,
                        cls_name: str, config: dict[str, Any]) -> None:
    # (missing and unexpected names are the model's load_state_dict's to judge: a model may
    # load older files that lack a buffer)
    for k in expected.keys() & found.keys():
        if tuple(expected[k][1]) != tuple(found[k][1]):
            raise ValueError(f"{weights}: tensor {k!r} has shape {list(found[k][1])}, but model.json's config "
                             f"(num_vertices={config['num_vertices']}, num_faces={config['num_faces']}) "
                             f"expects {list(expected[k][1])}")


def load_model(directory: str | os.PathLike, map_location: str = "cpu") -> FaceModel:
    """Rebuild a model saved by ``FaceModel.save``. Runs no code from the files.

    model.json is checked against its schema, the safetensors header against the file's size
    (:func:`facefactor._safetensors.read_header`) and the tensors' shapes against the model that
    the config describes (built on torch's meta device), all before anything is allocated.

    Raises:
        FileNotFoundError: no model.json or model.safetensors.
        ValueError: naming the file and the field, for a model.json that is not an object of the
            schema, an unknown method, a damaged or foreign (pickle, ``torch.save``) weights file,
            or weights of other shapes than the config says.
    """
    from facefactor._safetensors import load_tensors, read_header

    directory = Path(directory)
    meta_path = directory / "model.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{directory}: no model.json (not a saved facefactor model)")
    doc = _read_model_json(meta_path)
    try:
        cls = get_model_class(doc["method"])
    except ValueError as err:
        raise ValueError(f"{meta_path}: method: {err}") from None
    config = doc["config"]
    weights = directory / "model.safetensors"
    if not weights.is_file():
        raise FileNotFoundError(f"{directory}: no model.safetensors (the weights of {meta_path})")
    found, _ = read_header(weights)
    expected = _expected_state(cls, config, meta_path)
    if expected is not None:
        _check_state_shapes(expected, found, weights, cls.name, config)
    try:
        model = cls(config)
    except (ValueError, TypeError, KeyError, IndexError, OverflowError, RuntimeError) as err:
        raise ValueError(f"{meta_path}: config: {_one_line(err)}") from None
    state = load_tensors(weights, device=map_location)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shapes that differ (when the meta check could not run)
        raise ValueError(f"{weights}: does not match model {cls.name!r}: {' '.join(str(err).split())[:300]}") from None
    if missing or unexpected:
        raise ValueError(f"{directory}: checkpoint does not match model {cls.name!r}: "
                         f"missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
    model.eval()
    return model
