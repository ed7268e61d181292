"""Train any registered method on a dataset store into a run directory.

``train_run("linear", "stores/fw", "runs/fw-linear", overrides=["latent_id=40"])`` does what
``facefactor train linear stores/fw --out runs/fw-linear latent_id=40`` does:

1. resolves the method's ``Config`` dataclass (defaults, then the YAML file, then ``key=value``
   overrides; ``seed`` overrides the config's ``seed`` field where it has one);
2. prepares ``RUN`` (an existing run with a model is replaced only with ``overwrite``);
3. writes ``RUN/config.json`` (method, store, split, part, seed, the resolved config, facefactor
   version, git revision);
4. seeds python, numpy and torch, calls ``cls.train_model(store, indices, config, RUN)`` (linear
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
import random
import shutil
import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

import facefactor
from facefactor._atomic import atomic_path
from facefactor.config import config_to_dict, resolve_config, save_config

__all__ = ["train_run", "resolve_split", "prepare_run_dir", "seed_everything", "PARTS"]

#: Which samples of the split to train on; "all" ignores the split and takes every sample.
PARTS = ("train", "test", "val", "all")


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def resolve_split(store: Any, split: str | None = None, part: str = "train") -> tuple[str | None, np.ndarray]:
    """The split name used and the sample indices of its ``part``.

    Args:
        store: a facefactor.data.Store.
        split: a split name; None: "default" if the store has it, else its first split.
        part: "train", "test", "val" or "all" (every sample of the store; the split is ignored).

    Returns:
        ``(split name or None for part "all", (n,) int64 sorted sample indices)``.

    Raises:
        ValueError: unknown part, no such split, a store without splits, an empty part.
    """
    if part not in PARTS:
        raise ValueError(f"unknown split part {part!r}; expected one of {', '.join(PARTS)}")
    if part == "all":
        return None, np.arange(len(store), dtype=np.int64)
    names = list(store.splits)
    if split is None:
        if not names:
            raise ValueError(f"store {store.path} has no splits; give --part all to train on every sample")
        split = "default" if "default" in names else names[0]
    chosen = store.split(split)
    idx = getattr(chosen, part)
    if idx is None or len(idx) == 0:
        raise ValueError(f"split {split!r} of store {store.path} has no {part} samples")
    return split, np.asarray(idx, dtype=np.int64)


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
        split: split name (default: "default", else the store's first split).
        part: which samples of the split to train on ("train" by default; "all": every sample).
        seed: sets the config's ``seed`` (winning over YAML and overrides) where the config has
            one; seeds python, numpy and torch in any case. None: the config's seed (0 without one).
        overwrite: replace an existing run that holds a model.

    Returns:
        The run directory.

    Raises:
        ValueError: unknown method or config key, bad split; FileExistsError: see prepare_run_dir.
    """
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

    store = cls.open_training_store(store_path)
    split_name, indices = resolve_split(store, split, part)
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
