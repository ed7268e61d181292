"""What every bench script shares: cached synthetic stores, cached runs, one flag vocabulary.

Run a bench as ``python bench/bench_NAME.py``: Python puts ``bench/`` on the import path, so
``from common import ...`` works without touching ``sys.path``.

- :func:`cached_store`: a synthetic store in the bench cache, made once per set of options.
- :func:`cached_run`: a trained run, reused only when it was trained with the same method,
  resolved config, store (path and creation stamp), split, part and seed; anything else retrains.
- :func:`add_common_flags`: ``--profile``, ``--experiments``, ``--runs``, ``--threads``,
  ``--workers``, ``--retrain`` with the same meaning in every script.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("FACEFACTOR_BENCH_CACHE", Path.home() / ".cache" / "facefactor" / "bench"))
RUN_KEY = "bench_key.json"


def cached_store(preset: str, *, tag: str | None = None, workers: int = 2, rebuild: bool = False,
                 measure: bool = False, **options) -> tuple[Path, float | None]:
    """A synthetic store in the bench cache (made once); returns (path, seconds it took or None)."""
    from facefactor.data.synth import SynthConfig, synthesize

    config = SynthConfig(preset=preset, **options)
    name = tag or "-".join([preset] + [f"{k}{v}" for k, v in sorted(options.items())])
    path = CACHE / name
    if (path / "meta.json").exists() and not rebuild:
        return path, None
    t0 = time.perf_counter()
    synthesize(config, path, workers=workers, overwrite=True, measure=measure)
    return path, time.perf_counter() - t0


def run_key(method: str, store: str | os.PathLike, *, config_yaml: str | os.PathLike | None = None,
            overrides: Sequence[str] = (), split: str | None = None, part: str = "train",
            seed: int | None = None) -> dict[str, Any]:
    """What a run is a function of: the method, its resolved config, the store, split, part, seed."""
    from facefactor.config import config_to_dict, resolve_config
    from facefactor.data import Store
    from facefactor.models import get_model_class

    cls = get_model_class(method)
    overrides = list(overrides) + ([f"seed={int(seed)}"] if seed is not None else [])
    config = config_to_dict(resolve_config(cls.Config, config_yaml, overrides))
    st = Store.open(store)
    split_name, _ = st.resolve(split, part)
    return {"method": method, "config": json.loads(json.dumps(config, default=str)),
            "store": str(Path(store).resolve()), "store_created": st.meta.get("provenance", {}).get("created"),
            "split": split_name, "part": part}


def cached_run(method: str, store: str | os.PathLike, run: str | os.PathLike, *,
               config_yaml: str | os.PathLike | None = None, overrides: Sequence[str] = (),
               split: str | None = None, part: str = "train", seed: int | None = None,
               retrain: bool = False, log: Any = None, bench_files: Sequence[str] = ()) -> tuple[Path, bool]:
    """Train ``method`` into ``run`` unless ``run`` already holds this very run.

    A config key the saved run does not have counts as the same when the new config holds the
    method's default for it (a switch added to the method later, e.g. CoMA's ``backbone``, whose
    default keeps the old behaviour). ``bench_files``: files the bench itself keeps in ``run``
    (e.g. a cached evaluation), removed before retraining (``--overwrite`` replaces only what
    facefactor wrote).

    Returns:
        ``(run, trained)``: trained is False when the cached run was reused.
    """
    from facefactor.workflow import train_run

    run = Path(run)
    key = run_key(method, store, config_yaml=config_yaml, overrides=overrides, split=split, part=part, seed=seed)
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    saved = run / RUN_KEY
    if not retrain and (run / "model.json").is_file() and (run / "train_summary.json").is_file():
        old = _with_new_defaults(_saved_key(run), key, method)
        if old is not None and not saved.is_file() and {k: v for k, v in key.items() if k != "store_created"} == old:
            saved.write_text(json.dumps(key, indent=1) + "\n")   # a run made before the key was kept
            return run, False
        if old == key:
            return run, False
        changed = sorted(k for k in key if old is None or old.get(k) != key[k])
        say(f"{run}: trained with other settings ({', '.join(changed)}): retraining")
    say(f"{time.strftime('%H:%M:%S')} training {method} {' '.join(overrides)} -> {run}")
    for name in (RUN_KEY, *bench_files):  # the bench's own files: the run directory is replaced whole
        (run / name).unlink(missing_ok=True)
    train_run(method, store, run, config_yaml=config_yaml, overrides=list(overrides), split=split, part=part,
              seed=seed, overwrite=True)
    saved.write_text(json.dumps(key, indent=1) + "\n")
    return run, True


def _with_new_defaults(old: dict[str, Any] | None, key: dict[str, Any], method: str) -> dict[str, Any] | None:
    """``old`` with the config keys it lacks filled in where ``key`` holds the method's default."""
    if old is None or not isinstance(old.get("config"), dict):
        return old
    from facefactor.config import config_to_dict
    from facefactor.models import get_model_class

    defaults = json.loads(json.dumps(config_to_dict(get_model_class(method).Config()), default=str))
    config = dict(old["config"])
    for k, v in key["config"].items():
        if k not in config and k in defaults and defaults[k] == v:
            config[k] = v
    return {**old, "config": config}


def _saved_key(run: Path) -> dict[str, Any] | None:
    """The key a run was made with: ``RUN/bench_key.json``, else rebuilt from ``RUN/config.json``."""
    try:
        if (run / RUN_KEY).is_file():
            return json.loads((run / RUN_KEY).read_text())
        cfg = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return {"method": cfg.get("method"), "config": cfg.get("config"), "store": cfg.get("store"),
            "split": cfg.get("split"), "part": cfg.get("part")}


def add_common_flags(ap: argparse.ArgumentParser, profiles: Sequence[str], *, default_profile: str = "quick",
                     experiments: Sequence[str] | None = None) -> None:
    """The flags every bench script takes, with one meaning each."""
    ap.add_argument("--profile", choices=list(profiles), default=default_profile,
                    help="sizes of stores, models and epochs (see the script's doc)")
    if experiments is not None:
        ap.add_argument("--experiments", default=",".join(experiments),
                        help=f"comma-separated subset of {','.join(experiments)}")
    ap.add_argument("--runs", type=Path, default=None,
                    help="keep runs here and reuse them when their settings match (default: the bench cache)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--workers", type=int, default=2, help="processes making synthetic stores")
    ap.add_argument("--retrain", action="store_true", help="train again even when a matching run exists")


def apply_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(threads)))


def selected(text: str, known: Sequence[str]) -> list[str]:
    """The comma-separated experiments of ``--experiments`` (unknown names are an error)."""
    wanted = [t.strip() for t in text.split(",") if t.strip()]
    bad = [w for w in wanted if w not in known]
    if bad:
        raise SystemExit(f"--experiments: unknown {', '.join(bad)}; expected a subset of {','.join(known)}")
    return wanted
