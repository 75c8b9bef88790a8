"""One config object per run: system + nets + certificate settings from YAML,
and a helper that builds all three."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Tuple

from ...nets.factory import CertificateNets
from .nets import PlatoonNetsConfig, build_platoon_nets
from ...systems.configio import ConfigError, from_mapping, load_yaml
from .system import PlatoonConfig
from ...systems.registry import make
from ...certificate.conditions import CertificateConfig, Condition, build_conditions


@dataclass
class PlatoonSetup:
    system: PlatoonConfig = field(default_factory=PlatoonConfig)
    nets: PlatoonNetsConfig = field(default_factory=PlatoonNetsConfig)
    certificate: CertificateConfig = field(default_factory=CertificateConfig)
    system_name: str = "platoon"


def load_platoon_setup(path: str | Path) -> PlatoonSetup:
    """Read configs/platoon.yaml-style files (sections system, nets, certificate;
    missing sections take defaults).  Errors name the file and the field."""
    data = load_yaml(path)
    where = Path(path).name
    unknown = sorted(set(data) - {"system", "nets", "certificate"})
    if unknown:
        raise ConfigError(f"{where}: unknown top-level section(s) {unknown}")
    sysd = dict(data.get("system") or {})
    name = sysd.pop("name", "platoon")
    sysd.pop("factory", None)  # recorded by certificate directories; the platoon is rebuilt by name
    if not isinstance(name, str):
        raise ConfigError(f"{where}: system.name must be a string")
    return PlatoonSetup(
        system=from_mapping(PlatoonConfig, sysd, f"{where}: system"),
        nets=from_mapping(PlatoonNetsConfig, data.get("nets") or {}, f"{where}: nets"),
        certificate=from_mapping(CertificateConfig, data.get("certificate") or {}, f"{where}: certificate"),
        system_name=name,
    )


def build_platoon(setup: PlatoonSetup, live: bool = False) -> Tuple[object, CertificateNets, List[Condition]]:
    """(system, nets, conditions) for a setup; conditions frozen unless live."""
    system = make(setup.system_name, config=setup.system)
    nets = build_platoon_nets(system, setup.nets)
    return system, nets, build_conditions(system, nets, setup.certificate, live=live)
