"""A small name -> factory registry for interconnected systems (like gymnasium's).

    register("platoon", factory)      # factory(**cfg) -> InterconnectedSystem
    sys = make("platoon", n_followers=3, leader={"kind": "random"})

Plain keyword arguments (as from YAML) are passed to the factory, which maps them
onto its typed config dataclass; no if/elif chain over system names anywhere.
"""
from __future__ import annotations

from typing import Any, Callable, Dict, List

from .base import InterconnectedSystem

Factory = Callable[..., InterconnectedSystem]
_REGISTRY: Dict[str, Factory] = {}


def register(name: str, factory: Factory, overwrite: bool = False) -> None:
    """Register ``factory`` under ``name``; re-registering needs overwrite=True."""
    if not isinstance(name, str) or not name:
        raise ValueError("system name must be a non-empty string")
    if name in _REGISTRY and not overwrite and _REGISTRY[name] is not factory:
        raise ValueError(f"system '{name}' is already registered")
    _REGISTRY[name] = factory


def make(name: str, **cfg: Any) -> InterconnectedSystem:
    """Build the system registered as ``name`` with keyword config ``cfg``."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown system '{name}'; registered: {sorted(_REGISTRY)}")
    return _REGISTRY[name](**cfg)


def registered() -> List[str]:
    return sorted(_REGISTRY)
