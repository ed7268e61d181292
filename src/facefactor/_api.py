"""The few helpers the top-level package exports beside the library's own names.

``facefactor.load_face`` reads a face argument (a mesh file, ``STORE#index`` or
``STORE#identity/expression``), ``facefactor.as_batch`` makes a (B, V, 3) tensor for a model of
any vertices, and ``facefactor.transfer`` takes the expression of one face onto the identity of
another (facefactor.apps.transfer). They accept what a user has at hand (paths, numpy arrays,
tensors) and hand back tensors.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch import Tensor

from facefactor.models.base import FaceModel

__all__ = ["as_batch", "load_face", "transfer"]


def load_face(spec: str | os.PathLike, model: FaceModel | None = None) -> np.ndarray:
    """Vertices (V, 3) float64, mm, of a mesh file, ``STORE#index`` or ``STORE#identity/expression``.

    Args:
        spec: the face, e.g. ``"face.obj"``, ``"stores/fw#12"`` or ``"stores/fw#id0003/smile"``.
        model: if given, the face must have its topology.

    Raises:
        FileNotFoundError, ValueError: no such file or store, a bad selector, another topology.
    """
    from facefactor.apps.inputs import check_topology, parse_face_spec, store_row
    from facefactor.data import Store
    from facefactor.io import read_mesh

    path, selector = parse_face_spec(spec)
    where = os.fspath(spec)
    if selector is None:
        mesh = read_mesh(path)
        if model is not None:
            check_topology(model, mesh.n_vertices, mesh.faces, where)
        return np.asarray(mesh.vertices, dtype=np.float64)
    store = Store.open(path)
    if model is not None:
        check_topology(model, store.num_vertices, store.faces, where)
    return np.asarray(store.vertices[store_row(store, selector, where)], dtype=np.float64)


def as_batch(verts: Any, model: FaceModel | None = None) -> Tensor:
    """``verts`` (V, 3) or (B, V, 3) (numpy, memmap, tensor or a face argument) as (B, V, 3).

    The tensor is in the model's dtype and device when ``model`` is given, else float32 on CPU.

    Raises:
        ValueError: not (V, 3) or (B, V, 3).
    """
    if isinstance(verts, (str, os.PathLike)):
        verts = load_face(verts, model)
    t = verts if isinstance(verts, Tensor) else torch.from_numpy(np.array(verts, dtype=np.float64))
    if t.ndim == 2:
        t = t[None]
    if t.ndim != 3 or t.shape[-1] != 3:
        raise ValueError(f"expected vertices of shape (V, 3) or (B, V, 3), got {tuple(t.shape)}")
    if model is None:
        return t.to(torch.float32)
    from facefactor.apps.inputs import to_model

    return to_model(model, t)


def _is_one_face(x: Any) -> bool:
    if isinstance(x, (str, os.PathLike)):
        return True
    return (x.ndim if isinstance(x, Tensor) else np.asarray(x).ndim) == 2


@torch.no_grad()
def transfer(model: FaceModel, identity: Any, expression: Any, intensity: float | None = None) -> Tensor:
    """The face with the identity of ``identity`` and the expression of ``expression``.

    Args:
        model: a model that disentangles identity from expression.
        identity, expression: faces, each (V, 3) or (B, V, 3) (arrays or tensors) or a face
            argument (mesh file, ``STORE#index``, ``STORE#identity/expression``).
        intensity: scales the transferred expression (1 = as it is).

    Returns:
        (V, 3) when both faces were single, else (B, V, 3), in the model's dtype.

    Raises:
        CapabilityError: the model does not disentangle identity from expression.
    """
    from facefactor.apps.transfer import transfer_expression

    single = all(_is_one_face(x) for x in (identity, expression))
    out = transfer_expression(model, as_batch(identity, model), as_batch(expression, model), intensity)
    return out[0] if single else out
