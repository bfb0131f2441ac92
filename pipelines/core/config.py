"""Configuration layering: dataclass defaults, then a TOML file, then explicit CLI flags.

Every stage has one frozen config dataclass. `layer_config` builds it from the three layers and
says exactly which key is unknown or mistyped.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

from .errors import ConfigError

C = TypeVar("C")


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file into a dict, with a clear error for missing or malformed files."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist", fix="pass an existing TOML file with --config")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc


def _coerce(name: str, value: Any, annotation: Any) -> Any:
    """Coerce a TOML/CLI value to a dataclass field's annotation (tuples from lists, floats from ints)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(name, value, inner[0]) if len(inner) == 1 else value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {name!r} = {value!r}", expected="a list")
        elem = args[0] if args else Any
        return tuple(_coerce(name, v, elem) for v in value)
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation in (int, float, str, bool) and not isinstance(value, annotation):
        raise ConfigError(f"config key {name!r} = {value!r} ({type(value).__name__})",
                          expected=annotation.__name__)
    if dataclasses.is_dataclass(annotation) and isinstance(value, Mapping):
        return layer_config(annotation, value)
    return value


def layer_config(cls: type[C], *layers: Mapping[str, Any] | None) -> C:
    """Build a frozen config dataclass from layered mappings (later layers win; None entries skipped).

    Args:
        cls: the config dataclass.
        layers: mappings of field name -> value, e.g. a TOML section, then CLI overrides. A value of
            None in a layer means "not given" and does not override.
    Returns:
        An instance of `cls`.
    Raises:
        ConfigError: an unknown key or a value of the wrong type.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for layer in layers:
        if not layer:
            continue
        for key, value in layer.items():
            key = key.replace("-", "_")
            if key not in fields:
                raise ConfigError(f"unknown config key {key!r} for {cls.__name__}",
                                  expected=f"one of {sorted(fields)}")
            if value is None:
                continue
            values[key] = _coerce(key, value, hints[key])
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"invalid {cls.__name__}: {exc}") from exc


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-friendly dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def config_hash(config: Any) -> str:
    """A short stable hash of a config's resolved values (16 hex chars)."""
    blob = json.dumps(config_to_dict(config), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
