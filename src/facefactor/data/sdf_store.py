"""SDF samples of every mesh of a store, written as a sibling directory of memory-mapped arrays.

Layout (all float32, millimetres, N = the store's sample count)::

    meta.json              format "facefactor.sdf/1", the store (path, name, sample count,
                           vertex count), the counts, near_sigma, the bounding ball, the sign
                           method, lid_depth, seed
    surface_points.npy     (N, S, 3) on the face (SDF 0)
    surface_normals.npy    (N, S, 3) unit normals there
    near_points.npy        (N, M, 3) near the face
    near_sdf.npy           (N, M)    their signed distances (negative inside)
    uniform_points.npy     (N, U, 3) uniform in the ball
    uniform_sdf.npy        (N, U)

Sample ``i`` is drawn with ``numpy.random.default_rng([seed, i])``, so the arrays do not depend on
the number of workers. The bounding ball is shared by all meshes: centred on the middle of the
store's bounding box, radius ``ball_margin`` times the farthest vertex of any mesh from it.
The directory is built beside its destination and renamed into place when complete
(:func:`facefactor._atomic.atomic_dir`); ``meta.json`` is written last.
See :mod:`facefactor.geometry.sdf` for how the open faces are closed and signed.
"""

from __future__ import annotations

import concurrent.futures as cf_
import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from facefactor._atomic import atomic_dir

__all__ = ["SDF_FORMAT", "SDFConfig", "SDFStore", "write_sdf_store"]

SDF_FORMAT = "facefactor.sdf/1"
_ARRAYS = {
    "surface_points": ("surface", 3),
    "surface_normals": ("surface", 3),
    "near_points": ("near", 3),
    "near_sdf": ("near", None),
    "uniform_points": ("uniform", 3),
    "uniform_sdf": ("uniform", None),
}


@dataclass
class SDFConfig:
    """How many samples of each kind, and how they are drawn (see the module docstring).

    The defaults are sized for the parts-SDF model of Gu's thesis (section 4.2.3 draws 235,000
    surface and 15,000 signed off-surface points per mesh): the 15,000 signed points are kept
    (10,000 near the face, 5,000 in the ball), the surface points, cheap to redraw, are cut to
    50,000 so 1,000 faces take 1.2 GB.
    """

    surface: int = 50_000
    near: int = 10_000
    uniform: int = 5_000
    near_sigma: tuple[float, ...] = (1.0, 5.0)
    sign: str = "winding"
    lid_depth: float = 0.5
    ball_margin: float = 1.1
    seed: int = 0
    center: tuple[float, float, float] | None = None
    radius: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _ball(store: Any, margin: float) -> tuple[np.ndarray, float]:
    lo, hi = store.bounding_box()
    center = (np.asarray(lo, dtype=np.float64) + np.asarray(hi, dtype=np.float64)) / 2
    far = 0.0
    step = max(1, (32 << 20) // max(1, store.num_vertices * 12))
    for a in range(0, len(store), step):
        block = np.asarray(store.vertices[a:a + step], dtype=np.float64)
        far = max(far, float(np.linalg.norm(block - center, axis=-1).max()))
    return center, margin * far


# -- the worker side (a spawned process, or the caller's own for workers=1) --------------------

_W: dict[str, Any] = {}


def _init_worker(store_path: str, params: dict[str, Any], single_thread: bool) -> None:
    if single_thread:
        os.environ["IGL_NUM_THREADS"] = "1"  # before libigl's first call in this process
    from facefactor.data import Store

    _W["store"] = Store.open(store_path)
    _W["params"] = params


def _work(indices: list[int]) -> tuple[list[int], dict[str, np.ndarray]]:
    from facefactor.geometry.sdf import sample_sdf

    store, p = _W["store"], _W["params"]
    faces = store.faces
    out: dict[str, list[np.ndarray]] = {k: [] for k in _ARRAYS}
    for i in indices:
        s = sample_sdf(np.asarray(store.vertices[i], dtype=np.float64), faces,
                       surface=p["surface"], near=p["near"], uniform=p["uniform"],
                       center=p["center"], radius=p["radius"], near_sigma=p["near_sigma"],
                       sign=p["sign"], lid_depth=p["lid_depth"],
                       seed=np.random.default_rng([p["seed"], int(i)]))
        for k in _ARRAYS:
            out[k].append(getattr(s, k).astype(np.float32))
    return indices, {k: np.stack(v) for k, v in out.items()}


def write_sdf_store(store: Any, out: str | os.PathLike, config: SDFConfig | None = None, *,
                    indices: Any = None, workers: int = 1, overwrite: bool = False,
                    progress: Callable[[str], None] | None = None) -> Path:
    """Compute the SDF samples of a store's meshes and write them at ``out``.

    Args:
        store: an open :class:`~facefactor.data.Store`.
        out: the directory to create (e.g. ``STORE.sdf`` beside the store).
        config: counts and options (:class:`SDFConfig`).
        indices: optional sample indices (default all); row ``j`` of every array is sample
            ``indices[j]`` (listed in meta.json).
        workers: processes (spawned; each runs libigl single-threaded when > 1).
        overwrite: replace an existing ``out``.
        progress: called with one line of progress now and then.

    Returns:
        ``out`` as a Path.

    Raises:
        ValueError: bad counts or options, indices out of range.
        FileExistsError: ``out`` exists and not ``overwrite``.
        ImportError: libigl is missing.
    """
    from facefactor.geometry.sdf import SIGN_METHODS, _igl

    cfg = config or SDFConfig()
    for name in ("surface", "near", "uniform"):
        n = getattr(cfg, name)
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
            raise ValueError(f"--{name}: expected a non-negative integer, got {n!r}")
    if cfg.sign not in SIGN_METHODS:
        raise ValueError(f"sign: expected one of {SIGN_METHODS}, got {cfg.sign!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers!r}")
    if not all(float(s) > 0 for s in cfg.near_sigma) or not cfg.near_sigma:
        raise ValueError(f"near_sigma: expected positive standard deviations, got {cfg.near_sigma!r}")
    _igl()  # fail early, before any work, if libigl is missing
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (pass --overwrite to replace it)")
    if indices is None:
        idx = np.arange(len(store), dtype=np.int64)
    else:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= len(store)):
            raise ValueError(f"indices: out of range 0..{len(store) - 1}")
    if idx.size == 0:
        raise ValueError("no samples to compute (empty store or selection)")
    if cfg.center is None or cfg.radius is None:
        center, radius = _ball(store, cfg.ball_margin)
    else:
        center, radius = np.asarray(cfg.center, dtype=np.float64), float(cfg.radius)
    params = {"surface": int(cfg.surface), "near": int(cfg.near), "uniform": int(cfg.uniform),
              "center": center.tolist(), "radius": radius, "near_sigma": list(map(float, cfg.near_sigma)),
              "sign": cfg.sign, "lid_depth": float(cfg.lid_depth), "seed": int(cfg.seed)}
    n = idx.size
    chunk = max(1, min(16, n // (4 * workers) or 1))
    chunks = [idx[a:a + chunk].tolist() for a in range(0, n, chunk)]
    row = {int(i): j for j, i in enumerate(idx)}
    t0 = time.perf_counter()
    with atomic_dir(out, overwrite=overwrite) as tmp:
        arrays = {}
        for k, (count, c) in _ARRAYS.items():
            shape = (n, params[count]) + ((c,) if c else ())
            arrays[k] = np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=np.float32,
                                                  shape=shape)
        done = 0
        last = t0

        def take(result: tuple[list[int], dict[str, np.ndarray]]) -> None:
            nonlocal done, last
            got, data = result
            rows = [row[i] for i in got]
            for k, a in arrays.items():
                a[rows] = data[k]
            done += len(got)
            now = time.perf_counter()
            if progress is not None and (now - last > 5 or done == n):
                last = now
                rate = done / max(now - t0, 1e-9)
                progress(f"sdf: {done}/{n} meshes, {now - t0:.0f} s, {rate:.2f} meshes/s")

        if workers == 1:
            _init_worker(str(store.path), params, single_thread=False)
            try:
                for ch in chunks:
                    take(_work(ch))
            finally:
                _W.clear()
        else:
            with cf_.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                         initializer=_init_worker,
                                         initargs=(str(store.path), params, True)) as pool:
                for fut in cf_.as_completed([pool.submit(_work, ch) for ch in chunks]):
                    take(fut.result())
        for a in arrays.values():
            a.flush()
        del arrays
        seconds = time.perf_counter() - t0
        meta = {
            "format": SDF_FORMAT,
            "units": "mm",
            "store": {"path": str(Path(store.path).resolve()), "name": store.name,
                      "num_samples": len(store), "num_vertices": store.num_vertices},
            "indices": idx.tolist(),
            "counts": {"surface": params["surface"], "near": params["near"],
                       "uniform": params["uniform"]},
            "near_sigma": params["near_sigma"],
            "ball": {"center": params["center"], "radius": radius},
            "sign": params["sign"],
            "closure": {"method": "close_holes", "lid_depth": params["lid_depth"]},
            "seed": params["seed"],
            "seconds": round(seconds, 3),
            "extra": dict(cfg.extra),
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return out


class SDFStore:
    """An SDF sample directory opened for reading (arrays memory-mapped, read-only).

    Attributes:
        path, meta; one attribute per array (``surface_points`` ... ``uniform_sdf``);
        ``indices`` (N,) the store sample of each row.
    """

    def __init__(self, path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]):
        self.path = path
        self.meta = meta
        self.indices = np.asarray(meta["indices"], dtype=np.int64)
        for k, a in arrays.items():
            setattr(self, k, a)

    @classmethod
    def open(cls, path: str | os.PathLike) -> "SDFStore":
        """Open ``path``; raises ValueError / FileNotFoundError naming what is wrong."""
        path = Path(path)
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{path} is not an SDF sample directory (no meta.json)")
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if meta.get("format") != SDF_FORMAT:
            raise ValueError(f"{meta_path}: expected format {SDF_FORMAT!r}, got {meta.get('format')!r}")
        n = len(meta["indices"])
        arrays = {}
        for k, (count, c) in _ARRAYS.items():
            want = (n, int(meta["counts"][count])) + ((c,) if c else ())
            a = np.load(path / f"{k}.npy", mmap_mode="r")
            if a.shape != want or a.dtype != np.float32:
                raise ValueError(f"{path / (k + '.npy')}: expected float32 {want}, got {a.dtype} {a.shape}")
            arrays[k] = a
        return cls(path, meta, arrays)

    def __len__(self) -> int:
        return int(self.indices.size)

    def config(self) -> dict[str, Any]:
        """The sampling options as recorded (counts, sigma, ball, sign, seed)."""
        keep = ("counts", "near_sigma", "ball", "sign", "closure", "seed")
        return {k: self.meta[k] for k in keep}

