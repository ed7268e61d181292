"""A model zoo built on this machine: named, versioned recipes that make a ready model locally.

No weights are downloaded: a recipe names a store preset (built-in procedural face, so no
third-party data), a method, its config and a seed; :func:`build` makes the store, trains the
run, evaluates it with the shared protocol and keeps the run and its ``eval.json`` under
``~/.cache/facefactor/zoo/NAME`` (or ``$FACEFACTOR_ZOO``), with the recipe beside them. A later
:func:`build` or :func:`load` of the same recipe version reuses them; a changed recipe (a new
version) is rebuilt. Recipes with the same store (preset, face, identities, resolution, seed)
share it: it is made once under ``ZOO/stores/`` and reused while its generator config is the same.

``facefactor zoo list`` / ``facefactor zoo build NAME`` / ``facefactor.zoo.load(NAME)``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["RECIPES", "Recipe", "build", "is_built", "load", "run_dir", "store_dir", "zoo_dir"]

ZOO_ENV = "FACEFACTOR_ZOO"


@dataclass(frozen=True)
class Recipe:
    """How to make one zoo model.

    Attributes:
        name: the zoo name; version: bumped whenever anything below changes.
        preset, source, ids, resolution: the synthetic store (facefactor.data.synth.SynthConfig).
        method, overrides, config_yaml: the training (facefactor.workflow.train_run); config_yaml
            relative to the repository's configs/ folder, or None.
        seed: seed of the store, the training and the evaluation.
        stated_time: the build time it was measured at (project CPU machine, 2 shared cores).
        about: one line for ``zoo list``.
    """

    name: str
    version: int
    method: str
    about: str
    stated_time: str
    preset: str = "fw"
    source: str = "procedural"
    ids: int = 30
    resolution: int = 32
    overrides: tuple[str, ...] = ()
    config_yaml: str | None = None
    seed: int = 0
    eval_pairs: int = 2000
    eval_specificity: int = 200
    extra: dict[str, Any] = field(default_factory=dict)


RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("linear-fw", 1, "linear", "linear identity + expression model (FLAME-style) on the procedural fw preset",
           "under 2 min", overrides=("latent_id=20", "latent_exp=20")),
    Recipe("bilinear-fw", 1, "bilinear", "bilinear model (FaceWarehouse) on the procedural fw preset",
           "under 2 min", overrides=("latent_id=20", "latent_exp=20")),
    Recipe("pca-fw", 1, "pca", "PCA 3DMM of all training meshes on the procedural fw preset",
           "not measured", overrides=("latent=40",)),
    # CoMA's cpu profile of the leaderboard (8 epochs of AdamW), residual=linear: the untrained
    # model is PCA-75 of the training meshes, trained on 25 of the 28 training identities and
    # early-stopped on the other 3 (val_by=identity), so it is never worse than PCA on them.
    # (Version 1 used Adam with CoMA's coupled weight decay, which decays the residual to nothing.)
    Recipe("coma-fw", 2, "coma", "CoMA mesh autoencoder, residual=linear, cpu profile (8 epochs), on the "
           "procedural fw preset", "11 min on 2 cores at load 15 with 1 torch thread", config_yaml="coma.yaml",
           overrides=("epochs=8", "optimizer.name=adamw", "optimizer.lr=1e-3", "optimizer.schedule=constant",
                      "residual=linear", "val_fraction=0.1", "val_by=identity")),
)}


def zoo_dir() -> Path:
    """Where zoo models live: ``$FACEFACTOR_ZOO`` or ``~/.cache/facefactor/zoo``."""
    env = os.environ.get(ZOO_ENV)
    return Path(env) if env else Path.home() / ".cache" / "facefactor" / "zoo"


def _recipe(name: str) -> Recipe:
    if name not in RECIPES:
        raise ValueError(f"zoo: no model {name!r}; the zoo has {', '.join(RECIPES)} (facefactor zoo list)")
    return RECIPES[name]


def _doc(recipe: Recipe) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(recipe).items()}


def run_dir(name: str) -> Path:
    """The run folder of zoo model ``name`` (built or not)."""
    _recipe(name)
    return zoo_dir() / name / "run"


def _synth_config(recipe: Recipe) -> Any:
    from facefactor.data.synth import SynthConfig

    return SynthConfig(preset=recipe.preset, source=recipe.source, ids=recipe.ids,
                       resolution=recipe.resolution, seed=recipe.seed)


def store_dir(name: str) -> Path:
    """The store zoo model ``name`` is trained and evaluated on, shared by recipes of the same
    store: ``ZOO/stores/PRESET-SOURCE-IDSids-rRESOLUTION-sSEED``."""
    r = _recipe(name)
    return zoo_dir() / "stores" / f"{r.preset}-{r.source}-{r.ids}ids-r{r.resolution}-s{r.seed}"


def _store_is_current(path: Path, config: Any) -> bool:
    meta = path / "meta.json"
    if not meta.is_file():
        return False
    try:
        generator = json.loads(meta.read_text()).get("provenance", {}).get("generator", {})
    except (OSError, ValueError):
        return False
    return generator.get("config") == asdict(config)


def is_built(name: str) -> bool:
    """Whether ``name`` is built at its current recipe version."""
    recipe = _recipe(name)
    done = zoo_dir() / name / "recipe.json"
    return done.is_file() and json.loads(done.read_text()) == _doc(recipe) and \
        (zoo_dir() / name / "run" / "model.json").is_file()


def build(name: str, *, rebuild: bool = False, say: Any = print, table: bool = True) -> Path:
    """Build zoo model ``name`` (store, run, eval.json) unless it is built already; returns the run.

    ``say`` gets each step's line; ``table``: also the eval table. ``rebuild`` remakes the run
    (and the store, if its generator config changed).

    Raises:
        ValueError: an unknown name.
    """
    from facefactor._atomic import atomic_path
    from facefactor.data import Store
    from facefactor.data.synth import synthesize
    from facefactor.metrics.protocol import evaluate, format_eval_table
    from facefactor.models import load_model
    from facefactor.workflow import train_run

    recipe = _recipe(name)
    home = zoo_dir() / name
    if is_built(name) and not rebuild:
        say(f"zoo {name} v{recipe.version}: built already ({home})")
        return home / "run"
    if home.exists():
        shutil.rmtree(home)
    home.mkdir(parents=True)
    t0 = time.perf_counter()
    say(f"zoo {name} v{recipe.version}: {recipe.about} (stated time {recipe.stated_time})")
    store, synth = store_dir(name), _synth_config(recipe)
    if _store_is_current(store, synth):
        say(f"1/3 store: {store} (reused)")
    else:
        say(f"1/3 store: {recipe.preset} preset, {recipe.source} face, {recipe.ids} identities -> {store}")
        synthesize(synth, store, overwrite=True, progress=lambda m: None)
    config = None
    if recipe.config_yaml:
        config = Path(__file__).resolve().parents[2] / "configs" / recipe.config_yaml
        if not config.is_file():
            raise FileNotFoundError(f"zoo {name}: no config {config} (a source checkout has configs/)")
    say(f"2/3 train {recipe.method}")
    run = train_run(recipe.method, store, home / "run", config_yaml=config,
                    overrides=list(recipe.overrides), seed=recipe.seed)
    say("3/3 evaluate on the held-out identities")
    doc = evaluate(load_model(run), Store.open(store), n_pairs=recipe.eval_pairs,
                   n_specificity=recipe.eval_specificity, seed=recipe.seed)
    with atomic_path(run / "eval.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
    if table:
        say(format_eval_table([doc], [name]))
    with atomic_path(home / "recipe.json") as tmp:  # last: marks the build complete
        tmp.write_text(json.dumps(_doc(recipe), indent=2) + "\n")
    say(f"zoo {name}: built in {time.perf_counter() - t0:.0f} s -> {home}")
    return run


def load(name: str, *, build_missing: bool = True) -> Any:
    """The zoo model ``name`` (a FaceModel), built first when missing (``build_missing``).

    Raises:
        ValueError: an unknown name; FileNotFoundError: not built and ``build_missing`` false.
    """
    from facefactor.models import load_model

    if not is_built(name):
        if not build_missing:
            raise FileNotFoundError(f"zoo {name} is not built: facefactor zoo build {name}")
        build(name)
    return load_model(zoo_dir() / name / "run")
