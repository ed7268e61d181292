"""The model zoo: a recipe builds a store, a run and its eval.json once, then they are reused."""

from __future__ import annotations

import json

import pytest

from facefactor import zoo
from facefactor.cli.main import main


@pytest.fixture()
def tiny_zoo(tmp_path, monkeypatch):
    monkeypatch.setenv(zoo.ZOO_ENV, str(tmp_path / "zoo"))
    recipe = zoo.Recipe("tiny-linear", 1, "linear", "a tiny linear model", "a few seconds", ids=6,
                        resolution=24, overrides=("latent_id=3", "latent_exp=6"), eval_pairs=50,
                        eval_specificity=20)
    monkeypatch.setitem(zoo.RECIPES, recipe.name, recipe)
    return recipe


def test_build_then_reuse_then_rebuild_on_a_new_version(tiny_zoo, monkeypatch, capsys):
    import facefactor as ff

    assert main(["zoo", "build", "tiny-linear"]) == 0
    out = capsys.readouterr().out
    assert "1/3 store" in out and "| tiny-linear |" in out and "ready: facefactor eval" in out
    home = zoo.zoo_dir() / "tiny-linear"
    doc = json.loads((home / "run" / "eval.json").read_text())
    assert doc["method"] == "linear" and doc["reconstruction"]["e_avd"]["mean"] > 0
    stamp = (home / "run" / "model.safetensors").stat().st_mtime_ns
    model = ff.zoo.load("tiny-linear")  # reused: nothing rebuilt
    assert model.name == "linear" and (home / "run" / "model.safetensors").stat().st_mtime_ns == stamp
    assert main(["zoo", "build", "tiny-linear"]) == 0 and "built already" in capsys.readouterr().out
    assert main(["zoo", "list"]) == 0
    assert "tiny-linear" in capsys.readouterr().out
    monkeypatch.setitem(zoo.RECIPES, "tiny-linear", zoo.Recipe(**{**tiny_zoo.__dict__, "version": 2}))
    assert not zoo.is_built("tiny-linear")  # a new recipe version is rebuilt


def test_unknown_and_unbuilt_names(tiny_zoo, capsys):
    assert main(["zoo", "build", "nope"]) == 1
    assert "no model 'nope'; the zoo has" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="facefactor zoo build tiny-linear"):
        zoo.load("tiny-linear", build_missing=False)


def test_every_recipe_resolves_its_config():
    """Each recipe's method, configs/ file and overrides make a valid config (what `zoo build`
    would train), without training: a typo in a recipe fails here, not after a store is built."""
    from pathlib import Path

    from facefactor.config import resolve_config
    from facefactor.models import get_model_class

    configs = Path(zoo.__file__).resolve().parents[2] / "configs"
    assert {"linear-fw", "bilinear-fw", "coma-fw"} <= set(zoo.RECIPES)
    for name, recipe in zoo.RECIPES.items():
        yaml = None if recipe.config_yaml is None else configs / recipe.config_yaml
        assert yaml is None or yaml.is_file(), name
        config = resolve_config(get_model_class(recipe.method).Config, yaml, list(recipe.overrides))
        if name == "coma-fw":  # a neural method: the cpu profile, the linear model as its start
            assert config.epochs == 8 and config.residual == "linear" and config.val_by == "identity"
            assert config.optimizer.name == "adamw" and config.val_fraction == 0.1


def test_zoo_list_and_a_bad_demo_as_subprocesses(tmp_path):
    """What a new user types: `facefactor zoo list` names every recipe and where they go;
    `facefactor demo --models` with an unknown name is one error line, exit 1, nothing built."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    src = str(Path(zoo.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": src, "OMP_NUM_THREADS": "1", zoo.ZOO_ENV: str(tmp_path / "z")}

    def ff(*args):
        return subprocess.run([sys.executable, "-m", "facefactor", *args], capture_output=True, text=True,
                              env=env, timeout=300)

    listed = ff("zoo", "list")
    assert listed.returncode == 0 and listed.stdout.startswith(f"zoo folder: {tmp_path / 'z'}\n")
    for name, recipe in zoo.RECIPES.items():
        line = next(x for x in listed.stdout.splitlines() if x.split()[:1] == [name])
        assert f"v{recipe.version}" in line and "not built" in line and recipe.stated_time in line
    bad = ff("demo", "--out", str(tmp_path / "d"), "--models", "linear-fw,nosuch")
    assert bad.returncode == 1 and bad.stderr.strip().splitlines() == [
        f"facefactor: error: zoo: no model 'nosuch'; the zoo has {', '.join(zoo.RECIPES)} (facefactor zoo list)"]
    assert not (tmp_path / "z").exists() and not (tmp_path / "d").exists()
