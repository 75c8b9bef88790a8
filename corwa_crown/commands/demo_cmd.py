"""``corwa demo``: the main job (end-to-end run on a bundled example)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import register


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default="platoon", choices=["platoon", "robots"],
                   help="platoon (default: train and verify the 3-follower platoon certificate) or robots (omnidirectional "
                        "robot team: MLP / DeepSets / GNN ablation, every query verified on the continuous-time plant; "
                        "report.json says exactly what is proven)")
    p.add_argument("--out", default="corwa_demo", help="output folder (default corwa_demo)")
    p.add_argument("--config", default=None,
                   help="training config YAML (default configs/train_platoon.yaml, or _ci with --quick)")
    p.add_argument("--quick", action="store_true",
                   help="reduced CI run: trains, verifies and writes everything, all-unsat not required")
    p.add_argument("--no-sim", action="store_true", help="skip the closed-loop simulation table")
    p.add_argument("--noncoop", action="store_true",
                   help="also train the non-cooperative baseline (diagonal couplings) and add it to the table")
    p.add_argument("--margins", default=None, choices=["sampled", "euler", "theorem3"],
                   help="robots only: which plant the queries are about: sampled (default; the continuous-time "
                        "plant with wheels held over each period, sound bound), euler (the forward-Euler model "
                        "only) or theorem3 (Euler model minus the paper's margins, built from estimates)")


def _verdicts(obj) -> list:
    """Every 'verdict' value anywhere in a nested report."""
    if isinstance(obj, dict):
        own = [obj["verdict"]] if isinstance(obj.get("verdict"), str) else []
        return own + [v for x in obj.values() for v in _verdicts(x)]
    if isinstance(obj, list):
        return [v for x in obj for v in _verdicts(x)]
    return []


def _run_robots(args) -> int:
    unused = [f for f, on in (("--config", getattr(args, "config", None)), ("--no-sim", getattr(args, "no_sim", False)),
                              ("--noncoop", getattr(args, "noncoop", False))) if on]
    if unused:
        # the robot ablation has its own settings (tools/robots_ablation.py); refusing beats ignoring
        print(f"corwa demo robots: error: {', '.join(unused)} only apply to the platoon demo "
              f"(use tools/robots_ablation.py for robot settings)", file=sys.stderr)
        return 2
    from ..robots_demo import run_robots_demo
    report = run_robots_demo(Path(args.out), quick=bool(getattr(args, "quick", False)),
                             margins=getattr(args, "margins", None) or "sampled")
    for key in ("markdown", "markdown_continuous", "markdown_16_robots", "markdown_verdicts"):
        if report.get(key):
            print(report[key] + "\n")
    for name, c16 in report.get("verification_16_robots", {}).items():
        print(f"16 robots, {name}: {c16['summary']}")
    me = report.get("model_error", {})
    if me:
        sd, t3 = me["sampled_data"], me["theorem3"]
        print(f"plant: {me['plant_model']} (eta {sd['eta']:.2e} m/s, a bound); Theorem 3 margins for comparison: "
              f"T e^V {me['per_step_budget']['T_e_V']:.3g}, T e^h {me['per_step_budget']['T_e_h']:.3g} "
              f"({t3['note']})")
    verdicts = _verdicts(report.get("verification", {}))
    n_ok = sum(v == "unsat" for v in verdicts)
    coupling_ok = all(c.get("ok", False) for c in report.get("coupling", {}).values())
    certified = bool(verdicts) and n_ok == len(verdicts) and coupling_ok
    print(f"robots: {n_ok}/{len(verdicts)} queries unsat; Lambda / Upsilon checks "
          f"{'ok' if coupling_ok else 'FAILED'}; {'certified' if certified else 'NOT certified'}; "
          f"report {Path(args.out) / 'report.json'}")
    if getattr(args, "quick", False):
        # as for the platoon: --quick is a smoke run of the whole pipeline (CI-sized
        # budgets), judged by having run end to end, not by its verdicts
        ran = bool(verdicts) and (Path(args.out) / "report.json").is_file()
        print(f"robots --quick: smoke run {'completed' if ran else 'FAILED'} (budgets too small to certify; "
              f"the default run is the one that proves)")
        return 0 if ran else 1
    return 0 if certified else 1


def _run(args) -> int:
    if getattr(args, "scenario", "platoon") == "robots":
        return _run_robots(args)
    if getattr(args, "margins", None):
        print("corwa demo: error: --margins only applies to the robots scenario", file=sys.stderr)
        return 2
    from ..demo import run_demo
    cfg = getattr(args, "config", None)
    report = run_demo(Path(args.out), config_path=Path(cfg) if cfg else None, quick=bool(getattr(args, "quick", False)),
                      simulate=not getattr(args, "no_sim", False), noncooperative=bool(getattr(args, "noncoop", False)))
    print(json.dumps(report, indent=2))
    return 0 if report.get("ok") else 1


register("demo", "run the main end-to-end job and write its outputs to --out", _add, _run)
