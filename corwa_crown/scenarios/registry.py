"""The scenario registry: name -> :class:`Scenario` (system factory, demo, simulate,
reuse and CLI hooks), like gymnasium's environment registry.

Every hook is a string entry point ``"package.module:attribute"`` imported on first
use, so listing scenarios (e.g. to build ``corwa --help``) imports none of them.
Built-in scenarios register in ``corwa_crown.scenarios``; outside packages declare
an entry point in the group ``corwa_crown.scenarios`` whose object is a
:class:`Scenario` (or a callable returning one)::

    [project.entry-points."corwa_crown.scenarios"]
    chain = "my_package.corwa_plugin:SCENARIO"

Hooks (all optional; a missing one means the command says the scenario lacks it):

    system     factory(config=None, **fields) -> InterconnectedSystem, registered in
               corwa_crown.systems.registry under the scenario's name
    demo       run(args) -> exit code, for ``corwa demo NAME``; ``demo_options`` are
               the extra command-line options it reads
    simulate   run(args) -> exit code, for ``corwa simulate`` on the scenario's
               certificates; ``simulate_options`` likewise
    reuse      run(args, cert_dir, load) -> a reuse report (or an exit code after printing
               an error), for ``corwa reuse`` on a directory whose report.json ``kind``
               is one of ``report_kinds``; ``load(loader, dir)`` reads the source
    commands   extra sub-commands: entry points of (name, help, add_args, run) tuples
"""
from __future__ import annotations

from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from ..systems.registry import load_entry_point, register as register_system

GROUP = "corwa_crown.scenarios"


@dataclass(frozen=True)
class Option:
    """One command-line option a scenario hook reads: argparse flags and keywords."""

    flags: Tuple[str, ...]
    kwargs: Dict[str, Any] = field(default_factory=dict)

    @property
    def dest(self) -> str:
        if "dest" in self.kwargs:
            return str(self.kwargs["dest"])
        return self.flags[0].lstrip("-").replace("-", "_")


@dataclass(frozen=True)
class Scenario:
    name: str
    summary: str
    system: Optional[str] = None
    demo: Optional[str] = None
    demo_options: Tuple[Option, ...] = ()
    simulate: Optional[str] = None
    simulate_options: Tuple[Option, ...] = ()
    reuse: Optional[str] = None
    report_kinds: Tuple[str, ...] = ()
    commands: Tuple[str, ...] = ()

    def hook(self, which: str) -> Callable:
        """The callable behind hook ``which`` (imports it); KeyError if there is none."""
        spec = getattr(self, which)
        if not spec:
            raise KeyError(f"scenario '{self.name}' has no {which} hook")
        obj = load_entry_point(spec)
        if not callable(obj):
            raise TypeError(f"scenario '{self.name}': {which} hook {spec!r} is not callable")
        return obj


def executor_options() -> Tuple[Option, ...]:
    """--workers / --backend / --address (verify.executor_options) as demo options, for a
    scenario whose demo fans its verifier calls out; the others refuse them."""
    from ..verify.executor_options import option_specs
    return tuple(Option(flags, kw) for flags, kw in option_specs())


_SCENARIOS: Dict[str, Scenario] = {}
_ENTRY_POINTS_LOADED = False


def register_scenario(sc: Scenario, overwrite: bool = False) -> Scenario:
    """Register ``sc`` (and its system factory under the same name)."""
    if not isinstance(sc, Scenario):
        raise TypeError(f"expected a Scenario, got {type(sc).__name__}")
    if sc.name in _SCENARIOS and _SCENARIOS[sc.name] != sc and not overwrite:
        raise ValueError(f"scenario '{sc.name}' is already registered")
    _SCENARIOS[sc.name] = sc
    if sc.system:
        register_system(sc.name, sc.system, overwrite=True)
    return sc


def _load_entry_points() -> None:
    """Scenarios of installed packages (group ``corwa_crown.scenarios``), once.  A broken
    plug-in is reported by name when it is asked for, never silently dropped."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in metadata.entry_points(group=GROUP):
        if ep.name in _SCENARIOS:
            continue
        try:
            obj = ep.load()
            sc = obj() if callable(obj) and not isinstance(obj, Scenario) else obj
            register_scenario(sc)
        except Exception as e:  # noqa: BLE001 - keep the others usable, remember why
            _BROKEN[ep.name] = f"entry point {ep.value!r} failed to load: {type(e).__name__}: {e}"


_BROKEN: Dict[str, str] = {}


def scenarios() -> List[Scenario]:
    """Every registered scenario, built-in first, then plug-ins, each group by name."""
    _load_entry_points()
    return list(_SCENARIOS.values())


def get_scenario(name: str) -> Scenario:
    _load_entry_points()
    if name in _SCENARIOS:
        return _SCENARIOS[name]
    if name in _BROKEN:
        raise KeyError(f"scenario '{name}': {_BROKEN[name]}")
    raise KeyError(f"unknown scenario '{name}'; registered: {sorted(_SCENARIOS)}")


def with_hook(which: str) -> List[Scenario]:
    return [s for s in scenarios() if getattr(s, which)]


def for_report_kind(kind: Optional[str]) -> Optional[Scenario]:
    """The scenario that owns report.json ``kind`` (None for a generic certificate)."""
    if not kind:
        return None
    for s in scenarios():
        if kind in s.report_kinds:
            return s
    return None


def options_of(which: str) -> List[Tuple[Option, List[str]]]:
    """Every option of hook family ``which`` ('demo' or 'simulate'), once per dest, with
    the scenarios that read it."""
    seen: Dict[str, Tuple[Option, List[str]]] = {}
    for s in scenarios():
        for o in getattr(s, f"{which}_options"):
            if o.dest in seen:
                seen[o.dest][1].append(s.name)
            else:
                seen[o.dest] = (o, [s.name])
    return list(seen.values())


def add_scenario_options(parser, which: str) -> None:
    """Add every scenario's ``which`` options to ``parser`` (help names their scenarios)."""
    for o, owners in options_of(which):
        kw = dict(o.kwargs)
        kw["help"] = f"[{', '.join(owners)}] " + kw.get("help", "")
        parser.add_argument(*o.flags, **kw)


def check_options(args, sc: Scenario, which: str, command: str) -> Optional[str]:
    """An error message if ``args`` sets an option that ``sc`` does not read, else None."""
    mine = {o.dest for o in getattr(sc, f"{which}_options")}
    bad = []
    for o, owners in options_of(which):
        if o.dest in mine:
            continue
        default = o.kwargs.get("default", False if o.kwargs.get("action") == "store_true" else None)
        if getattr(args, o.dest, default) != default:
            bad.append(f"{o.flags[0]} (only for {', '.join(owners)})")
    if bad:
        return f"corwa {command} {sc.name}: error: {', '.join(bad)} do(es) not apply to '{sc.name}'"
    return None
