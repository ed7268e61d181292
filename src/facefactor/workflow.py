"""Runs: train any registered method on a dataset store into a run directory, and read back
what a run remembers of how it was made.

This is the workflow above the models and the training loop (``facefactor.train`` knows nothing of
stores, registries or run directories).

``train_run("linear", "stores/fw", "runs/fw-linear", overrides=["latent_id=40"])`` does what
``facefactor train linear stores/fw --out runs/fw-linear latent_id=40`` does:

1. resolves the method's ``Config`` dataclass (defaults, then the YAML file, then ``key=value``
   overrides; ``seed`` overrides the config's ``seed`` field where it has one);
2. prepares ``RUN`` (an existing run with a model is replaced only with ``overwrite``);
3. writes ``RUN/config.json`` (method, store, split, part, seed, the resolved config, facefactor
   version, git revision);
4. seeds python, numpy and torch (``facefactor.train.seed_everything``), calls ``cls.train_model(store, indices, config, RUN)`` (linear
   models solve least squares there; neural ones run the shared trainer and may write logs and
   checkpoints into RUN);
5. saves the model (``RUN/model.safetensors`` + ``RUN/model.json``) and ``RUN/train_summary.json``
   (training time, sample count, warnings raised while training).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import shutil
import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import facefactor
from facefactor._atomic import atomic_path
from facefactor._jsonfile import read_json
from facefactor.config import config_to_dict, resolve_config, save_config
from facefactor.train import seed_everything

__all__ = ["train_run", "prepare_run_dir", "run_config", "run_store_split"]


def _is_run_dir(path: Path) -> bool:
    for name, key in (("model.json", "method"), ("config.json", "facefactor_version")):
        f = path / name
        if f.is_file():
            try:
                doc = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(doc, dict) and key in doc:
                return True
    return False


def prepare_run_dir(out_dir: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create ``out_dir`` for a new run.

    A missing or empty directory is used as is, and so is a run directory without a model (an
    interrupted run). A run directory holding a model is an error unless ``overwrite``, which
    deletes it first. A non-empty directory that is not a facefactor run is never touched.

    Raises:
        FileExistsError: as above; NotADirectoryError: ``out_dir`` is a file.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"run directory {out} exists and is not a directory")
    if out.is_dir():
        has_model = (out / "model.json").exists() or (out / "model.safetensors").exists()
        is_run = _is_run_dir(out)
        if has_model and not overwrite:
            raise FileExistsError(f"{out} already holds a trained model (pass --overwrite to replace the run)")
        if not is_run and any(out.iterdir()):
            raise FileExistsError(f"{out} exists, is not empty and is not a facefactor run directory")
        if is_run and overwrite:
            shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


def train_run(method: str, store_path: str | os.PathLike, out_dir: str | os.PathLike,
              config_yaml: str | os.PathLike | None = None, overrides: Sequence[str] = (),
              split: str | None = None, part: str = "train", seed: int | None = None,
              overwrite: bool = False) -> Path:
    """Train ``method`` on a store and save it into a run directory.

    Args:
        method: a registered model name (facefactor.models.available_models()).
        store_path: the dataset store directory.
        out_dir: the run directory to create (RUN).
        config_yaml: optional YAML file of config values.
        overrides: ``key=value`` config overrides (applied after the YAML).
        split: split name (None: ``Store.default_split``, "default" else the store's first split).
        part: which samples of the split to train on ("train" by default; "all": every sample).
        seed: sets the config's ``seed`` (winning over YAML and overrides) where the config has
            one; seeds python, numpy and torch in any case. None: the config's seed (0 without one).
        overwrite: replace an existing run that holds a model.

    Returns:
        The run directory.

    Raises:
        ValueError: unknown method or config key, bad split; FileExistsError: see prepare_run_dir.
    """
    from facefactor.data import Store
    from facefactor.models import get_model_class

    cls = get_model_class(method)
    if cls.Config is None:
        raise ValueError(f"model {method!r} has no training config (it cannot be trained with facefactor train)")
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    overrides = list(overrides)
    if seed is not None and "seed" in fields:
        overrides.append(f"seed={int(seed)}")
    config = resolve_config(cls.Config, config_yaml, overrides)
    run_seed = int(getattr(config, "seed", seed if seed is not None else 0))

    store = Store.open(store_path)
    split_name, indices = store.resolve(split, part)
    run_dir = prepare_run_dir(out_dir, overwrite)

    from facefactor.bench_results import git_revision

    header = {
        "method": method,
        "store": str(Path(store_path).resolve()),
        "store_name": getattr(store, "name", None),
        "split": split_name,
        "part": part,
        "seed": run_seed,
        "facefactor_version": facefactor.__version__,
        "git_revision": git_revision(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    save_config(config, run_dir / "config.json", extra=header)

    seed_everything(run_seed)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = cls.train_model(store, indices, config, run_dir)
    train_time = time.perf_counter() - t0
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    model.save(run_dir)

    summary = {
        "method": method,
        "train_time_s": round(train_time, 4),
        "n_train_samples": int(len(indices)),
        "split": split_name,
        "part": part,
        "seed": run_seed,
        "num_vertices": int(model.num_vertices),
        "num_parameters": int(sum(t.numel() for t in model.state_dict().values())),
        "capabilities": sorted(model.capabilities),
        "warnings": [str(w.message) for w in caught],
        "config": config_to_dict(config),
        "finished": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    with atomic_path(run_dir / "train_summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return run_dir


def run_config(run_dir: str | os.PathLike) -> dict[str, Any]:
    """``RUN/config.json`` as written by :func:`train_run` (method, store, split, part, seed, the
    resolved config); ``{}`` for a run directory without one (a model saved by other means).

    Raises:
        ValueError: the file exists but is not a JSON object.
    """
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        return {}
    doc = read_json(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return doc


def run_store_split(run_dir: str | os.PathLike, store: str | os.PathLike | None = None,
                    split: str | None = None) -> tuple[Path, str | None, list[str]]:
    """The store and split a command on ``run_dir`` uses: the ones given, else the ones the run
    was trained on (``RUN/config.json``).

    Args:
        run_dir: a run directory.
        store, split: what the user gave (None: take it from the run).

    Returns:
        ``(store path, split name or None, notes)``; each note says what was taken from the run,
        for the command to print.

    Raises:
        ValueError: no store given and the run does not name one (or names one that is gone).
    """
    notes: list[str] = []
    cfg = run_config(run_dir) if store is None or split is None else {}
    if store is None:
        remembered = cfg.get("store")
        if not remembered:
            raise ValueError(f"{run_dir}: the run does not record its store (no config.json with a "
                             "store); give the store")
        store = Path(remembered)
        if not store.exists():
            raise ValueError(f"{run_dir}: the run was trained on {store}, which no longer exists; give the store")
        notes.append(f"store {store} (from {Path(run_dir) / 'config.json'})")
    if split is None and cfg.get("split"):
        split = str(cfg["split"])
        notes.append(f"split {split!r} (from {Path(run_dir) / 'config.json'})")
    return Path(store), split, notes
