"""Config resolution: class defaults, then YAML, then key=value overrides."""

from __future__ import annotations

import dataclasses

import pytest

from facefactor.config import resolve_config


@dataclasses.dataclass
class _Opt:
    name: str = "sgd"
    lr: float = 0.1
    gamma: float = 1.0


@dataclasses.dataclass
class _Method:
    epochs: int = 3
    # the method's own optimizer defaults differ from _Opt's bare ones
    optimizer: _Opt = dataclasses.field(default_factory=lambda: _Opt(name="adam", lr=1e-3, gamma=0.7))


def test_a_nested_override_keeps_the_methods_own_nested_defaults(tmp_path):
    cfg = resolve_config(_Method, overrides=["optimizer.lr=0.01"])
    assert cfg.optimizer == _Opt(name="adam", lr=0.01, gamma=0.7)
    yaml_path = tmp_path / "c.yaml"
    yaml_path.write_text("epochs: 5\noptimizer:\n  gamma: 0.5\n")
    cfg = resolve_config(_Method, yaml_path, ["optimizer.lr=0.02"])
    assert cfg == _Method(epochs=5, optimizer=_Opt(name="adam", lr=0.02, gamma=0.5))
    assert resolve_config(_Method) == _Method()


def test_unknown_nested_key_is_named():
    with pytest.raises(ValueError, match=r"unknown config key optimizer\.'lrr'; known: gamma, lr, name"):
        resolve_config(_Method, overrides=["optimizer.lrr=1"])
