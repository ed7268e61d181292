"""Training checkpoints without pickle: safetensors for tensors, JSON for everything else.

A checkpoint is a pair of files with one stem, e.g. ``RUN/checkpoints/last``:

- ``last.safetensors``: the model's state dict under ``model/<name>`` and every tensor of the
  training state (optimizer moments, the torch RNG state, ...) under ``state/<path>``;
- ``last.json``: the training state as JSON (epoch, step, optimizer hyper-parameters, scheduler
  state, numpy and Python RNG states, ...) in which each tensor is a reference
  ``{"__tensor__": "state/<path>"}`` into the safetensors file.

Each file is written atomically (temporary sibling, then rename), weights first. Both carry the
same random ``token``; :func:`load_checkpoint` refuses a pair whose tokens differ (a process
killed between the two renames), so a resumed run never mixes two epochs. Loading parses JSON and
safetensors only: it runs no code from the files.

The JSON encoding of a state tree (:func:`encode_state`): dicts with string keys, lists, strings,
finite numbers, bools and None are themselves; tuples become ``{"__tuple__": [...]}``; dicts with
other keys (optimizer state is keyed by parameter index) ``{"__dict__": [[key, value], ...]}``;
non-finite floats ``{"__float__": "nan" | "inf" | "-inf"}``; numpy arrays
``{"__ndarray__": name}`` and tensors ``{"__tensor__": name}`` (stored in safetensors).
"""

from __future__ import annotations

import json
import math
import os
import random
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from facefactor._atomic import atomic_path
from facefactor._jsonfile import read_json

__all__ = [
    "CHECKPOINT_FORMAT",
    "Checkpoint",
    "encode_state",
    "decode_state",
    "rng_state",
    "set_rng_state",
    "save_checkpoint",
    "load_checkpoint",
    "checkpoint_exists",
]

CHECKPOINT_FORMAT = "facefactor.checkpoint/1"
_MARKERS = ("__tensor__", "__ndarray__", "__tuple__", "__dict__", "__float__")


def encode_state(obj: Any, tensors: dict[str, Tensor], path: str = "state") -> Any:
    """Encode a state tree as JSON-able data, moving its tensors into ``tensors``.

    Args:
        obj: nested dicts, lists, tuples, scalars, numpy arrays and torch tensors.
        tensors: receives ``name -> tensor`` (CPU, contiguous) for every tensor and array.
        path: name prefix of the tensors (the tree path is appended).

    Returns:
        The JSON-able encoding (see the module docstring).

    Raises:
        TypeError: for a value of another type, naming its path.
    """
    if isinstance(obj, Tensor):
        return {"__tensor__": _put(tensors, path, obj.detach().cpu())}
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"{path}: cannot store a numpy array of dtype {obj.dtype}")
        return {"__ndarray__": _put(tensors, path, torch.from_numpy(np.ascontiguousarray(obj)))}
    if isinstance(obj, np.generic):
        obj = obj.item()
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        return {"__float__": "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")}
    if isinstance(obj, tuple):
        return {"__tuple__": [encode_state(v, tensors, f"{path}/{i}") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [encode_state(v, tensors, f"{path}/{i}") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj) and not any(k in _MARKERS for k in obj):
            return {k: encode_state(v, tensors, f"{path}/{k}") for k, v in obj.items()}
        return {"__dict__": [[encode_state(k, tensors, f"{path}/key{i}"), encode_state(v, tensors, f"{path}/{k}")]
                             for i, (k, v) in enumerate(obj.items())]}
    raise TypeError(f"{path}: cannot store a {type(obj).__name__} in a checkpoint "
                    f"(JSON data, numpy arrays and tensors only)")


def _put(tensors: dict[str, Tensor], name: str, tensor: Tensor) -> str:
    key, n = name, 1
    while key in tensors:
        key, n = f"{name}~{n}", n + 1
    tensors[key] = tensor.contiguous().clone()
    return key


def decode_state(doc: Any, tensors: dict[str, Tensor]) -> Any:
    """Inverse of :func:`encode_state`.

    Raises:
        ValueError: for a reference to a tensor that ``tensors`` lacks.
    """
    if isinstance(doc, list):
        return [decode_state(v, tensors) for v in doc]
    if not isinstance(doc, dict):
        return doc
    if len(doc) == 1:
        (key, value), = doc.items()
        if key in ("__tensor__", "__ndarray__"):
            if value not in tensors:
                raise ValueError(f"checkpoint: the JSON state refers to tensor {value!r}, "
                                 f"missing from the safetensors file")
            return tensors[value] if key == "__tensor__" else tensors[value].numpy().copy()
        if key == "__tuple__":
            return tuple(decode_state(v, tensors) for v in value)
        if key == "__dict__":
            return {_hashable(decode_state(k, tensors)): decode_state(v, tensors) for k, v in value}
        if key == "__float__":
            return float(value)
    return {k: decode_state(v, tensors) for k, v in doc.items()}


def _hashable(key: Any) -> Any:
    return tuple(_hashable(k) for k in key) if isinstance(key, (list, tuple)) else key


def rng_state() -> dict[str, Any]:
    """The state of Python's, numpy's (global) and torch's random generators (CUDA too).

    Python's and numpy's states come as JSON data (lists of ints); torch's as uint8 tensors.
    """
    np_state = np.random.get_state(legacy=False)  # the MT19937 bit generator state
    np_state["state"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in np_state["state"].items()}
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np_state,
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned (after a JSON round trip)."""
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(v) for v in internal), gauss))
    np_state = dict(state["numpy"])
    np_state["state"] = {k: (np.asarray(v, dtype=np.uint32) if k == "key" else v)
                         for k, v in np_state["state"].items()}
    np.random.set_state(np_state)
    torch.set_rng_state(state["torch"].to(torch.uint8))
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([t.to(torch.uint8) for t in state["torch_cuda"]])


@dataclass
class Checkpoint:
    """What :func:`load_checkpoint` returns: the model's state dict and the training state."""

    model_state: dict[str, Tensor]
    state: dict[str, Any]


def _paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    stem = Path(stem)
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def checkpoint_exists(stem: str | os.PathLike) -> bool:
    """Whether ``<stem>.json`` and ``<stem>.safetensors`` both exist."""
    weights, meta = _paths(stem)
    return weights.is_file() and meta.is_file()


def save_checkpoint(stem: str | os.PathLike, model: nn.Module | dict[str, Tensor], state: dict[str, Any]) -> None:
    """Write ``<stem>.safetensors`` and ``<stem>.json`` (each atomically).

    Args:
        stem: path without suffix, e.g. ``RUN/checkpoints/last``.
        model: a module (its state dict is saved) or a state dict.
        state: the training state tree (see :func:`encode_state`).

    Raises:
        TypeError: for a state value that cannot be stored.
    """
    from safetensors.torch import save_file

    weights, meta = _paths(stem)
    model_state = model.state_dict() if isinstance(model, nn.Module) else model
    tensors: dict[str, Tensor] = {f"model/{k}": v.detach().cpu().contiguous().clone()
                                  for k, v in model_state.items()}
    doc = {"format": CHECKPOINT_FORMAT, "token": secrets.token_hex(8),
           "model_keys": list(model_state), "state": encode_state(state, tensors)}
    with atomic_path(weights) as tmp:
        save_file(tensors, str(tmp), metadata={"format": CHECKPOINT_FORMAT, "token": doc["token"]})
    with atomic_path(meta) as tmp:
        tmp.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")


#: The largest checkpoint JSON read.
MAX_CHECKPOINT_JSON_BYTES = 256 << 20


def _checkpoint_json(meta: Path) -> dict[str, Any]:
    size = meta.stat().st_size
    if size > MAX_CHECKPOINT_JSON_BYTES:
        raise ValueError(f"{meta}: {size} bytes, over the limit of {MAX_CHECKPOINT_JSON_BYTES} for a checkpoint")
    doc = read_json(meta)
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{meta}: not a {CHECKPOINT_FORMAT} checkpoint")
    if not isinstance(doc.get("token"), str):
        raise ValueError(f"{meta}: token: expected a string, got {doc.get('token')!r}")
    keys = doc.get("model_keys")
    if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
        raise ValueError(f"{meta}: model_keys: expected a list of strings")
    if not isinstance(doc.get("state"), dict):
        raise ValueError(f"{meta}: state: expected an object, got {type(doc.get('state')).__name__}")
    return doc


def load_checkpoint(stem: str | os.PathLike, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`. Runs no code from the files.

    The JSON is checked against its schema and the safetensors header against the file
    (:func:`facefactor._safetensors.read_header`) before any tensor is read.

    Raises:
        FileNotFoundError: if either file is missing (naming which).
        ValueError: naming the file and the field, for an unknown format, files from two different
            saves, a damaged or foreign (pickle, ``torch.save``) weights file, or a state that
            refers to tensors the file lacks or holds malformed markers.
    """
    from facefactor._safetensors import load_tensors, read_header

    weights, meta = _paths(stem)
    for path in (weights, meta):
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint file {path} not found")
    doc = _checkpoint_json(meta)
    _, header_meta = read_header(weights)
    if header_meta.get("token") != doc["token"]:
        raise ValueError(f"{weights} and {meta} are from different saves (interrupted while writing?)")
    tensors = load_tensors(weights, device=str(map_location))
    missing = [k for k in doc["model_keys"] if f"model/{k}" not in tensors]
    if missing:
        raise ValueError(f"{weights}: model tensors missing: {missing[:5]}")
    model_state = {k: tensors[f"model/{k}"] for k in doc["model_keys"]}
    try:
        state = decode_state(doc["state"], {k: v for k, v in tensors.items() if k.startswith("state/")})
    except ValueError as err:
        raise ValueError(f"{meta}: {err}") from None
    except (TypeError, KeyError, AttributeError, RecursionError) as err:
        raise ValueError(f"{meta}: state: malformed encoding ({type(err).__name__}: {err})") from None
    return Checkpoint(model_state=model_state, state=state)
