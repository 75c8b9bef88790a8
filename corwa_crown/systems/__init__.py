"""Interconnected systems: local dynamics, neighbourhoods, box domains, nominal control."""
from .base import Box, ExogenousAgent, InterconnectedSystem, Neighbour
from .configio import ConfigError, from_mapping, load_section, load_yaml
from .leader import (ConstantSpeed, LeaderConfig, LeaderProfile, RandomAcceleration, RecordedTrace,
                     generate_trace, make_leader, read_trace_csv)
from .platoon import LinearFollowerLaw, NominalGains, PlatoonConfig, PlatoonSystem, StateBoxConfig
from .registry import make, register, registered


def _platoon_factory(config: PlatoonConfig | None = None, **cfg) -> PlatoonSystem:
    """make("platoon", config=PlatoonConfig(...)) or make("platoon", **fields)."""
    if config is not None:
        if cfg:
            raise ValueError("pass either config= or keyword fields, not both")
        return PlatoonSystem(config)
    return PlatoonSystem(from_mapping(PlatoonConfig, cfg, "make('platoon')"))


def load_platoon_config(path: str, section: str = "system") -> PlatoonConfig:
    """PlatoonConfig from a YAML file's ``section`` (the ``name`` key is ignored)."""
    data = load_yaml(path)
    if section not in data:
        raise ConfigError(f"{path}: missing top-level section '{section}'")
    sec = dict(data[section] or {})
    sec.pop("name", None)
    return from_mapping(PlatoonConfig, sec, f"{path}: {section}")


register("platoon", _platoon_factory)
from .robots import robots_factory as _robots_factory  # noqa: E402  (robot team, issue #6)
register("robots", _robots_factory)

__all__ = ["Box", "ExogenousAgent", "InterconnectedSystem", "Neighbour", "ConfigError", "from_mapping",
           "load_section", "load_yaml", "ConstantSpeed", "LeaderConfig", "LeaderProfile",
           "RandomAcceleration", "RecordedTrace", "generate_trace", "make_leader", "read_trace_csv",
           "LinearFollowerLaw", "NominalGains", "PlatoonConfig", "PlatoonSystem", "StateBoxConfig",
           "make", "register", "registered", "load_platoon_config"]
