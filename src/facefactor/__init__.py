"""facefactor: learning 3D face models with disentangled latent spaces.

Identity apart from expression, and each facial part apart from the others, from registered
face meshes. All lengths are millimetres; the vertex order of a mesh file is never changed.

The few names a user of the library needs are here (docs/python.md is the tour)::

    import facefactor as ff
    model = ff.load("runs/linear")                 # a trained run (or ff.zoo.load("linear-fw"))
    mesh = ff.read_mesh("face.obj")
    codes = model.encode(ff.as_batch(mesh.vertices))
    ff.write_mesh("out.obj", model.decode(codes)[0].numpy(), mesh.faces)

They are imported on first use (``import facefactor`` itself stays light, as the CLI needs).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# name -> (module, attribute); attribute None means the module itself.
_LAZY = {
    "load": ("facefactor.models", "load_model"),
    "Codes": ("facefactor.models", "Codes"),
    "FaceModel": ("facefactor.models", "FaceModel"),
    "CapabilityError": ("facefactor.models", "CapabilityError"),
    "available_models": ("facefactor.models", "available_models"),
    "Mesh": ("facefactor.io", "Mesh"),
    "read_mesh": ("facefactor.io", "read_mesh"),
    "write_mesh": ("facefactor.io", "write_mesh"),
    "Store": ("facefactor.data", "Store"),
    "train_run": ("facefactor.workflow", "train_run"),
    "load_face": ("facefactor._api", "load_face"),
    "as_batch": ("facefactor._api", "as_batch"),
    "transfer": ("facefactor._api", "transfer"),
    "zoo": ("facefactor.zoo", None),
    "fit": ("facefactor.apps.fit", "fit"),
    "register_scan": ("facefactor.apps.register", "register_scan"),
}

__all__ = ["__version__", *sorted(_LAZY)]


def __getattr__(name: str) -> Any:
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'facefactor' has no attribute {name!r}") from None
    mod = importlib.import_module(module)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
