"""The dataset store, its splits and the importers for the public face datasets.

A store (see :mod:`facefactor.data.store`) is a directory of N registered meshes of one topology:
``vertices.npy`` (N, V, 3) float32 memory-mapped, ``faces.npy``, ``samples.csv``, ``meta.json``,
optional labels, landmarks, regions and ``splits.json``. Open one with :func:`open_store`, build one
with :class:`StoreWriter` or :func:`import_dataset`.

``StoreDataset`` (the torch Dataset class of :meth:`Store.torch_dataset`) is resolved lazily, so
importing this package does not import torch.
"""

from typing import Any

from facefactor.data.importers import (
    LAYOUTS,
    UNITS,
    ImportEntry,
    TopologyMismatchError,
    import_dataset,
    import_meshes,
    scan_layout,
)
from facefactor.data.splits import (
    coma_extrapolation_splits,
    coma_interpolation_split,
    explicit_split,
    identity_split,
)
from facefactor.data.store import FORMAT_VERSION, SampleTable, Split, Store, open_store
from facefactor.data.store_export import EXPORT_LAYOUTS, export_store
from facefactor.data.store_writer import StoreWriter

__all__ = [
    "FORMAT_VERSION",
    "EXPORT_LAYOUTS",
    "LAYOUTS",
    "UNITS",
    "SampleTable",
    "Split",
    "Store",
    "StoreWriter",
    "StoreDataset",
    "open_store",
    "export_store",
    "identity_split",
    "explicit_split",
    "coma_interpolation_split",
    "coma_extrapolation_splits",
    "ImportEntry",
    "TopologyMismatchError",
    "scan_layout",
    "import_dataset",
    "import_meshes",
]


def __getattr__(name: str) -> Any:
    if name == "StoreDataset":
        from facefactor.data import store

        return store.StoreDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
