"""A small name -> factory registry for interconnected systems (like gymnasium's).

    register("platoon", "corwa_crown.scenarios.platoon.system:platoon_factory")   # lazy
    register("chain", make_chain)                                                 # or a callable
    sys = make("platoon", n_followers=3, leader={"kind": "random"})

A factory is a callable ``factory(config=None, **fields) -> InterconnectedSystem``,
or a string entry point ``"package.module:attribute"`` that is imported on first
use.  A factory may carry ``factory.config_class`` (its typed config dataclass):
then certificate configs map the YAML ``system`` section onto it and certificate
directories record its fields.  Plain keyword arguments (as from YAML) are passed
to the factory; no if/elif chain over system names anywhere.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, Callable, Dict, List, Optional, Union

if TYPE_CHECKING:  # base imports torch: the registry must not (command-line start-up)
    from .base import InterconnectedSystem

Factory = Callable[..., "InterconnectedSystem"]
_REGISTRY: Dict[str, Union[Factory, str]] = {}


def load_entry_point(spec: str) -> Any:
    """The object named by ``"package.module:attribute"`` (dotted attributes allowed).
    Errors say which part could not be found."""
    if not isinstance(spec, str) or spec.count(":") != 1:
        raise ValueError(f"entry point {spec!r} must look like 'package.module:attribute'")
    mod_name, attr = spec.split(":")
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"entry point {spec!r}: cannot import module {mod_name!r} ({e})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"entry point {spec!r}: module {mod_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def register(name: str, factory: Union[Factory, str], overwrite: bool = False) -> None:
    """Register ``factory`` (callable or entry-point string) under ``name``;
    re-registering a different factory needs overwrite=True."""
    if not isinstance(name, str) or not name:
        raise ValueError("system name must be a non-empty string")
    if not (callable(factory) or isinstance(factory, str)):
        raise TypeError(f"factory for '{name}' must be callable or 'module:attribute', got {type(factory).__name__}")
    if name in _REGISTRY and not overwrite and _REGISTRY[name] is not factory and _REGISTRY[name] != factory:
        raise ValueError(f"system '{name}' is already registered")
    _REGISTRY[name] = factory


def resolve(name: str) -> Factory:
    """The factory registered as ``name`` (imports a lazy entry point once)."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown system '{name}'; registered: {sorted(_REGISTRY)}")
    f = _REGISTRY[name]
    if isinstance(f, str):
        f = load_entry_point(f)
        if not callable(f):
            raise TypeError(f"entry point {_REGISTRY[name]!r} for system '{name}' is not callable")
        _REGISTRY[name] = f
    return f


def make(name: str, **cfg: Any) -> InterconnectedSystem:
    """Build the system registered as ``name`` with keyword config ``cfg``."""
    return resolve(name)(**cfg)


def config_class(factory: Factory) -> Optional[type]:
    """The typed config dataclass a factory declares (``factory.config_class``), if any."""
    return getattr(factory, "config_class", None)


def factory_path(factory: Factory) -> Optional[str]:
    """``"module:qualname"`` that re-imports ``factory``, or None if it cannot be
    (a lambda or a function defined inside another function)."""
    if getattr(factory, "entry_point", None):
        return factory.entry_point
    mod, qual = getattr(factory, "__module__", None), getattr(factory, "__qualname__", None)
    if not mod or not qual or "<" in qual or mod == "__main__":
        return None
    try:
        return f"{mod}:{qual}" if load_entry_point(f"{mod}:{qual}") is factory else None
    except ValueError:
        return None


def name_for_config(config: Any) -> Optional[str]:
    """The registered name whose factory declares ``type(config)`` as its config class
    (None if none does), so a config dataclass alone says which system it configures."""
    for name in sorted(_REGISTRY):
        try:
            f = resolve(name)
        except (ValueError, TypeError):
            continue
        if config_class(f) is type(config):
            return name
    return None


def registered() -> List[str]:
    return sorted(_REGISTRY)
