"""The README demo: zoo models on built-in data (built once, then reused), their tables, renders."""

import json

import pytest

from facefactor import zoo
from facefactor.cli.main import main


@pytest.fixture()
def tiny_demo_zoo(tmp_path, monkeypatch):
    """Two tiny recipes of one store in a zoo of their own (the real ones take about a minute)."""
    monkeypatch.setenv(zoo.ZOO_ENV, str(tmp_path / "zoo"))
    small = dict(ids=8, resolution=24, overrides=("latent_id=4", "latent_exp=8"), eval_pairs=100,
                 eval_specificity=20)
    for name, method in (("tiny-linear", "linear"), ("tiny-bilinear", "bilinear")):
        monkeypatch.setitem(zoo.RECIPES, name, zoo.Recipe(name, 1, method, f"a tiny {method} model",
                                                          "seconds", **small))
    return "tiny-linear,tiny-bilinear"


def test_demo_builds_zoo_models_once_then_reuses_them(tiny_demo_zoo, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--models", tiny_demo_zoo]) == 0
    first = capsys.readouterr().out
    assert "| tiny-linear |" in first and "| tiny-bilinear |" in first  # the tables side by side
    assert first.count("1/3 store") == 2 and first.count("(reused)") == 1  # one store for both recipes
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((zoo.run_dir("tiny-linear") / "eval.json").read_text())
    assert doc["schema"] == "facefactor.eval/1" and doc["reconstruction"]["e_avd"]["mean"] > 0
    assert doc["method"] == "linear"
    stamp = (zoo.run_dir("tiny-bilinear") / "model.safetensors").stat().st_mtime_ns
    (out / "demo.png").unlink()
    assert main(["demo", "--out", str(out), "--models", tiny_demo_zoo]) == 0
    again = capsys.readouterr().out
    assert again.count("built already") == 2 and "2/3 train" not in again  # nothing trained again
    assert "| tiny-linear |" in again and (out / "demo.png").is_file()
    assert (zoo.run_dir("tiny-bilinear") / "model.safetensors").stat().st_mtime_ns == stamp


def test_demo_unknown_model_is_one_line(tiny_demo_zoo, tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "--models", "tiny-linear,nope"]) == 1
    err = capsys.readouterr().err
    assert "no model 'nope'; the zoo has" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists() and not zoo.run_dir("tiny-linear").exists()
