"""Dataclass configs: defaults in code, overridden by a YAML file, then by ``key=value`` pairs.

``resolve_config(MyConfig, yaml_path, ["lr=1e-3", "model.latent=8"])`` returns a MyConfig.
Values of ``key=value`` are parsed as YAML scalars (``1e-3`` a float, ``true`` a bool, ``[1, 2]``
a list). Nested dataclasses are addressed with dots. Unknown keys are an error naming the key and
the known ones, so a typo never silently does nothing.
"""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from pathlib import Path
from typing import Any, Sequence, TypeVar

import yaml

__all__ = ["resolve_config", "config_to_dict", "config_from_dict", "parse_overrides", "save_config"]

C = TypeVar("C")


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``["a=1", "b.c=x"]`` -> ``{"a": 1, "b": {"c": "x"}}``."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"override {pair!r} is not of the form key=value")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {pair!r} conflicts with an earlier override")
        node[parts[-1]] = value
    return out


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def config_to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ValueError(f"config {where}: expected a mapping, got {value!r}")
        return config_from_dict(hint, value, prefix=f"{where}.")
    if hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if hint in (int, float) and isinstance(value, str):
        try:  # YAML 1.1 reads "1e-3" as a string
            return hint(value)
        except ValueError:
            raise ValueError(f"config {where}: expected {hint.__name__}, got {value!r}") from None
    if hint is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if hint in (int, float, str, bool) and not isinstance(value, hint):
        if hint is str and isinstance(value, (int, float)):
            return str(value)
        raise ValueError(f"config {where}: expected {hint.__name__}, got {value!r}")
    if origin in (list, tuple) and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        item = args[0] if args else Any
        if item is not Any and item is not Ellipsis and item in (int, float, str, bool):
            value = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(value) if origin is tuple else list(value)
    return value


def config_from_dict(cls: type[C], data: dict[str, Any], prefix: str = "") -> C:
    """Build dataclass ``cls`` from a (partial) dict, checking keys and simple types."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown config key {prefix}{unknown[0]!r}; known: {', '.join(sorted(names))}")
    data = dict(data)
    for f in dataclasses.fields(cls):
        # a partial mapping for a nested config starts from this class's default for the field
        # (e.g. a method's own optimizer schedule), not from the nested class's bare defaults
        if f.name in data and isinstance(data[f.name], dict) and dataclasses.is_dataclass(hints[f.name]):
            default = (f.default_factory() if f.default_factory is not dataclasses.MISSING
                       else f.default if f.default is not dataclasses.MISSING else None)
            if dataclasses.is_dataclass(default) and not isinstance(default, type):
                data[f.name] = _merge(dataclasses.asdict(default), data[f.name])
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    config = cls(**kwargs)
    validate = getattr(config, "validate", None)
    if callable(validate):
        validate()
    return config


def resolve_config(cls: type[C], yaml_path: str | os.PathLike | None = None,
                   overrides: Sequence[str] = ()) -> C:
    """Defaults of ``cls``, then the YAML file, then ``key=value`` overrides."""
    data: dict[str, Any] = {}
    if yaml_path is not None:
        path = Path(yaml_path)
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} not found")
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as err:
            raise ValueError(f"{path}: not valid YAML ({' '.join(str(err).split())})") from None
        if not isinstance(loaded, dict):
            raise ValueError(f"{path}: expected a mapping at the top level")
        data = loaded
    data = _merge(data, parse_overrides(overrides))
    return config_from_dict(cls, data)


def save_config(config: Any, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> None:
    """Write the resolved config (plus ``extra``) as JSON, atomically."""
    from facefactor._atomic import atomic_path

    doc = {**(extra or {}), "config": config_to_dict(config) if dataclasses.is_dataclass(config) else config}
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
