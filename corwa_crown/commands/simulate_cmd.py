"""``corwa simulate``: closed-loop simulations of a certificate's controllers.

The scenario comes from ``--scenario``, else from the certificate directory's
config.yaml (``system.name``), else the default; a scenario with a simulate hook
runs its own comparison (the platoon: the paper's Table 1), any other certified
system (e.g. one plugged in with ``corwa certify --system``) the generic
reach-avoid rollouts of corwa_crown.sim: runs from the initial boxes, counts of
unsafe entries, operating-box exits and goal arrivals, and a state plot.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import register
from ..scenarios import add_scenario_options, check_options, get_scenario, with_hook

DEFAULT_SCENARIO = "platoon"


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default=None, choices=[s.name for s in with_hook("simulate")],
                   help=f"scenario whose comparison to run (default: the certificate's system, else "
                        f"{DEFAULT_SCENARIO})")
    p.add_argument("--cert-dir", default=None,
                   help="certificate directory (config.yaml + nets.pt, or checkpoints/last.pt)")
    p.add_argument("--system", default=None, metavar="MODULE:FACTORY",
                   help="factory that rebuilds the certified system (default: the one config.yaml records)")
    p.add_argument("--out", default="corwa_sim", help="output folder (default corwa_sim)")
    p.add_argument("--steps", type=int, default=2000, help="steps per run (default 2000)")
    p.add_argument("--runs", type=int, default=100, help="runs per seed (default 100)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (default 0)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_scenario_options(p, "simulate")


def _cert_system_name(d: Path):
    from ..systems.configio import load_yaml

    cfg = d / "config.yaml"
    if not cfg.is_file():
        return None
    return (load_yaml(cfg).get("system") or {}).get("name")


def _run(args) -> int:
    name = args.scenario
    if name is None and args.cert_dir is not None and args.system is None:
        name = _cert_system_name(Path(args.cert_dir))
        if name is not None and name not in {s.name for s in with_hook("simulate")}:
            return _generic(args)
    if name is None and args.system is not None:
        return _generic(args)
    sc = get_scenario(name or DEFAULT_SCENARIO)
    err = check_options(args, sc, "simulate", "simulate")
    if err:
        print(err, file=sys.stderr)
        return 2
    return int(sc.hook("simulate")(args) or 0)


def _generic(args) -> int:
    """Rollouts of a certificate whose system has no scenario simulate hook."""
    from ..certify import load_certificate
    from ..sim import closed_loop, plot_states, policy_controller, reach_avoid_metrics

    if args.cert_dir is None:
        print("corwa simulate: error: --system needs --cert-dir", file=sys.stderr)
        return 2
    sc_err = [f"--{o.dest.replace('_', '-')}" for s in with_hook("simulate") for o in s.simulate_options
              if getattr(args, o.dest, None) not in (None, False, o.kwargs.get("default"))]
    if sc_err:
        print(f"corwa simulate: error: {', '.join(sorted(set(sc_err)))} only apply to scenario comparisons",
              file=sys.stderr)
        return 2
    for name in ("steps", "runs"):
        if getattr(args, name) < 1:
            print(f"corwa simulate: error: --{name} must be >= 1", file=sys.stderr)
            return 2
    try:
        cert = load_certificate(args.cert_dir, args.system)
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"corwa simulate: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    system = cert.system
    ctrl = policy_controller(system, [p.eval() for p in cert.nets.pi])
    rows, files = {}, []
    for seed in args.seeds:
        run = closed_loop(system, ctrl, args.steps, args.runs, seed)
        rows[str(seed)] = reach_avoid_metrics(system, run)
        if not args.no_plots and seed == args.seeds[0]:
            files.append(str(plot_states(run, out / "states.png",
                                         title=f"certified controller, {args.runs} runs, seed {seed}")))
    md = ["| seed | runs | steps | unsafe runs | left operating box | goal at end | last first-goal step |",
          "|---|---|---|---|---|---|---|"]
    for s, r in rows.items():
        md.append(f"| {s} | {r['runs']} | {r['steps']} | {r['unsafe_runs']} | {r['left_operating_box_runs']} | "
                  f"{r['goal_at_end_runs']} | {r['max_first_goal_step']} |")
    md = "\n".join(md)
    (out / "table.md").write_text(md + "\n")
    (out / "table.json").write_text(json.dumps({"cert_dir": str(args.cert_dir), "rows": rows}, indent=2))
    print(md)
    print(f"\nwrote {', '.join([str(out / 'table.md'), str(out / 'table.json')] + files)}")
    return 0


register("simulate", "simulate a certificate's closed loop (scenario comparisons such as the platoon's Table 1, "
         "or generic reach-avoid rollouts)", _add, _run)
