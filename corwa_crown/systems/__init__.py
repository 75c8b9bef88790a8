"""Interconnected systems: the generic interface, neighbourhoods, box domains, the registry.

Concrete systems live in scenario plug-ins (``corwa_crown/scenarios/<name>/``) and
register themselves by name (``systems.registry``)."""
from .base import Box, ExogenousAgent, InterconnectedSystem, Neighbour
from .configio import ConfigError, from_mapping, load_section, load_system_config, load_yaml, system_factory
from .registry import config_class, factory_path, load_entry_point, make, register, registered, resolve

__all__ = ["Box", "ExogenousAgent", "InterconnectedSystem", "Neighbour", "ConfigError", "from_mapping",
           "load_section", "load_system_config", "load_yaml", "system_factory", "config_class", "factory_path",
           "load_entry_point", "make", "register", "registered", "resolve"]
