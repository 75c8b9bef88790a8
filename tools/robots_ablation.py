#!/usr/bin/env python3
"""Robot-team ablation (paper Table 3 analogue) with per-query verification.

Trains MLP, DeepSets and GNN certificates and a non-cooperative baseline
(neighbour-blind DeepSets, barrier coupling 0) with the robot CEGIS loop,
simulates them and the APF nominal law on the same initial states (seeds),
runs the same controllers on 16 robots, writes PNG plots and report.json under
--out, prints the report as JSON and the tables as markdown.

  python3 tools/robots_ablation.py --quick            # CI-sized (< 3 min on 2 cores)
  python3 tools/robots_ablation.py --out out/robots   # default budget (~15 min)
  python3 tools/robots_ablation.py --workers 2        # the query verification in 2 processes
                                                      # (--backend ray [--address A]: on Ray)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from corwa_crown.scenarios.robots.demo import run_ablation  # noqa: E402
from corwa_crown.verify.executor import ExecutorError  # noqa: E402
from corwa_crown.verify.executor_options import SettingsError, add_executor_arguments, settings_from_args  # noqa: E402


def _run(a, executor_settings) -> dict:
    return run_ablation(a.out, quick=a.quick, n_seeds=a.seeds, encoders=[e for e in a.encoders.split(",") if e],
                        noncoop=not a.no_noncoop, steps=a.steps, rounds=a.rounds, query_timeout=a.timeout,
                        budget_per_variant=a.budget, sim_steps=a.sim_steps, sixteen=not a.no_16,
                        show_progress=not a.no_progress, barrier_timeout=a.barrier_timeout, margins=a.margins,
                        train_seeds=a.train_seeds, pair_barrier=not a.no_pair_barrier, pair_timeout=a.pair_timeout,
                        pair_agnostic=not a.pair_through_policy, pair_crowd=a.pair_crowd, max_boxes=a.max_boxes,
                        barrier_max_boxes=a.barrier_max_boxes, pair_max_boxes=a.pair_max_boxes,
                        executor_settings=executor_settings)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small budget for CI (< 3 minutes on 2 cores)")
    ap.add_argument("--out", default="out/robots_ablation", help="folder for report.json and PNG plots")
    ap.add_argument("--seeds", type=int, default=5, help="initial-condition seeds per controller (>= 5 for the table)")
    ap.add_argument("--encoders", default="mlp,deepsets,gnn", help="comma-separated encoders")
    ap.add_argument("--no-noncoop", action="store_true", help="skip the non-cooperative baseline")
    ap.add_argument("--no-16", action="store_true", help="skip the 16-robot run")
    ap.add_argument("--steps", type=int, default=None, help="optimiser steps per CEGIS round")
    ap.add_argument("--rounds", type=int, default=None, help="CEGIS rounds")
    ap.add_argument("--max-boxes", type=int, default=None,
                    help="box budget per query that decides the verdicts (default: configs/robots.yaml budgets)")
    ap.add_argument("--barrier-max-boxes", type=int, default=None, help="box budget of the barrier decrease query")
    ap.add_argument("--pair-max-boxes", type=int, default=None, help="box budget of each pair-barrier query")
    ap.add_argument("--timeout", type=float, default=None,
                    help="per-query wall-clock cap [s] (default: configs/robots.yaml budgets)")
    ap.add_argument("--barrier-timeout", type=float, default=None, help="wall-clock cap of the barrier decrease query [s]")
    ap.add_argument("--budget", type=float, default=None, help="CEGIS wall-clock cap per variant [s]")
    ap.add_argument("--sim-steps", type=int, default=None, help="simulation steps (dt = 0.05 s)")
    ap.add_argument("--margins", default="sampled", choices=["sampled", "euler", "theorem3"],
                    help="plant the queries are about: sampled (continuous-time plant, sound bound eta; default), "
                         "euler (forward-Euler model only), theorem3 (Euler model minus the paper's margins, "
                         "built from estimates)")
    ap.add_argument("--train-seeds", type=int, default=1,
                    help="train (and verify) every learned variant with this many seeds; the tables pool them")
    ap.add_argument("--no-pair-barrier", action="store_true",
                    help="leave out the inter-robot DL-VCBF queries (issue 16; on by default)")
    ap.add_argument("--pair-through-policy", action="store_true",
                    help="pose the pair queries through the whole policy (7-9 inputs) instead of over (r, t) "
                         "through the learned neighbour push")
    ap.add_argument("--pair-crowd", type=float, default=None,
                    help="split multi-neighbour pair queries at this L-inf distance of the other neighbours [m]")
    ap.add_argument("--pair-timeout", type=float, default=None, help="wall-clock cap of each pair-barrier query [s]")
    ap.add_argument("--no-progress", action="store_true")
    add_executor_arguments(ap, "the query verification")
    a = ap.parse_args(argv)
    if a.train_seeds < 1 or a.seeds < 1:
        ap.error("--train-seeds and --seeds must be >= 1")
    try:
        executor_settings = settings_from_args(a)
    except SettingsError as e:
        ap.error(str(e))
    try:
        rep = _run(a, executor_settings)
    except ExecutorError as e:   # Ray missing (the message says how to install it), cluster unreachable
        print(f"robots_ablation: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in rep.items() if not k.startswith("markdown")}, indent=1, default=float))
    print()
    print(rep["markdown"])
    print("\nsame controllers on the continuous-time plant (wheels held over each period):\n")
    print(rep["markdown_continuous"])
    if rep["markdown_16_robots"]:
        print("\n16 robots:\n")
        print(rep["markdown_16_robots"])
    print("\nverdicts (verdict, seconds, certified fraction):\n")
    print(rep["markdown_verdicts"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
