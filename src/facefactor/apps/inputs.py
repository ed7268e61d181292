"""Faces given to the application commands, and the tensors the models take.

A face argument is either

- a mesh file (``.obj .ply .off .wrl``, read with the strict readers of :mod:`facefactor.io`), or
- ``STORE#index``: sample ``index`` of a dataset store (negative indices count from the end).

A path that names an existing file is always a file, even if it contains ``#``. The face must be in
the model's topology: the same vertex count and, since every mesh file carries faces, the same
triangles in the same order (the vertex order of a mesh is never changed, so a mesh with the
model's vertex count but other faces is a different registration, not the model's topology).
Mismatches raise :class:`facefactor.data.TopologyMismatchError` (a ValueError) naming both counts.

Raw scans (``fit_scans=True``; the application commands' ``--fit``): a file that is not in the
model's topology, a mesh of any topology or a point cloud (``.xyz .txt .pts .npy``, a PLY of
points), is read by :func:`facefactor.io.read_scan`, the model is fitted to it
(:func:`facefactor.apps.fit.fit`), and its fitted face, in the model's frame (mm), stands in for
it; what the command computes is then in the model's frame too. Only files are fitted: a store
sample and a file in the model's topology are taken as they are. The choice is explicit (a flag,
not a guess from the vertex count), so a face registered to another template is never silently
fitted where the user meant it to be the model's.

Folders and stores of many faces (``recognize``, ``edit --stats``) are read by :func:`face_set`:
a store gives its samples and their labels; a folder gives its mesh files, searched recursively
in sorted order, with identities as :func:`folder_identity` describes.

Tensors go to the model in the dtype and on the device of the model's own floating tensors
(float32 for every built-in model), so networks with float32 weights take them as they are.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from facefactor._batching import batch_slices, batches
from facefactor.data.importers import TopologyMismatchError
from facefactor.models.base import Codes, FaceModel

__all__ = [
    "MESH_SUFFIXES",
    "SCAN_HINT",
    "FaceSet",
    "TopologyMismatchError",
    "check_topology",
    "decode_numpy",
    "encode_faces",
    "face_set",
    "folder_identity",
    "is_store",
    "load_face",
    "load_faces",
    "model_dtype",
    "model_device",
    "model_faces",
    "parse_face_spec",
    "store_row",
    "to_model",
]

#: Suffixes of the mesh files read from folders (those :func:`facefactor.io.read_mesh` reads).
MESH_SUFFIXES = (".obj", ".ply", ".off", ".wrl")

#: Faces encoded per model call.
ENCODE_BATCH = 128

#: Name of the optional labels file of a face folder (columns ``path,identity``).
LABELS_FILE = "labels.csv"


# ---------------------------------------------------------------------------------------------
# The model side


def model_dtype(model: FaceModel) -> torch.dtype:
    """The dtype of the model's floating parameters or buffers (float32 if it has none)."""
    for t in list(model.parameters()) + list(model.buffers()):
        if t.is_floating_point():
            return t.dtype
    return torch.float32


def model_device(model: FaceModel) -> torch.device:
    for t in list(model.parameters()) + list(model.buffers()):
        return t.device
    return torch.device("cpu")


def to_model(model: FaceModel, verts: Any) -> Tensor:
    """``verts`` (B, V, 3) (numpy, memmap or tensor) as a tensor in the model's dtype and device."""
    t = torch.as_tensor(np.asarray(verts) if not isinstance(verts, Tensor) else verts)
    return t.to(device=model_device(model), dtype=model_dtype(model))


def model_faces(model: FaceModel) -> np.ndarray | None:
    """(F, 3) int64 triangles of the model's topology, or None if it stores none."""
    try:
        faces = model.faces
    except AttributeError:
        return None
    return faces.detach().cpu().numpy().astype(np.int64)


@torch.no_grad()
def encode_faces(model: FaceModel, verts: Any, batch_size: int = ENCODE_BATCH) -> Codes:
    """Codes of ``verts`` (N, V, 3), encoded ``batch_size`` at a time (memmaps are read per batch).

    Raises:
        ValueError: ``verts`` holds no face.
    """
    n = int(verts.shape[0])
    if n == 0:
        raise ValueError("encode_faces: no faces to encode")
    return Codes.cat(model.encode(to_model(model, block)).detach() for block in batches(verts, batch_size))


def decode_numpy(verts: Tensor) -> np.ndarray:
    """Decoded faces (B, V, 3) as float64 numpy, ready for ``write_mesh``."""
    return verts.detach().cpu().to(torch.float64).numpy()


# ---------------------------------------------------------------------------------------------
# Topology


def check_topology(model: FaceModel, num_vertices: int, faces: np.ndarray | None, where: str) -> None:
    """Raise unless ``num_vertices`` and ``faces`` are the model's topology.

    Args:
        model: the model.
        num_vertices: vertex count of the input.
        faces: (F, 3) int triangles of the input, or None if it has none.
        where: what the input is (a file name, ``STORE#3``), for the message.

    Raises:
        TopologyMismatchError: naming both vertex counts, or the first differing triangle.
    """
    nv = model.num_vertices
    if num_vertices != nv:
        raise TopologyMismatchError(
            f"{where}: {num_vertices} vertices, but model {model.name!r} has {nv} vertices "
            "(a different topology; register the face to the model's template first)")
    mf = model_faces(model)
    if faces is None or mf is None:
        return
    faces = np.asarray(faces, dtype=np.int64)
    if faces.shape != mf.shape:
        raise TopologyMismatchError(
            f"{where}: {num_vertices} vertices as model {model.name!r}, but {len(faces)} faces where "
            f"the model has {len(mf)} (a different topology)")
    diff = np.flatnonzero((faces != mf).any(axis=1))
    if diff.size:
        k = int(diff[0])
        raise TopologyMismatchError(
            f"{where}: {num_vertices} vertices as model {model.name!r}, but different faces ({diff.size} "
            f"of {len(mf)} differ; face {k} is {faces[k].tolist()}, the model's {mf[k].tolist()}): "
            "a different topology")


# ---------------------------------------------------------------------------------------------
# One face


def is_store(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a directory holding a dataset store's ``meta.json``."""
    p = Path(path)
    return p.is_dir() and (p / "meta.json").is_file()


def parse_face_spec(spec: str | os.PathLike) -> tuple[Path, int | str | None]:
    """Split a face argument into ``(path, None)`` for a file, ``(store, index)`` for
    ``STORE#index`` or ``(store, "identity/expression")`` for ``STORE#identity/expression``.

    Raises:
        ValueError: ``STORE#x`` with ``x`` neither an integer nor ``identity/expression``.
        FileNotFoundError: neither an existing file nor ``STORE#...`` of an existing store.
    """
    text = os.fspath(spec)
    path = Path(text)
    if path.is_file():
        return path, None
    if "#" in text:
        store, _, selector = text.rpartition("#")
        sel: int | str
        try:
            sel = int(selector)
        except ValueError:
            ident, slash, expr = selector.partition("/")
            if not slash or not ident or not expr:
                raise ValueError(f"face {text!r}: expected STORE#index (an integer index) or STORE#identity/expression "
                                 f"(e.g. stores/fw#id0003/smile), got {selector!r} after '#'") from None
            sel = selector
        if not Path(store).exists():
            raise FileNotFoundError(f"face {text!r}: no dataset store at {store}")
        if not is_store(store):
            raise ValueError(f"face {text!r}: {store} is not a dataset store (no meta.json)")
        return Path(store), sel
    if path.is_dir():
        raise ValueError(f"face {text!r} is a directory; expected a mesh file or STORE#index")
    raise FileNotFoundError(f"face {text!r}: no such mesh file (nor STORE#index)")


def store_row(store: Any, selector: int | str, where: str) -> int:
    """The sample row of ``selector`` in ``store``: an index (negative counts from the end) or
    ``"identity/expression"`` (the first sample of that identity with that expression).

    Raises:
        ValueError: an index out of range, or no sample with that identity and expression.
    """
    n = len(store)
    if isinstance(selector, str):
        ident, _, expr = selector.partition("/")
        s = store.samples
        hits = np.flatnonzero((np.asarray(s.identity) == ident) & (np.asarray(s.expression) == expr))
        if hits.size:
            return int(hits[0])
        ids, exps = store.identities(), store.expressions()
        if ident not in ids:
            raise ValueError(f"{where}: no identity {ident!r} in {store.path} (it has {len(ids)}: "
                             f"{', '.join(ids[:6])}{', ...' if len(ids) > 6 else ''})")
        if expr not in exps:
            raise ValueError(f"{where}: no expression {expr!r} in {store.path} (it has {len(exps)}: "
                             f"{', '.join(exps[:6])}{', ...' if len(exps) > 6 else ''})")
        raise ValueError(f"{where}: identity {ident!r} has no {expr!r} sample in {store.path}")
    if not -n <= selector < n:
        raise ValueError(f"{where}: sample index {selector} is out of range for the {n} samples of {store.path}")
    return selector % n


#: The hint a face file in another topology gets when scans are not fitted.
SCAN_HINT = ("if it is a raw scan, fit the model to it: --fit on the application commands "
             "(fit_scans=True in load_face), or facefactor fit")


def _fitted_scan(path: Path, model: FaceModel, where: str, on_fit: Callable[[str, Any], None] | None) -> np.ndarray:
    """A face file as the model's face: as it is when in the model's topology, else read as a raw
    scan (:func:`facefactor.io.read_scan`: any mesh or point cloud) and replaced by the model
    fitted to it (:func:`facefactor.apps.fit.fit`, default settings; the fitted face in the
    model's frame, mm)."""
    from facefactor.apps.fit import fit
    from facefactor.io.scan import read_scan

    scan = read_scan(path)
    if scan.is_mesh:
        try:
            check_topology(model, scan.points.shape[0], scan.faces, where)
            return np.asarray(scan.points, dtype=np.float64)
        except TopologyMismatchError:
            pass
    result = fit(model, scan)
    if on_fit is not None:
        on_fit(where, result)
    if result.faces is not None:  # an implicit model: its own surface, not a template face
        raise ValueError(f"{where}: model {model.name!r} is implicit (an SDF), so its fit is a surface of its "
                         "own topology, not a face the application commands take")
    return np.asarray(result.model_vertices, dtype=np.float64)


def load_face(spec: str | os.PathLike, model: FaceModel, _stores: dict[Path, Any] | None = None, *,
              fit_scans: bool = False, on_fit: Callable[[str, Any], None] | None = None) -> np.ndarray:
    """The vertices (V, 3) float64 of a face argument (a mesh file or ``STORE#index``).

    Args:
        spec: the face argument.
        model: the model whose topology the face must have.
        fit_scans: a file not in the model's topology (a mesh of another topology, or a point
            cloud ``.xyz .txt .pts .npy``, or a PLY of points) is a raw scan: the model is fitted
            to it (:func:`facefactor.apps.fit.fit`) and the fitted face, in the model's frame
            (mm), stands in for it. A file in the model's topology is used as it is.
        on_fit: called as ``on_fit(spec, FitResult)`` after each fit.

    Raises:
        FileNotFoundError, ValueError: see :func:`parse_face_spec`; unreadable files
            (:class:`facefactor.io.MeshFormatError`); TopologyMismatchError (without
            ``fit_scans``, with :data:`SCAN_HINT`).
    """
    from facefactor.data import Store
    from facefactor.io import read_mesh
    from facefactor.io.scan import POINT_SUFFIXES

    path, index = parse_face_spec(spec)
    where = os.fspath(spec)
    if index is None:
        if fit_scans:
            return _fitted_scan(path, model, where, on_fit)
        if path.suffix.lower() in POINT_SUFFIXES:
            raise ValueError(f"{where}: a point cloud ({path.suffix}), not a face in the model's topology; "
                             + SCAN_HINT)
        mesh = read_mesh(path)
        try:
            check_topology(model, mesh.n_vertices, mesh.faces, where)
        except TopologyMismatchError as err:
            raise TopologyMismatchError(f"{err}; {SCAN_HINT}") from None
        return mesh.vertices
    stores = {} if _stores is None else _stores
    key = path.resolve()
    if key not in stores:
        stores[key] = Store.open(path)
    store = stores[key]
    check_topology(model, store.num_vertices, store.faces, where)
    return np.asarray(store.vertices[store_row(store, index, where)], dtype=np.float64)


def load_faces(specs: Sequence[str | os.PathLike], model: FaceModel, *, fit_scans: bool = False,
               on_fit: Callable[[str, Any], None] | None = None) -> np.ndarray:
    """Vertices (B, V, 3) float64 of several face arguments (each store opened once; ``fit_scans``
    and ``on_fit`` as :func:`load_face`)."""
    stores: dict[Path, Any] = {}
    if not specs:
        raise ValueError("no faces given")
    return np.stack([load_face(s, model, stores, fit_scans=fit_scans, on_fit=on_fit) for s in specs])


# ---------------------------------------------------------------------------------------------
# Sets of faces: a store or a folder


def folder_identity(relative: Path) -> str:
    """The identity of a mesh file of a folder, from its path relative to the folder.

    - In a subfolder: the first subfolder's name (``DIR/id03/smile.obj`` -> ``id03``).
    - At the top level: the file name's stem up to its first underscore
      (``DIR/id03_smile.obj`` -> ``id03``; ``DIR/id03.obj`` -> ``id03``).

    A ``labels.csv`` in the folder (columns ``path,identity``, paths relative to the folder) takes
    precedence over these rules for the files it lists (see :func:`face_set`).
    """
    if len(relative.parts) > 1:
        return relative.parts[0]
    return relative.stem.split("_", 1)[0]


def _read_labels(path: Path) -> dict[str, str]:
    labels: dict[str, str] = {}
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is None or not {"path", "identity"} <= set(reader.fieldnames):
            raise ValueError(f"{path}: expected a CSV with columns path,identity, got {reader.fieldnames}")
        for line, row in enumerate(reader, start=2):
            rel, ident = (row.get("path") or "").strip(), (row.get("identity") or "").strip()
            if not rel or not ident:
                raise ValueError(f"{path}:{line}: empty path or identity")
            key = Path(rel).as_posix()
            if key in labels:
                raise ValueError(f"{path}:{line}: {rel!r} is listed twice")
            labels[key] = ident
    return labels


@dataclass
class FaceSet:
    """Faces of a store or a folder, with an identity label each.

    Attributes:
        source: the store or folder.
        names: (N,) a name per face: ``STORE#index`` or the path relative to the folder.
        identity: (N,) str identity labels.
        is_neutral: (N,) bool (a store's ``is_neutral``; all False for a folder).
        is_store: whether ``source`` is a dataset store.
        indices: (N,) int64 sample indices into the store (None for a folder).
    """

    source: Path
    names: np.ndarray
    identity: np.ndarray
    is_neutral: np.ndarray
    is_store: bool
    indices: np.ndarray | None = None
    _store: Any = None
    _files: list[Path] | None = None

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, rows: Any) -> "FaceSet":
        """The faces ``rows`` (positions in this set)."""
        rows = np.asarray(rows, dtype=np.int64)
        return FaceSet(self.source, self.names[rows], self.identity[rows], self.is_neutral[rows],
                       self.is_store, None if self.indices is None else self.indices[rows], self._store,
                       None if self._files is None else [self._files[r] for r in rows])

    def batches(self, model: FaceModel, batch_size: int = ENCODE_BATCH) -> Iterator[np.ndarray]:
        """Vertices in blocks (b, V, 3), in order; files are read (and checked) a block at a time."""
        from facefactor.io import read_mesh

        for sl in batch_slices(len(self), batch_size):
            if self.is_store:
                yield np.asarray(self._store.vertices[self.indices[sl]])
            else:
                block = []
                for f, name in zip(self._files[sl], self.names[sl]):
                    mesh = read_mesh(f)
                    check_topology(model, mesh.n_vertices, mesh.faces, str(self.source / name))
                    block.append(mesh.vertices)
                yield np.stack(block)

    @torch.no_grad()
    def encode(self, model: FaceModel, batch_size: int = ENCODE_BATCH) -> Codes:
        """Codes of every face (N rows)."""
        if len(self) == 0:
            raise ValueError(f"{self.source}: no faces to encode")
        return Codes.cat(model.encode(to_model(model, b)).detach() for b in self.batches(model, batch_size))


def face_set(source: str | os.PathLike, model: FaceModel | None = None,
             indices: Any = None) -> FaceSet:
    """The faces of a dataset store or of a folder of mesh files.

    Args:
        source: a store directory (it has ``meta.json``) or a folder searched recursively for
            ``.obj .ply .off .wrl`` files (sorted by relative path). Identities of folder files:
            ``labels.csv`` where it lists them, else :func:`folder_identity`.
        model: if given, a store's topology is checked against it now (a folder's files are
            checked as they are read).
        indices: for a store, the sample indices to take (all by default).

    Raises:
        FileNotFoundError: ``source`` does not exist; ValueError: a folder without mesh files,
            a bad labels file; TopologyMismatchError.
    """
    from facefactor.data import Store

    src = Path(source)
    if not src.exists():
        raise FileNotFoundError(f"no dataset store or mesh folder at {src}")
    if is_store(src):
        store = Store.open(src)
        if model is not None:
            check_topology(model, store.num_vertices, store.faces, f"store {src}")
        idx = np.arange(len(store), dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
        names = np.array([f"{src}#{i}" for i in idx], dtype=object)
        return FaceSet(src, names, np.asarray(store.samples.identity)[idx].astype(str),
                       np.asarray(store.samples.is_neutral, dtype=bool)[idx], True, idx, store, None)
    if not src.is_dir():
        raise ValueError(f"{src} is neither a dataset store nor a folder of mesh files")
    if indices is not None:
        raise ValueError(f"{src}: sample indices apply to a store, not a folder")
    files = sorted((p for p in src.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES),
                   key=lambda p: p.relative_to(src).as_posix())
    if not files:
        raise ValueError(f"{src}: no mesh files ({' '.join(MESH_SUFFIXES)}) in this folder")
    labels = _read_labels(src / LABELS_FILE) if (src / LABELS_FILE).is_file() else {}
    rel = [f.relative_to(src) for f in files]
    names = np.array([r.as_posix() for r in rel], dtype=object)
    unknown = sorted(set(labels) - set(names))
    if unknown:
        raise ValueError(f"{src / LABELS_FILE}: lists {unknown[0]!r}, which is not a mesh file of {src}")
    identity = np.array([labels.get(n, folder_identity(r)) for n, r in zip(names, rel)], dtype=str)
    return FaceSet(src, names, identity, np.zeros(len(files), dtype=bool), False, None, None, files)
