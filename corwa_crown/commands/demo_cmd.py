"""``corwa demo [SCENARIO]``: the main job (end-to-end run of a registered scenario)."""
from __future__ import annotations

import argparse
import sys

from . import register
from ..scenarios import add_scenario_options, check_options, get_scenario, with_hook

DEFAULT_SCENARIO = "platoon"


def _add(p: argparse.ArgumentParser) -> None:
    names = [s.name for s in with_hook("demo")]
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, choices=names,
                   help="; ".join(f"{s.name}: {s.summary}" for s in with_hook("demo")) +
                        f" (default {DEFAULT_SCENARIO})")
    p.add_argument("--out", default="corwa_demo", help="output folder (default corwa_demo)")
    p.add_argument("--quick", action="store_true",
                   help="reduced CI run: trains, verifies and writes everything, all-unsat not required")
    add_scenario_options(p, "demo")


def _run(args) -> int:
    sc = get_scenario(args.scenario)
    err = check_options(args, sc, "demo", "demo")
    if err:
        # refusing an option the scenario would ignore beats ignoring it
        print(err, file=sys.stderr)
        return 2
    return int(sc.hook("demo")(args) or 0)


register("demo", "run the main end-to-end job of a scenario and write its outputs to --out", _add, _run)
