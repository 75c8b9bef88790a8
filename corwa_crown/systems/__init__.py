"""Interconnected systems: the generic interface, neighbourhoods, box domains, the registry.

Concrete systems live in scenario plug-ins (``corwa_crown/scenarios/<name>/``) and
register themselves by name (``systems.registry``).  The names below are loaded on
first use (PEP 562): the registry and the YAML config reader must stay importable
without torch, for the command line's start-up."""
import importlib as _importlib

_LAZY = {
    "Box": "base", "ExogenousAgent": "base", "InterconnectedSystem": "base", "Neighbour": "base",
    "ConfigError": "configio", "from_mapping": "configio", "load_section": "configio",
    "load_system_config": "configio", "load_yaml": "configio", "system_factory": "configio",
    "config_class": "registry", "factory_path": "registry", "load_entry_point": "registry", "make": "registry",
    "register": "registry", "registered": "registry", "resolve": "registry",
}


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__all__ = ["Box", "ExogenousAgent", "InterconnectedSystem", "Neighbour", "ConfigError", "from_mapping",
           "load_section", "load_system_config", "load_yaml", "system_factory", "config_class", "factory_path",
           "load_entry_point", "make", "register", "registered", "resolve"]
