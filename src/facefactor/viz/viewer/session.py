"""What the browser viewer computes, apart from HTTP: runs, stores, uploads and edited faces.

:class:`ViewerApp` holds the models of the runs it was given, the dataset stores, the faces
uploaded so far (in memory, at most ``max_uploads``) and the principal directions of each code of
each run (computed once, at start). Every operation is a library call of :mod:`facefactor.apps`:

- faces from a store go through :func:`facefactor.apps.inputs.load_face` (``STORE#index``), uploads
  through :func:`facefactor.io.read_mesh` and :func:`facefactor.apps.inputs.check_topology`, the
  strict readers and topology check of the CLI;
- the principal directions are :func:`facefactor.apps.edit.run_code_statistics` (the run's training
  samples; else the first store of the viewer in the model's topology), a slider's move is
  :func:`facefactor.apps.edit.edit_codes`;
- the expression of a second face is :func:`facefactor.apps.transfer.transfer_codes`, the intensity
  :func:`facefactor.apps.controls.scale_expression`.

The client names runs, stores and uploads by number or token only, never by path: nothing outside
the runs and stores given at start can be reached.

A computed view (:meth:`ViewerApp.compute`), for a face ``x`` (V, 3):

1. ``codes = encode(x)``; with a second face ``y``: ``codes = transfer_codes(codes, encode(y))``;
2. with intensity ``s != 1``: ``codes = scale_expression(codes, s)``;
3. each slider ``(factor, k, a)`` with ``a != 0``: ``codes = edit_codes(codes, factor, stats, k, a)``
   (the code moves ``a`` standard deviations along its ``pc{k}``);
4. meshes: ``input = x``, ``reconstruction = decode(encode(x))``, ``edited = decode(codes)`` and, for
   models that disentangle, ``identity = identity_mesh(codes)``, ``expression =
   expression_mesh(codes)``; the heatmaps are ``|reconstruction - x|`` and ``|edited - x|`` per
   vertex (mm), one colour scale (jet, from 0 to a rounded maximum of both).
"""

from __future__ import annotations

import math
import os
import re
import secrets
import tempfile
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from facefactor.models.base import CapabilityError, FaceModel

__all__ = ["ViewerApp", "ViewerRun", "ViewerStore", "UPLOAD_SUFFIXES", "DEFAULT_MAX_UPLOAD_BYTES"]

#: Suffixes an upload may have (read with the project's strict readers).
UPLOAD_SUFFIXES = (".obj", ".ply")
#: Default cap on one upload (20 MiB: an OBJ of a 26k-vertex ICT face is about 2 MB).
DEFAULT_MAX_UPLOAD_BYTES = 20 * 1024 * 1024
#: Slider range, in standard deviations of the codes along a direction.
SLIDER_RANGE = 3.0
_SKIN = (0.80, 0.74, 0.68)


@dataclass
class ViewerStore:
    """A dataset store the viewer offers faces from."""

    id: int
    name: str
    path: Path
    store: Any


@dataclass
class ViewerRun:
    """A run the viewer shows: its model, code factors and their principal directions.

    Attributes:
        stats: factor -> :class:`facefactor.apps.edit.CodeStatistics`, for the factors that have them.
        why_no_stats: factor -> the reason a factor has no sliders.
        stores: ids of the viewer's stores in this model's topology.
    """

    id: int
    name: str
    path: Path
    model: FaceModel
    factors: list[str]
    stats: dict[str, Any] = field(default_factory=dict)
    why_no_stats: dict[str, str] = field(default_factory=dict)
    stores: list[int] = field(default_factory=list)


@dataclass
class _Upload:
    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64


def _display_name(name: str) -> str:
    """The last path component of an upload's name, printable, at most 80 characters."""
    base = re.split(r"[\\/]", str(name))[-1]
    base = "".join(c if c.isprintable() else "?" for c in base).strip() or "upload"
    return base[:80]


def _nice_max(value: float) -> float:
    """``value`` rounded up to two significant digits (1.0 for zero or non-finite)."""
    if not math.isfinite(value) or value <= 0:
        return 1.0
    e = 10 ** math.floor(math.log10(value) - 1)
    return float(math.ceil(value / e) * e)


def _int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what}: expected an integer, got {value!r}")
    return int(value)


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{what}: expected a finite number, got {value!r}")
    return v


class ViewerApp:
    """The viewer's state and computations (see the module docstring).

    Args:
        runs: run directories (each holds a saved model; ``config.json`` names its training store).
        stores: dataset stores to offer faces from.
        max_upload_bytes: the cap on one uploaded file.
        n_directions: sliders per code (the first principal directions, at most as many as there are).
        max_uploads: uploads kept in memory (the oldest are forgotten first).

    Raises:
        ValueError: no run; FileNotFoundError: a run or store that is not there.
    """

    def __init__(self, runs: Sequence[str | os.PathLike], stores: Sequence[str | os.PathLike] = (), *,
                 max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, n_directions: int = 5,
                 max_uploads: int = 32, progress: Any = None, lazy: bool = False):
        from facefactor.apps.inputs import check_topology
        from facefactor.data import Store
        from facefactor.models import load_model

        if not runs:
            raise ValueError("viewer: give at least one run")
        if int(max_upload_bytes) < 1:
            raise ValueError(f"viewer: max_upload_bytes must be positive, got {max_upload_bytes}")
        if int(n_directions) < 1:
            raise ValueError(f"viewer: n_directions must be positive, got {n_directions}")
        self.max_upload_bytes = int(max_upload_bytes)
        self.n_directions = int(n_directions)
        self.max_uploads = int(max_uploads)
        self._lock = threading.Lock()
        self._uploads: OrderedDict[str, _Upload] = OrderedDict()
        self._store_cache: dict[Path, Any] = {}
        say = progress or (lambda msg: None)
        # The principal directions of the sliders come from encoding a store's faces (minutes for a
        # large store): with ``lazy`` they are computed in a background thread after the server
        # is up; ``info()["loading"]`` says how far it is and the page shows it.
        self.loading: dict[str, Any] = {"done": 0, "total": 0, "text": ""}
        self._stats_thread: threading.Thread | None = None

        self.stores: list[ViewerStore] = []
        names = _unique_names(stores)
        for k, (path, name) in enumerate(zip(stores, names)):
            p = Path(path)
            if not p.exists():
                raise FileNotFoundError(f"viewer: no dataset store at {p}")
            st = Store.open(p)
            self._store_cache[p.resolve()] = st
            self.stores.append(ViewerStore(k, name, p, st))

        self.runs: list[ViewerRun] = []
        for k, (path, name) in enumerate(zip(runs, _unique_names(runs))):
            p = Path(path)
            if not p.exists():
                raise FileNotFoundError(f"viewer: no run directory at {p}")
            model = load_model(p)
            run = ViewerRun(k, name, p, model, _factors(model))
            for s in self.stores:
                try:
                    check_topology(model, s.store.num_vertices, s.store.faces, f"store {s.path}")
                except ValueError:
                    continue
                run.stores.append(s.id)
            self.runs.append(run)
        self.loading["total"] = sum(len(r.factors) for r in self.runs)  # one step per code of each run
        if lazy:
            self._stats_thread = threading.Thread(target=self._fit_all, args=(say,), daemon=True,
                                                  name="facefactor-viewer-stats")
            self._stats_thread.start()
        else:
            self._fit_all(say)

    def _fit_all(self, say: Any) -> None:
        for run in self.runs:
            say(f"run {run.name}: {run.model.name}, codes {', '.join(run.factors)}; computing principal directions")
            try:
                self._fit_statistics(run)
            except Exception as err:  # noqa: BLE001 - a background thread: keep the reason for the page
                for f in run.factors:
                    if f not in run.stats:
                        run.why_no_stats.setdefault(f, f"computing the directions failed: {err}")
                self.loading["done"] = sum(len(r.factors) for r in self.runs[: run.id + 1])
        self.loading["text"] = ""

    @property
    def ready(self) -> bool:
        """Whether every run's principal directions are computed."""
        return self.loading["done"] >= self.loading["total"]

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait for the background computation (``lazy``) to end; returns :attr:`ready`."""
        if self._stats_thread is not None:
            self._stats_thread.join(timeout)
        return self.ready

    # -- set-up ----------------------------------------------------------------------------------
    def _fit_statistics(self, run: ViewerRun) -> None:
        for factor in run.factors:
            self.loading["text"] = f"run {run.name}: {factor} code"
            try:
                self._fit_factor(run, factor)
            finally:
                self.loading["done"] += 1

    def _fit_factor(self, run: ViewerRun, factor: str) -> None:
        from facefactor.apps.edit import run_code_statistics

        errors = []
        try:
            run.stats[factor] = run_code_statistics(run.model, factor, run_dir=run.path)
            return
        except (ValueError, OSError) as err:
            errors.append(str(err))
        for sid in run.stores:
            try:
                run.stats[factor] = run_code_statistics(run.model, factor, source=self.stores[sid].path)
                return
            except (ValueError, OSError) as err:
                errors.append(str(err))
        run.why_no_stats[factor] = errors[-1] if errors else "no faces to take the directions from"

    # -- what the page asks first ----------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """The runs, their codes and sliders, and the stores, as JSON-able data."""
        from facefactor.apps.controls import supports_intensity
        from facefactor.viz.render import colormap

        runs = []
        for r in self.runs:
            factors = []
            for f in r.factors:
                st = r.stats.get(f)
                n = 0 if st is None else min(self.n_directions, st.num_directions)
                factors.append({"name": f, "directions": n,
                                "std": [] if st is None else [float(s) for s in st.std[:n]],
                                "source": "" if st is None else st.source,
                                "why": r.why_no_stats.get(f, "")})
            runs.append({"id": r.id, "name": r.name, "method": r.model.name,
                         "capabilities": sorted(r.model.capabilities), "num_vertices": r.model.num_vertices,
                         "factors": factors, "stores": r.stores,
                         "transfer": r.model.supports("disentangle"),
                         "intensity": supports_intensity(r.model),
                         "disentangle": r.model.supports("disentangle")})
        stores = [{"id": s.id, "name": s.name, "samples": len(s.store), "num_vertices": s.store.num_vertices}
                  for s in self.stores]
        bar = colormap(np.linspace(0.0, 1.0, 11), "jet", vmin=0.0, vmax=1.0)
        return {"runs": runs, "stores": stores, "max_upload_bytes": self.max_upload_bytes,
                "ready": self.ready, "loading": dict(self.loading),
                "slider_range": SLIDER_RANGE, "colorbar": np.round(255 * bar).astype(int).tolist()}

    def run(self, run_id: Any) -> ViewerRun:
        """The run of id ``run_id``.

        Raises:
            ValueError: not an integer id of a run.
        """
        k = _int(run_id, "run")
        if not 0 <= k < len(self.runs):
            raise ValueError(f"run: no run {k} (the viewer has {len(self.runs)})")
        return self.runs[k]

    def topology(self, run_id: Any) -> np.ndarray:
        """(F, 3) int64 triangles of a run's model."""
        from facefactor.apps.inputs import model_faces

        faces = model_faces(self.run(run_id).model)
        if faces is None:
            raise ValueError(f"run {run_id}: the model stores no mesh topology")
        return faces

    # -- faces -----------------------------------------------------------------------------------
    def add_upload(self, run_id: Any, name: str, data: bytes) -> dict[str, Any]:
        """Read an uploaded mesh file and keep its vertices under a new token.

        Args:
            run_id: the run whose topology the face must have.
            name: the file's name as the user gave it (only its suffix and last component are used).
            data: the file's bytes.

        Returns:
            ``{"token", "name", "vertices"}``.

        Raises:
            ValueError: over the size cap, a suffix other than .obj / .ply, a malformed file
                (the reader's message, with the file's name), another topology (naming both
                vertex counts).
        """
        from facefactor.apps.inputs import check_topology
        from facefactor.io import MeshFormatError, read_mesh

        run = self.run(run_id)
        shown = _display_name(name)
        if len(data) > self.max_upload_bytes:
            raise ValueError(f"{shown}: {len(data)} bytes, over the upload cap of {self.max_upload_bytes} "
                             "bytes (facefactor serve --max-upload-mb)")
        suffix = Path(shown).suffix.lower()
        if suffix not in UPLOAD_SUFFIXES:
            raise ValueError(f"{shown}: expected an .obj or .ply mesh file, got suffix {suffix or '(none)'!r}")
        with tempfile.TemporaryDirectory(prefix="facefactor-upload-") as tmp:
            path = Path(tmp) / f"upload{suffix}"
            path.write_bytes(data)
            try:
                mesh = read_mesh(path, max_bytes=self.max_upload_bytes)
            except MeshFormatError as err:
                where = shown if err.line is None else f"{shown}:{err.line}"
                raise ValueError(f"{where}: {err.reason}") from None
        check_topology(run.model, mesh.n_vertices, mesh.faces, shown)
        token = secrets.token_hex(8)
        with self._lock:
            self._uploads[token] = _Upload(shown, np.asarray(mesh.vertices, np.float64),
                                           np.asarray(mesh.faces, np.int64))
            while len(self._uploads) > self.max_uploads:
                self._uploads.popitem(last=False)
        return {"token": token, "name": shown, "vertices": int(mesh.n_vertices)}

    def face(self, run: ViewerRun, ref: Any, what: str = "face") -> tuple[np.ndarray, str]:
        """The vertices (V, 3) float64 and a name of a face reference.

        Args:
            run: the run whose topology the face must have.
            ref: ``{"store": id, "index": i}`` (a store sample, negative counting from the end, or
                ``"identity/expression"`` by name) or
                ``{"upload": token}``.
            what: what the face is, for messages.

        Raises:
            ValueError: a malformed reference, an unknown store or upload, an index out of range,
                another topology.
        """
        from facefactor.apps.inputs import check_topology, load_face

        if not isinstance(ref, dict):
            raise ValueError(f"{what}: expected {{'store': id, 'index': i}} or {{'upload': token}}, got {ref!r}")
        if "upload" in ref:
            with self._lock:
                up = self._uploads.get(str(ref["upload"]))
            if up is None:
                raise ValueError(f"{what}: unknown upload (uploads are kept while the viewer runs, at most "
                                 f"{self.max_uploads}); upload the file again")
            check_topology(run.model, len(up.vertices), up.faces, up.name)
            return up.vertices, up.name
        sid = _int(ref.get("store"), f"{what}: store")
        if not 0 <= sid < len(self.stores):
            raise ValueError(f"{what}: no store {sid} (the viewer has {len(self.stores)})")
        s = self.stores[sid]
        raw = ref.get("index")
        if isinstance(raw, str) and "/" in raw:  # by name: "identity/expression"
            from facefactor.apps.inputs import store_row

            i = store_row(s.store, raw.strip(), f"{what} {s.name}#{raw.strip()}")
            verts = load_face(f"{os.fspath(s.path)}#{i}", run.model, self._store_cache)
        else:
            index = _int(raw.strip() if isinstance(raw, str) else raw, f"{what}: index")
            verts = load_face(f"{os.fspath(s.path)}#{index}", run.model, self._store_cache)
            i = index % len(s.store) if len(s.store) else index
        st = s.store.samples
        return verts, f"{s.name}#{i} ({st.identity[i]}, {st.expression[i]})"

    # -- the view --------------------------------------------------------------------------------
    @torch.no_grad()
    def compute(self, request: dict[str, Any]) -> dict[str, Any]:
        """The meshes and heatmaps of a view (see the module docstring).

        Args:
            request: ``{"run": id, "face": ref, "expression": ref | None, "intensity": float = 1,
                "edits": {factor: [amount of pc1, amount of pc2, ...]}}`` (amounts in standard
                deviations; refs as :meth:`face`).

        Returns:
            ``{"meshes": {name: (V, 3) float64}, "colors": {"reconstruction", "edited": (V, 3)
            uint8}, "error": (V,), "change": (V,), "vmax", "face", "expression", "summary"}``.

        Raises:
            ValueError / CapabilityError: a bad request, or one the model cannot do (transfer or
            intensity without an expression code, a factor it does not have).
        """
        from facefactor.apps.controls import scale_expression
        from facefactor.apps.edit import edit_codes
        from facefactor.apps.inputs import decode_numpy, to_model
        from facefactor.apps.transfer import transfer_codes
        from facefactor.viz.render import colormap

        if not isinstance(request, dict):
            raise ValueError(f"compute: expected a JSON object, got {type(request).__name__}")
        run = self.run(request.get("run"))
        model = run.model
        x, face_name = self.face(run, request.get("face"), "face")
        with self._lock:
            codes = model.encode(to_model(model, x[None]))
            recon = decode_numpy(model.decode(codes))[0]
            expr_name = None
            if request.get("expression") is not None:
                if not model.supports("disentangle"):
                    raise CapabilityError(f"model {model.name!r} does not disentangle identity from expression, "
                                          "so it cannot take the expression of another face")
                y, expr_name = self.face(run, request["expression"], "expression face")
                codes = transfer_codes(model, codes, model.encode(to_model(model, y[None])))
            intensity = _number(request.get("intensity", 1.0), "intensity")
            if intensity != 1.0:
                codes = scale_expression(model, codes, intensity)
            edits = request.get("edits") or {}
            if not isinstance(edits, dict):
                raise ValueError(f"edits: expected {{factor: [amounts]}}, got {edits!r}")
            for factor, amounts in edits.items():
                if factor not in run.factors:
                    raise CapabilityError(f"model {model.name!r} has no {factor!r} code; its codes: "
                                          f"{', '.join(run.factors)}")
                if not isinstance(amounts, list):
                    raise ValueError(f"edits of {factor}: expected a list of amounts, got {amounts!r}")
                values = [_number(a, f"edits of {factor}, pc{k}") for k, a in enumerate(amounts, 1)]
                if not any(values):
                    continue
                stats = run.stats.get(factor)
                if stats is None:
                    raise ValueError(f"{factor}: no principal directions ({run.why_no_stats.get(factor, '')})")
                offered = min(self.n_directions, stats.num_directions)
                if len(values) > offered:
                    raise ValueError(f"edits of {factor}: {len(values)} amounts, but the viewer offers "
                                     f"{offered} principal directions of the {factor} code")
                for k, a in enumerate(values, 1):
                    if a != 0.0:
                        codes = edit_codes(codes, factor, stats, k, a)
            meshes = {"input": np.asarray(x, np.float64), "reconstruction": recon,
                      "edited": decode_numpy(model.decode(codes))[0]}
            if model.supports("disentangle"):
                meshes["identity"] = decode_numpy(model.identity_mesh(codes))[0]
                meshes["expression"] = decode_numpy(model.expression_mesh(codes))[0]
        error = np.linalg.norm(recon - x, axis=1)
        change = np.linalg.norm(meshes["edited"] - x, axis=1)
        # Each heatmap on its own scale (an edit of 10 mm beside a 0.3 mm reconstruction error would
        # leave the reconstruction one dark blue); "vmax" is the larger, for older pages.
        vmax_rec = _nice_max(float(error.max(initial=0.0)))
        vmax_edit = _nice_max(float(change.max(initial=0.0)))
        vmax = max(vmax_rec, vmax_edit)

        def rgb(v: np.ndarray, top: float) -> np.ndarray:
            return np.round(255 * colormap(v, "jet", vmin=0.0, vmax=top)).astype(np.uint8)

        summary = {"e_avd": float(error.mean()), "e_max": float(error.max(initial=0.0)),
                   "change_mean": float(change.mean()), "change_max": float(change.max(initial=0.0)),
                   "vmax_reconstruction": vmax_rec, "vmax_edited": vmax_edit}
        return {"meshes": meshes, "colors": {"reconstruction": rgb(error, vmax_rec), "edited": rgb(change, vmax_edit)},
                "error": error, "change": change, "vmax": vmax, "face": face_name, "expression": expr_name,
                "summary": summary}

    def download(self, request: dict[str, Any]) -> tuple[str, bytes]:
        """``(file name, OBJ bytes)`` of the edited mesh of a view (written by :func:`facefactor.io.write_mesh`)."""
        from facefactor.io import write_mesh

        result = self.compute(request)
        run = self.run(request.get("run"))
        faces = self.topology(run.id)
        with tempfile.TemporaryDirectory(prefix="facefactor-download-") as tmp:
            path = write_mesh(Path(tmp) / "face.obj", result["meshes"]["edited"], faces)
            data = path.read_bytes()
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{run.name}_{result['face']}").strip("_.")[:80] or "face"
        return f"{stem}.obj", data


def _unique_names(paths: Sequence[str | os.PathLike]) -> list[str]:
    names = [Path(p).name or os.fspath(p) for p in paths]
    if len(set(names)) < len(names):
        names = [os.fspath(p) for p in paths]
    return names


@torch.no_grad()
def _factors(model: FaceModel) -> list[str]:
    """The code factors of a model (identity, expression, latent, parts), from the codes of its mean face."""
    from facefactor.apps.factors import factor_names
    from facefactor.apps.inputs import to_model

    probe = torch.zeros(1, model.num_vertices, 3)
    mean = getattr(model, "mean", None)
    if isinstance(mean, torch.Tensor) and tuple(mean.shape[-2:]) == (model.num_vertices, 3):
        probe = mean.reshape(1, model.num_vertices, 3)
    return factor_names(model.encode(to_model(model, probe)))
