"""Scenario plug-ins: each folder holds one system with everything specific to it
(config dataclass, queries, demo, metrics, plots, CLI hooks) and registers a
:class:`~corwa_crown.scenarios.registry.Scenario` by name.  The generic core
(spec, verify, systems, nets, certificate, train, reuse, sim, report, certify)
never imports from here; ``docs/adding_a_scenario.md`` shows how to add one, also
from an outside package (entry-point group ``corwa_crown.scenarios``)."""
from .registry import (GROUP, Option, Scenario, add_scenario_options, check_options, for_report_kind,
                       get_scenario, register_scenario, scenarios, with_hook)
from .platoon import SCENARIO as _PLATOON
from .band import SCENARIO as _BAND
from .robots import SCENARIO as _ROBOTS

for _s in (_PLATOON, _BAND, _ROBOTS):
    register_scenario(_s, overwrite=True)

__all__ = ["GROUP", "Option", "Scenario", "add_scenario_options", "check_options", "for_report_kind",
           "get_scenario", "register_scenario", "scenarios", "with_hook"]
