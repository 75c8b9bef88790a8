"""CLI hooks of the robot team scenario (``corwa demo robots``)."""
from __future__ import annotations

from pathlib import Path


def _verdicts(obj) -> list:
    """Every 'verdict' value anywhere in a nested report."""
    if isinstance(obj, dict):
        own = [obj["verdict"]] if isinstance(obj.get("verdict"), str) else []
        return own + [v for x in obj.values() for v in _verdicts(x)]
    if isinstance(obj, list):
        return [v for x in obj for v in _verdicts(x)]
    return []


def run_demo_cli(args) -> int:
    """``corwa demo robots``: the encoder ablation, verification and 16-robot reuse."""
    import sys

    from ...verify.executor import ExecutorError
    import os

    from ...verify.executor_options import ExecutorSettings, SettingsError, settings_from_args
    from .demo import run_robots_demo
    try:
        # default: the query verification on two worker processes where there are two CPUs (the
        # verdicts do not depend on it: every query has a box budget); --workers 1 runs in-process
        base = ExecutorSettings(workers=max(1, min(2, os.cpu_count() or 1)))
        report = run_robots_demo(Path(args.out), quick=bool(getattr(args, "quick", False)),
                                 margins=getattr(args, "margins", None) or "sampled",
                                 executor_settings=settings_from_args(args, base))
    except (SettingsError, ExecutorError) as e:   # bad flags; Ray missing (the message says how to install it)
        print(f"corwa demo robots: error: {e}", file=sys.stderr)
        return 2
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
    for name, pb in report.get("pair_barrier", {}).items():
        a, z = pb["assumptions"], pb.get("zeroed_push")
        print(f"pair barrier, {name}: Upsilon_pair {'ok' if pb['coupling']['ok'] else 'FAILED'}; measured on "
              f"{a['runs']} continuous-plant runs (not proven): min pair distance {a['min_pair_distance']:.3f} m, "
              f"A1 violations (pushed robot with a neighbour closer than rho_free) {a.get('A1_violations', '-')}/"
              f"{a['robot_steps']} robot-steps ({a.get('A1_pushed_robot_steps', '-')} pushed), A2 violations {a['A2_violations']}, A3 crowded robot-steps "
              f"{a['crowded_robot_steps']}"
              + (f"; push net zeroed: {z['n_sat']}/{z['n_queries']} pair queries refuted" if z else ""))
    verdicts = _verdicts(report.get("verification", {}))
    n_ok = sum(v == "unsat" for v in verdicts)
    coupling_ok = all(c.get("ok", False) for c in report.get("coupling", {}).values()) and \
        all(pb["coupling"]["ok"] for pb in report.get("pair_barrier", {}).values())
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
