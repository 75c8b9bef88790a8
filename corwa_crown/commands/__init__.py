"""Sub-commands of ``corwa``: name -> (help, add_arguments(parser), run(args) -> exit code).

A command registers itself here; cli.py only builds the parser from this table.
"""
from __future__ import annotations

from typing import Callable, Dict, Tuple

Command = Tuple[str, Callable, Callable]
REGISTRY: Dict[str, Command] = {}


def register(name: str, help_text: str, add_args: Callable, run: Callable) -> None:
    REGISTRY[name] = (help_text, add_args, run)


from . import verify_cmd, batch_cmd, certify_cmd, demo_cmd, simulate_cmd, reuse_cmd, export_cmd, crosscheck_cmd  # noqa: E402,F401,E501  (registration side effect)


def _scenario_commands() -> None:
    """Sub-commands that scenario plug-ins contribute (Scenario.commands)."""
    from ..scenarios import scenarios
    from ..systems.registry import load_entry_point

    for sc in scenarios():
        for spec in sc.commands:
            name, help_text, add_args, run = load_entry_point(spec)
            register(name, help_text, add_args, run)


_scenario_commands()
