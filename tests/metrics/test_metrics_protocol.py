"""The shared evaluation protocol on tiny procedural stores, library and CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.cli.main import main
from facefactor.data import Store
from facefactor.data.synth import SynthConfig, synthesize
from facefactor.metrics import average_vertex_distance, identity_error
from facefactor.metrics.protocol import EVAL_SCHEMA, evaluate, format_eval_table
from facefactor.models import load_model
from facefactor.workflow import train_run


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("eval") / "fw"
    return synthesize(SynthConfig(preset="fw", source="procedural", ids=30, resolution=24), path,
                      progress=lambda _m: None)


@pytest.fixture(scope="module")
def linear_run(store_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "linear"
    return train_run("linear", store_path, out, overrides=["latent_id=8", "latent_exp=10"])


def test_linear_protocol_matches_direct_computation(store_path, linear_run):
    store = Store.open(store_path)
    model = load_model(linear_run)
    doc = evaluate(model, store, n_pairs=200, n_specificity=20)
    assert doc["schema"] == EVAL_SCHEMA and doc["method"] == "linear"
    test = store.split("default").test
    assert doc["n_samples"] == len(test) and doc["n_identities"] == 2
    gt = np.asarray(store.vertices[test], np.float64)
    with torch.no_grad():
        codes = model.encode(torch.as_tensor(gt, dtype=torch.float32))
        pred = model.decode(codes).double().numpy()
        ids = model.identity_mesh(codes).numpy()
    assert doc["reconstruction"]["e_avd"]["mean"] == pytest.approx(average_vertex_distance(pred, gt).mean(), rel=1e-6)
    expressive = ~store.samples.is_neutral[test]
    e_id = identity_error(ids[expressive], store.samples.identity[test][expressive]).mean
    assert doc["decomposition"]["e_id"]["mean"] == pytest.approx(e_id, rel=1e-5)
    assert set(doc["reconstruction"]["regions"]) == {"rest", "nose", "eyes", "mouth"}
    share = doc["reconstruction"]["cumulative"]["share"]
    assert share == sorted(share) and 0 <= share[0] <= share[-1] <= 1
    assert 0.0 <= doc["recognition"]["rank1"] <= 1.0 and doc["recognition"]["n_gallery"] == 2
    assert doc["decomposition"]["e_exp"]["n"] == len(set(store.samples.expression[test])) - 1
    assert doc["generation"]["sp"] > 0
    assert "linear" in format_eval_table([doc])


def test_all_part_and_rank1(store_path, linear_run):
    doc = evaluate(load_model(linear_run), Store.open(store_path), part="all", generation=False)
    assert doc["n_identities"] == 30 and doc["recognition"]["n_gallery"] == 30


def test_pca_reports_what_it_cannot_do(store_path, tmp_path, capsys):
    run = tmp_path / "pca"
    assert main(["train", "pca", str(store_path), "--out", str(run), "latent=12"]) == 0
    out = tmp_path / "eval.json"
    assert main(["eval", str(run), str(store_path), "--json", str(out), "--n-pairs", "100",
                 "--n-specificity", "10"]) == 0
    text = capsys.readouterr().out
    assert "E_avd" in text and "does not disentangle" in text
    doc = json.loads(out.read_text())
    assert "decomposition" not in doc and "e_id" in doc["unsupported"]
    assert doc["reconstruction"]["e_avd"]["mean"] > 0


def test_eval_defaults_to_the_runs_store_and_split(store_path, tmp_path, capsys):
    run = tmp_path / "pca"
    assert main(["train", "pca", str(store_path), "--out", str(run), "latent=6"]) == 0
    given, remembered = tmp_path / "given.json", tmp_path / "remembered.json"
    flags = ["--no-generation"]
    assert main(["eval", str(run), str(store_path), "--json", str(given), *flags]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--json", str(remembered), *flags]) == 0
    text = capsys.readouterr().out
    assert f"using the run's store {Path(store_path).resolve()}" in text and "using the run's split 'default'" in text
    a, b = json.loads(given.read_text()), json.loads(remembered.read_text())
    assert a["store"] == b["store"] and a["split"] == b["split"] == "default"
    assert a["reconstruction"]["e_avd"] == b["reconstruction"]["e_avd"]
    (run / "config.json").unlink()  # a model without its training record: the store must be given
    assert main(["eval", str(run)]) == 1
    assert "does not record its store" in capsys.readouterr().err


def test_eval_errors(store_path, linear_run, tmp_path, capsys):
    assert main(["eval", str(linear_run), str(store_path), "--split", "nope"]) == 1
    assert "no split 'nope'" in capsys.readouterr().err
    other = synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=28),
                       tmp_path / "other", progress=lambda _m: None)
    assert main(["eval", str(linear_run), str(other)]) == 1
    assert "vertices" in capsys.readouterr().err


def test_refined_reconstruction_beside_the_plain_one(store_path, linear_run, tmp_path, capsys):
    store, model = Store.open(store_path), load_model(linear_run)
    doc = evaluate(model, store, generation=False, refine=3)
    plain, refined = doc["reconstruction"], doc["reconstruction_refined"]
    assert set(refined) == set(plain) | {"steps", "seconds_per_mesh"} and refined["steps"] == 3
    assert refined["seconds_per_mesh"] > 0 and doc["timing"]["refine_meshes_per_s"] > 0
    # the linear model's least-squares codes are the optimum: refinement keeps them (to 1e-4 mm)
    np.testing.assert_allclose(refined["per_sample"]["e_avd"], plain["per_sample"]["e_avd"], atol=1e-4)
    assert refined["per_sample"]["index"] == plain["per_sample"]["index"]
    assert "reconstruction_refined" not in evaluate(model, store, generation=False)
    with pytest.raises(ValueError, match="evaluate: refine: expected a non-negative integer"):
        evaluate(model, store, generation=False, refine=-2)
    out = tmp_path / "eval.json"
    assert main(["eval", str(linear_run), str(store_path), "--no-generation", "--refine", "2", "--json", str(out)]) == 0
    assert "refined (2 steps" in capsys.readouterr().out
    assert json.loads(out.read_text())["reconstruction_refined"]["steps"] == 2
    with pytest.raises(SystemExit) as exc:
        main(["eval", str(linear_run), "--refine", "-1"])
    assert exc.value.code == 2 and "--refine: expected a non-negative integer, got -1" in capsys.readouterr().err
