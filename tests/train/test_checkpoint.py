"""Checkpoints: JSON + safetensors round trips of training state, RNG states, torn writes."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from facefactor.train.checkpoint import (
    checkpoint_exists,
    decode_state,
    encode_state,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from trainer_toy import make_model


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def test_encode_decode_round_trip_through_json() -> None:
    state = {
        "ints": {0: "a", 3: (1, 2.5)},  # non-string keys, tuples
        "floats": [float("nan"), float("inf"), -float("inf"), 1e-300],
        "tensor": torch.arange(6, dtype=torch.float64).reshape(2, 3),
        "scalar": torch.tensor(3.0),
        "array": np.arange(4, dtype=np.int32),
        "nested": [{"__tensor__": "looks like a marker"}, None, True, "s"],
        "np_scalar": np.float32(0.5),
    }
    tensors: dict[str, torch.Tensor] = {}
    doc = json.loads(json.dumps(encode_state(state, tensors), allow_nan=False))
    back = decode_state(doc, tensors)
    state["np_scalar"] = 0.5  # numpy scalars become Python numbers
    assert _same(back, state)


def test_encode_rejects_objects_naming_the_path() -> None:
    with pytest.raises(TypeError, match=r"state/opt/fn: cannot store a function"):
        encode_state({"opt": {"fn": lambda: 0}}, {})


def test_optimizer_state_round_trip_continues_identically(tmp_path: Path) -> None:
    model = make_model()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2, betas=(0.8, 0.9))
    x = torch.randn(8, 6)
    for _ in range(3):
        opt.zero_grad()
        model(x).square().mean().backward()
        opt.step()
    save_checkpoint(tmp_path / "c", model, {"optimizer": opt.state_dict(), "epoch": 3})
    assert checkpoint_exists(tmp_path / "c")

    ckpt = load_checkpoint(tmp_path / "c")
    model2 = make_model(seed=1)
    model2.load_state_dict(ckpt.model_state)
    opt2 = torch.optim.Adam(model2.parameters(), lr=1.0)
    opt2.load_state_dict(ckpt.state["optimizer"])
    assert opt2.param_groups[0]["betas"] == (0.8, 0.9) and ckpt.state["epoch"] == 3
    for m, o in ((model, opt), (model2, opt2)):
        o.zero_grad()
        m(x).square().mean().backward()
        o.step()
    for a, b in zip(model.parameters(), model2.parameters()):
        assert torch.equal(a, b)


def test_files_are_json_and_safetensors_only(tmp_path: Path) -> None:
    model = make_model()
    save_checkpoint(tmp_path / "last", model, {"rng": rng_state()})
    doc = json.loads((tmp_path / "last.json").read_text())
    tensors = load_file(str(tmp_path / "last.safetensors"))
    assert set(doc["model_keys"]) == set(model.state_dict())
    assert "state/rng/torch" in tensors and tensors["state/rng/torch"].dtype == torch.uint8
    assert isinstance(doc["state"]["rng"]["numpy"]["state"]["key"], list)  # numpy's state as JSON data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.json", "last.safetensors"]  # no temporaries


def test_rng_state_round_trip() -> None:
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    torch.randn(5)
    tensors: dict[str, torch.Tensor] = {}
    saved = json.loads(json.dumps(encode_state(rng_state(), tensors)))
    expected = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], np.random.randn())
    torch.manual_seed(9)
    np.random.seed(9)
    random.seed(9)
    set_rng_state(decode_state(saved, tensors))
    got = (torch.rand(4), np.random.rand(4), [random.random() for _ in range(4)], np.random.randn())
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
    assert got[2] == expected[2] and got[3] == expected[3]


def test_torn_pair_and_missing_files_are_refused(tmp_path: Path) -> None:
    model = make_model()
    save_checkpoint(tmp_path / "a", model, {"epoch": 1})
    save_checkpoint(tmp_path / "b", model, {"epoch": 2})
    (tmp_path / "a.json").write_text((tmp_path / "b.json").read_text())  # weights of one save, JSON of another
    with pytest.raises(ValueError, match="different saves"):
        load_checkpoint(tmp_path / "a")
    with pytest.raises(FileNotFoundError, match="checkpoint file .*nope"):
        load_checkpoint(tmp_path / "nope")
    (tmp_path / "b.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_checkpoint(tmp_path / "b")
