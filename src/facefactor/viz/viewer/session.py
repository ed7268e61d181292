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

Raw scans. A file uploaded as a scan (the page's own file input; ``scan=True``) that is not a face
in the run's topology (a mesh of another topology, or a point cloud ``.xyz .txt .pts .npy``, or a
PLY of points; :func:`facefactor.io.read_scan`) is fitted: the run's model is fitted to it with
:func:`facefactor.apps.fit.fit` (default settings, no landmarks, the scale estimated) in the
viewer's one fitting thread, at most ``max_fit_queue``
scans waiting (more: :class:`ViewerBusy`, the server's 503), each within ``fit_timeout`` seconds;
:meth:`ViewerApp.fit_status` says how far it is (the page polls it). Once fitted, the scan stands
as a face whose codes are the fitted ones: the view starts from them (``codes = fitted``, not
``encode``), so the sliders, the intensity and the transfer edit the fitted face, and a fitted
scan may lend its expression. Its meshes are ``fitted`` (the fitted face, in the model's frame)
in place of ``input`` and ``reconstruction``, and the scan's points (at most
``MAX_SCAN_POINTS``, moved into the model's frame by the fitted similarity) come with their
distances to the fitted surface (mm); the summary holds the fit's (mean residual mm, ...).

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
import queue
import re
import secrets
import tempfile
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from facefactor.models.base import CapabilityError, FaceModel

__all__ = ["ViewerApp", "ViewerBusy", "ViewerRun", "ViewerStore", "UPLOAD_SUFFIXES", "FACE_SUFFIXES",
           "DEFAULT_MAX_UPLOAD_BYTES", "DEFAULT_FIT_TIMEOUT", "MAX_SCAN_POINTS"]

#: Suffixes of an uploaded face in the model's topology (read with the project's strict readers).
FACE_SUFFIXES = (".obj", ".ply")
#: Suffixes an upload may have: faces, and raw scans (meshes of any topology, point clouds).
UPLOAD_SUFFIXES = (".obj", ".ply", ".off", ".wrl", ".xyz", ".txt", ".pts", ".npy")
#: Default limit on one scan's fit, seconds (the linear and bilinear models take a few).
DEFAULT_FIT_TIMEOUT = 120.0
#: Scan points sent to the page at most (a random subset; the residuals are the fit's).
MAX_SCAN_POINTS = 20000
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


class ViewerBusy(Exception):
    """The viewer cannot take more work now (the server answers 503)."""


@dataclass
class _Upload:
    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    codes: Any = None  # a fitted scan's codes (batch of one); None for a face
    run_id: int = -1  # the run a scan was fitted with
    scan_points: np.ndarray | None = None  # (P, 3) float64, model frame
    residuals: np.ndarray | None = None  # (P,) mm
    fit_summary: dict[str, Any] | None = None


@dataclass
class _FitJob:
    """A scan waiting for, or being, fitted."""

    token: str
    name: str
    run_id: int
    scan: Any  # facefactor.io.scan.Scan
    submitted: float
    state: str = "queued"  # queued, running, done, failed
    done: int = 0
    total: int = 0
    started: float = 0.0
    ended: float = 0.0
    error: str = ""
    finished: threading.Event = field(default_factory=threading.Event)

    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        out: dict[str, Any] = {"token": self.token, "name": self.name, "state": self.state,
                               "iteration": self.done, "iterations": self.total,
                               "waited_s": round((self.started or now) - self.submitted, 3),
                               "elapsed_s": round(((self.ended or now) - self.started) if self.started else 0.0, 3)}
        if self.error:
            out["error"] = self.error
        return out


class _FitTimeout(Exception):
    pass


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
                 max_uploads: int = 32, progress: Any = None, lazy: bool = False,
                 fit_timeout: float = DEFAULT_FIT_TIMEOUT, max_fit_queue: int = 4):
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
        if not (math.isfinite(float(fit_timeout)) and fit_timeout > 0) or int(max_fit_queue) < 1:
            raise ValueError(f"viewer: fit_timeout and max_fit_queue must be positive, got {fit_timeout} "
                             f"and {max_fit_queue}")
        self.fit_timeout = float(fit_timeout)
        self._fit_queue: queue.Queue = queue.Queue(maxsize=int(max_fit_queue))
        self._fits: OrderedDict[str, _FitJob] = OrderedDict()
        self._fit_thread: threading.Thread | None = None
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
                "upload_suffixes": list(UPLOAD_SUFFIXES), "fit_timeout": self.fit_timeout,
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
    def add_upload(self, run_id: Any, name: str, data: bytes, scan: bool = False) -> dict[str, Any]:
        """Read an uploaded file: a face in the run's topology is kept under a new token; with
        ``scan``, any other mesh or a point cloud is a raw scan, queued to be fitted (see the
        module docstring).

        Args:
            run_id: the run whose topology the face must have, or whose model a scan is fitted with.
            name: the file's name as the user gave it (only its suffix and last component are used).
            data: the file's bytes.
            scan: the file may be a raw scan (the page's scan upload; ``/api/upload?...&scan=1``).

        Returns:
            ``{"token", "name", "kind": "face", "vertices"}`` or ``{"token", "name", "kind": "scan",
            "points", "fit": fit_status}``.

        Raises:
            ValueError: over the size cap, a suffix not in :data:`FACE_SUFFIXES` (with ``scan``:
                :data:`UPLOAD_SUFFIXES`), a malformed file (the reader's message, with the file's
                name), another topology without ``scan`` (naming both vertex counts), a scan the
                run's model cannot be fitted to (no prior to sample, no template surface, implicit).
            ViewerBusy: ``max_fit_queue`` scans are waiting already.
        """
        from facefactor.apps.fit import as_scan, is_implicit
        from facefactor.apps.inputs import check_topology, model_faces
        from facefactor.io import MeshFormatError, read_mesh
        from facefactor.io.scan import Scan, read_scan

        run = self.run(run_id)
        shown = _display_name(name)
        if len(data) > self.max_upload_bytes:
            raise ValueError(f"{shown}: {len(data)} bytes, over the upload cap of {self.max_upload_bytes} "
                             "bytes (facefactor serve --max-upload-mb)")
        suffix = Path(shown).suffix.lower()
        if scan and suffix not in UPLOAD_SUFFIXES:
            raise ValueError(f"{shown}: expected a scan file, a mesh or a point cloud "
                             f"({', '.join(UPLOAD_SUFFIXES)}), got suffix {suffix or '(none)'!r}")
        if not scan and suffix not in FACE_SUFFIXES:
            hint = "; upload a point cloud as a raw scan" if suffix in UPLOAD_SUFFIXES else ""
            raise ValueError(f"{shown}: expected an .obj or .ply mesh file, got suffix {suffix or '(none)'!r}{hint}")
        with tempfile.TemporaryDirectory(prefix="facefactor-upload-") as tmp:
            path = Path(tmp) / f"upload{suffix}"
            path.write_bytes(data)
            mesh = points = None
            try:
                if suffix in FACE_SUFFIXES:
                    try:
                        mesh = read_mesh(path, max_bytes=self.max_upload_bytes)
                    except MeshFormatError as err:
                        if not (scan and suffix == ".ply" and "no faces" in err.reason):
                            raise
                if mesh is None:  # a point cloud, or a mesh in a format a face is never uploaded in
                    points = read_scan(path)
            except MeshFormatError as err:
                where = shown if err.line is None else f"{shown}:{err.line}"
                raise ValueError(f"{where}: {err.reason}") from None
        if mesh is not None:
            try:
                check_topology(run.model, mesh.n_vertices, mesh.faces, shown)
            except ValueError as err:
                if not scan:
                    raise type(err)(f"{err}; or upload it as a raw scan to fit the model to it") from None
                points = Scan(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
            else:
                token = secrets.token_hex(8)
                self._keep(token, _Upload(shown, np.asarray(mesh.vertices, np.float64),
                                          np.asarray(mesh.faces, np.int64)))
                return {"token": token, "name": shown, "kind": "face", "vertices": int(mesh.n_vertices)}
        elif points is not None and points.is_mesh:
            try:  # a mesh in another format that is in the model's topology after all
                check_topology(run.model, points.points.shape[0], points.faces, shown)
            except ValueError:
                pass
            else:
                token = secrets.token_hex(8)
                self._keep(token, _Upload(shown, points.points, points.faces))
                return {"token": token, "name": shown, "kind": "face", "vertices": int(points.points.shape[0])}
        scan_obj = points
        model = run.model
        why = ("it is implicit (an SDF): fit it with facefactor fit" if is_implicit(model) else
               "it cannot sample, so it has no prior to fit against" if not model.supports("sample") else
               "it stores no template surface" if model_faces(model) is None else "")
        if why:
            kind = "a mesh of another topology" if scan_obj.is_mesh else "a point cloud"
            raise ValueError(f"{shown}: a raw scan ({kind}, not the {model.num_vertices}-vertex topology of run "
                             f"{run.name}), and run "
                             f"{run.name}'s model {model.name!r} cannot be fitted to it here: {why}")
        try:
            as_scan(scan_obj.points)  # enough points, all finite
        except ValueError as err:
            raise ValueError(f"{shown}: {err}") from None
        token = secrets.token_hex(8)
        job = _FitJob(token, shown, run.id, scan_obj, time.monotonic())
        try:
            self._fit_queue.put_nowait(job)
        except queue.Full:
            raise ViewerBusy(f"{shown}: the viewer is fitting {self._fit_queue.qsize()} scans already; "
                             "upload it again in a while") from None
        with self._lock:
            self._fits[token] = job
            while len(self._fits) > self.max_uploads:
                old = next(iter(self._fits))
                if self._fits[old].state in ("queued", "running"):
                    break
                self._fits.popitem(last=False)
            if self._fit_thread is None:
                self._fit_thread = threading.Thread(target=self._fit_loop, daemon=True, name="facefactor-viewer-fit")
                self._fit_thread.start()
        return {"token": token, "name": shown, "kind": "scan", "points": int(scan_obj.points.shape[0]),
                "fit": job.status()}

    def _keep(self, token: str, upload: _Upload) -> None:
        with self._lock:
            self._uploads[token] = upload
            while len(self._uploads) > self.max_uploads:
                self._uploads.popitem(last=False)

    def _fit_loop(self) -> None:
        """The fitting thread: one scan at a time, in the order they came."""
        while True:
            job = self._fit_queue.get()
            try:
                self._fit_one(job)
            except Exception as err:  # noqa: BLE001 - a thread: the page gets the reason
                job.state, job.error = "failed", f"fitting {job.name} failed: {type(err).__name__}: {err}"
            finally:
                job.ended = time.monotonic()
                job.scan = None  # the points are not needed any more
                job.finished.set()

    @torch.no_grad()
    def _fit_one(self, job: _FitJob) -> None:
        from facefactor.apps.fit import fit
        from facefactor.apps.inputs import model_faces

        run = self.runs[job.run_id]
        job.state, job.started = "running", time.monotonic()
        deadline = job.started + self.fit_timeout

        def progress(done: int, total: int) -> None:
            job.done, job.total = done, total
            if time.monotonic() > deadline:
                raise _FitTimeout

        with torch.enable_grad():  # the Adam optimiser needs gradients; Gauss-Newton does not mind
            try:
                res = fit(run.model, job.scan, progress=progress)
            except _FitTimeout:
                job.state = "failed"
                job.error = (f"fitting {job.name} took longer than {self.fit_timeout:g} s (stopped after "
                             f"{job.done} of {job.total} iterations); facefactor fit has no such limit")
                return
            except ValueError as err:
                job.state, job.error = "failed", f"{job.name}: cannot be fitted: {' '.join(str(err).split())}"
                return
        pts = job.scan.points
        keep = np.arange(pts.shape[0])
        if keep.size > MAX_SCAN_POINTS:
            keep = np.sort(np.random.default_rng(0).choice(keep.size, MAX_SCAN_POINTS, replace=False))
        # scan frame -> model frame: the inverse of x_scan = s R x + t
        model_pts = ((pts[keep] - res.translation) @ res.rotation) / res.scale
        summary = {k: v for k, v in res.summary().items() if k != "config"}
        faces = model_faces(run.model)
        self._keep(job.token, _Upload(job.name, np.asarray(res.model_vertices, np.float64), faces,
                                      codes=res.codes, run_id=run.id, scan_points=model_pts,
                                      residuals=np.asarray(res.residuals[keep], np.float64), fit_summary=summary))
        job.state = "done"

    def fit_status(self, token: Any) -> dict[str, Any]:
        """How far the fit of an uploaded scan is: ``{"state": "queued" | "running" | "done" |
        "failed", "iteration", "iterations", "waited_s", "elapsed_s", "error"?, "summary"?}``.

        Raises:
            ValueError: an unknown token.
        """
        with self._lock:
            job = self._fits.get(str(token))
            up = self._uploads.get(str(token))
        if job is None:
            raise ValueError("fit: unknown scan (scans are kept while the viewer runs, at most "
                             f"{self.max_uploads}); upload it again")
        out = job.status()
        if job.state == "done" and up is not None:
            out["summary"] = up.fit_summary
        return out

    def wait_fit(self, token: Any, timeout: float | None = None) -> dict[str, Any]:
        """Wait until the fit of an uploaded scan ends (or ``timeout`` seconds); its status."""
        with self._lock:
            job = self._fits.get(str(token))
        if job is not None:
            job.finished.wait(timeout)
        return self.fit_status(token)

    def _upload(self, run: ViewerRun, ref: dict[str, Any], what: str) -> _Upload:
        """The upload of ``{"upload": token}``: a face in the run's topology, or a scan fitted with this run."""
        from facefactor.apps.inputs import check_topology

        token = str(ref["upload"])
        with self._lock:
            up = self._uploads.get(token)
            job = self._fits.get(token)
        if up is None and job is not None and job.state in ("queued", "running"):
            raise ValueError(f"{what}: {job.name} is still being fitted ({job.state}, iteration "
                             f"{job.done} of {job.total or '?'}); wait for its fit")
        if up is None and job is not None and job.error:
            raise ValueError(f"{what}: {job.error}")
        if up is None:
            raise ValueError(f"{what}: unknown upload (uploads are kept while the viewer runs, at most "
                             f"{self.max_uploads}); upload the file again")
        if up.codes is not None and up.run_id != run.id:
            raise ValueError(f"{what}: the scan {up.name} was fitted with run {self.runs[up.run_id].name}; "
                             f"upload it again to fit it with run {run.name}")
        check_topology(run.model, len(up.vertices), up.faces, up.name)
        return up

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
        from facefactor.apps.inputs import load_face

        if not isinstance(ref, dict):
            raise ValueError(f"{what}: expected {{'store': id, 'index': i}} or {{'upload': token}}, got {ref!r}")
        if "upload" in ref:
            up = self._upload(run, ref, what)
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
            uint8}, "error": (V,), "change": (V,), "vmax", "face", "expression", "summary"}``;
            for a fitted scan the meshes are ``fitted, edited[, identity, expression]``, ``"scan"``
            holds its points (P, 3) in the model's frame, ``colors["scan"]`` and ``"error"`` (P,)
            their distances to the fitted surface, and ``summary["fit"]`` the fit's summary.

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
        ref = request.get("face")
        scan = self._upload(run, ref, "face") if isinstance(ref, dict) and "upload" in ref else None
        scan = scan if scan is not None and scan.codes is not None else None
        x, face_name = self.face(run, ref, "face")
        expr_ref, expr_name, y, y_codes = request.get("expression"), None, None, None
        if expr_ref is not None:
            if not model.supports("disentangle"):
                raise CapabilityError(f"model {model.name!r} does not disentangle identity from expression, "
                                      "so it cannot take the expression of another face")
            y, expr_name = self.face(run, expr_ref, "expression face")
            if isinstance(expr_ref, dict) and "upload" in expr_ref:
                y_codes = self._upload(run, expr_ref, "expression face").codes
        with self._lock:
            # a fitted scan starts from its fitted codes; any other face from its encoding
            codes = scan.codes if scan is not None else model.encode(to_model(model, x[None]))
            recon = decode_numpy(model.decode(codes))[0]
            if y is not None:
                codes = transfer_codes(model, codes, y_codes if y_codes is not None
                                       else model.encode(to_model(model, y[None])))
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

        if scan is not None:
            # the scan's points and their distances to the fitted surface in place of the input and
            # its reconstruction (the fitted face is the input to every edit)
            meshes = {"fitted": meshes.pop("input"), **{k: v for k, v in meshes.items() if k != "reconstruction"}}
            error = scan.residuals
            vmax_rec = _nice_max(float(error.max(initial=0.0)))
            vmax = max(vmax_rec, vmax_edit)
        summary = {"e_avd": float(error.mean()), "e_max": float(error.max(initial=0.0)),
                   "change_mean": float(change.mean()), "change_max": float(change.max(initial=0.0)),
                   "vmax_reconstruction": vmax_rec, "vmax_edited": vmax_edit}
        colors = {"reconstruction": rgb(error, vmax_rec), "edited": rgb(change, vmax_edit)}
        out = {"meshes": meshes, "colors": colors, "error": error, "change": change, "vmax": vmax,
               "face": face_name, "expression": expr_name, "summary": summary}
        if scan is not None:
            colors["scan"] = colors.pop("reconstruction")
            summary["fit"] = dict(scan.fit_summary or {})
            out["scan"] = scan.scan_points
        return out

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
