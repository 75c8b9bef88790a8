"""Typed configuration: map plain YAML mappings onto (nested) dataclasses.

No Python inside YAML: a file holds only mappings, lists, numbers, strings and
booleans; :func:`from_mapping` turns them into dataclass instances and reports
bad input with the file and the dotted field path (``platoon.yaml: system.leader.kind``).
"""
from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any, Mapping, Optional, Type, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names file and field."""


def _fail(where: str, msg: str) -> None:
    raise ConfigError(f"{where}: {msg}")


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin is typing.Union:
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        # a number or a list (e.g. one factor for all agents or one per agent): the
        # first alternative that accepts the value wins; the last error is reported
        for k, alt in enumerate(non_none):
            try:
                return _convert(alt, value, where)
            except ValueError:
                if k == len(non_none) - 1:
                    raise
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            _fail(where, f"expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return from_mapping(tp, value, where)
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            _fail(where, f"expected a list, got {type(value).__name__} ({value!r})")
        inner = args[0] if args else Any
        return [_convert(inner, v, f"{where}[{k}]") for k, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(where, f"expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(where, f"expected an integer, got {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            _fail(where, f"expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(where, f"expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: Type[T], data: Mapping[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys and bad types raise ConfigError."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        _fail(where, f"expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        _fail(where, f"unknown field(s) {unknown}; allowed: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(hints[name], value, f"{where}.{name}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def load_yaml(path: str | Path) -> dict:
    """Read a YAML file that must hold a mapping at top level."""
    p = Path(path)
    with p.open("r", encoding="utf-8") as fh:
        data = yaml.safe_load(fh)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping, got {type(data).__name__}")
    return data


def load_section(cls: Type[T], path: str | Path, section: Optional[str] = None) -> T:
    """Load ``cls`` from the whole file or from one top-level ``section`` of it."""
    data = load_yaml(path)
    where = f"{Path(path).name}"
    if section is not None:
        if section not in data:
            raise ConfigError(f"{where}: missing top-level section '{section}'")
        data = data[section]
        where = f"{where}: {section}"
    return from_mapping(cls, data, where)


def system_factory(system_cls, config_cls, name: str, entry_point: Optional[str] = None):
    """A registry factory: ``make(name, config=config_cls(...))`` or ``make(name, **fields)``
    (fields mapped onto ``config_cls`` with errors naming the field).  ``entry_point``
    ("module:attribute" of the returned factory) lets certificate directories record
    how to rebuild the system."""

    def factory(config=None, **cfg):
        if config is not None:
            if cfg:
                raise ValueError("pass either config= or keyword fields, not both")
            return system_cls(config)
        return system_cls(from_mapping(config_cls, cfg, f"make('{name}')"))

    factory.__doc__ = f'make("{name}", config={config_cls.__name__}(...)) or make("{name}", **fields).'
    factory.config_class = config_cls
    factory.entry_point = entry_point
    return factory


def load_system_config(config_cls: Type[T], path: str | Path, section: str = "system") -> T:
    """``config_cls`` from a YAML file's ``section`` (the ``name`` key is ignored)."""
    data = load_yaml(path)
    if section not in data:
        raise ConfigError(f"{path}: missing top-level section '{section}'")
    sec = dict(data[section] or {})
    sec.pop("name", None)
    sec.pop("factory", None)
    return from_mapping(config_cls, sec, f"{path}: {section}")
