"""The scenario registry: built-ins, third-party entry points, dispatch of the
commands through hooks, options refused for scenarios that do not read them."""
from __future__ import annotations

import sys
import types

import pytest

from corwa_crown.cli import main
from corwa_crown.scenarios import Option, Scenario, get_scenario, register_scenario, registry, scenarios


def test_builtins_are_registered_lazily_by_string():
    names = [s.name for s in scenarios()]
    assert {"platoon", "band", "robots"} <= set(names)
    for s in scenarios():
        for hook in ("system", "demo", "simulate", "reuse"):
            v = getattr(s, hook)
            assert v is None or (isinstance(v, str) and v.count(":") == 1), (s.name, hook, v)


def _plugin(monkeypatch, name="toy", **kw):
    mod = types.ModuleType("toy_plugin")
    calls = []

    def run_demo(args):
        calls.append((args.out, getattr(args, "toy_gain", None)))
        return 0

    mod.run_demo = run_demo
    mod.SCENARIO = Scenario(name=name, summary="a toy", demo="toy_plugin:run_demo",
                            demo_options=(Option(("--toy-gain",), {"type": float, "default": 1.0}),), **kw)
    monkeypatch.setitem(sys.modules, "toy_plugin", mod)
    return mod, calls


def test_entry_point_plugin_is_found_and_dispatched(monkeypatch, tmp_path, capsys):
    mod, calls = _plugin(monkeypatch)

    class EP:
        name, value = "toy", "toy_plugin:SCENARIO"

        def load(self):
            return mod.SCENARIO

    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [EP()] if group == registry.GROUP else [])
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    monkeypatch.setattr(registry, "_SCENARIOS", dict(registry._SCENARIOS))
    assert get_scenario("toy").summary == "a toy"
    assert main(["demo", "toy", "--out", str(tmp_path), "--toy-gain", "2.5"]) == 0
    assert calls == [(str(tmp_path), 2.5)]
    # an option another scenario reads is refused, not ignored
    assert main(["demo", "toy", "--out", str(tmp_path), "--noncoop"]) == 2
    assert "--noncoop (only for platoon)" in capsys.readouterr().err
    # a demo that does not fan its verification out refuses the executor flags (issue 18)
    assert main(["demo", "toy", "--out", str(tmp_path), "--workers", "2"]) == 2
    assert "--workers (only for platoon, robots)" in capsys.readouterr().err
    assert main(["demo", "platoon", "--out", str(tmp_path), "--toy-gain", "3"]) == 2
    assert "--toy-gain (only for toy)" in capsys.readouterr().err


def test_broken_plugin_is_reported_by_name(monkeypatch):
    class EP:
        name, value = "broken", "nowhere:SCENARIO"

        def load(self):
            raise ImportError("No module named 'nowhere'")

    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [EP()])
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    monkeypatch.setattr(registry, "_BROKEN", {})
    scenarios()
    with pytest.raises(KeyError, match="broken.*nowhere:SCENARIO.*failed to load"):
        get_scenario("broken")


def test_register_scenario_refuses_duplicates_and_registers_its_system(monkeypatch):
    from corwa_crown.systems import registry as sysreg
    monkeypatch.setattr(registry, "_SCENARIOS", dict(registry._SCENARIOS))
    monkeypatch.setattr(sysreg, "_REGISTRY", dict(sysreg._REGISTRY))
    sc = Scenario(name="toy2", summary="x", system="corwa_crown.scenarios.platoon.system:platoon_factory")
    register_scenario(sc)
    assert "toy2" in sysreg.registered() and sysreg.make("toy2").q == 3
    with pytest.raises(ValueError, match="already registered"):
        register_scenario(Scenario(name="toy2", summary="other"))


def test_margins_only_for_robots(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--margins", "euler"]) == 2
    assert "--margins (only for robots)" in capsys.readouterr().err
