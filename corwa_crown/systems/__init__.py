"""Interconnected systems: local dynamics, neighbourhoods, box domains, nominal control."""
from .base import Box, ExogenousAgent, InterconnectedSystem, Neighbour
from .configio import ConfigError, from_mapping, load_section, load_system_config, load_yaml, system_factory
from .leader import (ConstantSpeed, LeaderConfig, LeaderProfile, RandomAcceleration, RecordedTrace,
                     generate_trace, make_leader, read_trace_csv)
from .platoon import LinearFollowerLaw, NominalGains, PlatoonConfig, PlatoonSystem, StateBoxConfig
from .registry import make, register, registered


_platoon_factory = system_factory(PlatoonSystem, PlatoonConfig, "platoon")


def load_platoon_config(path: str, section: str = "system") -> PlatoonConfig:
    """PlatoonConfig from a YAML file's ``section`` (the ``name`` key is ignored)."""
    return load_system_config(PlatoonConfig, path, section)


register("platoon", _platoon_factory)
from .robots import robots_factory as _robots_factory  # noqa: E402  (robot team, issue #6)
register("robots", _robots_factory)

__all__ = ["Box", "ExogenousAgent", "InterconnectedSystem", "Neighbour", "ConfigError", "from_mapping",
           "load_section", "load_yaml", "ConstantSpeed", "LeaderConfig", "LeaderProfile",
           "RandomAcceleration", "RecordedTrace", "generate_trace", "make_leader", "read_trace_csv",
           "LinearFollowerLaw", "NominalGains", "PlatoonConfig", "PlatoonSystem", "StateBoxConfig",
           "make", "register", "registered", "load_platoon_config"]
