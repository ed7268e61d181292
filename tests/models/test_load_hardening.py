"""load_model on damaged, foreign and hostile files: one ValueError naming the file and the field,
checked before anything is allocated from what the files claim."""

from __future__ import annotations

import io
import json
import pickle
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.models.base import load_model


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    from facefactor.models.base import get_model_class

    cls = get_model_class("pca")
    model = cls({"num_vertices": 12, "num_faces": 4, "latent": 3})
    with torch.no_grad():
        for t in model.state_dict().values():
            if t.is_floating_point():
                t.copy_(torch.randn_like(t))
    return model.save(tmp_path_factory.mktemp("m") / "pca")


def _copy(saved: Path, tmp_path: Path, json_text: str | None = None, weights: bytes | None = None) -> Path:
    d = tmp_path / "m"
    d.mkdir()
    (d / "model.json").write_text(json_text if json_text is not None else (saved / "model.json").read_text())
    (d / "model.safetensors").write_bytes(weights if weights is not None else (saved / "model.safetensors").read_bytes())
    return d


def test_a_saved_model_loads(saved):
    assert load_model(saved).num_vertices == 12


def _config(saved, **change) -> str:
    doc = json.loads((saved / "model.json").read_text())
    doc["config"].update(change)
    return json.dumps(doc)


@pytest.mark.parametrize("text, match", [
    ("[1, 2]", r"model.json: expected a JSON object, got a JSON list"),
    ('"pca"', r"model.json: expected a JSON object, got a JSON str"),
    ("{", r"model.json: not valid JSON"),
    ("[" * 100_000 + "]" * 100_000, r"model.json: (not valid JSON|expected a JSON object)"),
    ('{"format_version": 1, "method": 5, "config": {}}', r"model.json: method: expected a model name"),
    ('{"format_version": 1, "method": "nope", "config": {"num_vertices": 3, "num_faces": 1}}', r"model.json: method: unknown model 'nope'"),
    ('{"format_version": 1, "method": "pca", "config": []}', r"model.json: config: expected an object, got list"),
])
def test_model_json_schema(saved, tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        load_model(_copy(saved, tmp_path, json_text=text))


@pytest.mark.parametrize("change, match", [
    ({"num_vertices": 1e9}, r"config.num_vertices: expected an integer in \[3, 10000000\], got 1000000000.0"),
    ({"num_vertices": 10**9}, r"config.num_vertices: expected an integer in \[3, 10000000\]"),
    ({"num_vertices": True}, r"config.num_vertices: expected an integer"),
    ({"num_faces": -1}, r"config.num_faces: expected an integer in \[1, 40000000\], got -1"),
    ({"num_vertices": 10**7}, r"model.safetensors: tensor '\w+' has shape \[.*\], but model.json's config "
                              r"\(num_vertices=10000000, num_faces=4\) expects"),
    ({"latent": 10**6}, r"model.safetensors: tensor '\w+' has shape"),
])
def test_model_config_checked_before_allocation(saved, tmp_path, change, match):
    d = _copy(saved, tmp_path, json_text=_config(saved, **change))
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(ValueError, match=match):
            load_model(d)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.monotonic() - t0 < 5 and peak < 64 << 20


def _torch_save() -> bytes:
    buf = io.BytesIO()
    torch.save({"mean": torch.zeros(3)}, buf)
    return buf.getvalue()


@pytest.mark.parametrize("damage, match", [
    (lambda b: b"", r"not a safetensors file \(empty file\)"),
    (lambda b: b[:100], r"runs past the end"),
    (lambda b: b[:-7], r"outside the \d+ bytes of data \(truncated\?\)"),
    (lambda b: (2**62).to_bytes(8, "little") + b[8:], r"header length 4611686018427387904 runs past the end"),
    (lambda b: pickle.dumps({"mean": np.zeros(3)}), r"a Python pickle; .*never pickle"),
    (lambda b: _torch_save(), r"a zip archive \(a torch.save file\?\)"),
    (lambda b: b[:8] + b[8:].replace(b'"F32"', b'"Q99"', 1), r"unknown dtype 'Q99'"),
])
def test_broken_weights_are_one_error(saved, tmp_path, damage, match):
    d = _copy(saved, tmp_path, weights=damage((saved / "model.safetensors").read_bytes()))
    with pytest.raises(ValueError, match=r"model.safetensors: .*" + match):
        load_model(d)


def test_cli_eval_of_a_broken_model_is_one_line(saved, tmp_path, capsys):
    from facefactor.cli.main import main

    d = _copy(saved, tmp_path, weights=b"\x80\x04junk")
    code = main(["eval", str(d), str(tmp_path)])
    err = capsys.readouterr().err
    assert code != 0 and err.count("\n") == 1 and "facefactor: error: " in err and "never pickle" in err
