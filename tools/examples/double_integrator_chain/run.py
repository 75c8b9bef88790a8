"""Certified learning on a user-defined system: three chained double integrators.

    python tools/examples/double_integrator_chain/run.py [--out DIR]

Registers the system (chain.py) and loads config.yaml, then
  1. round 0: verifies the prior (the modal design, every learned part zero) from
     exported ONNX + VNN-LIB files: some query is refuted, and onnxruntime reproduces
     its counterexample (DIR/round0);
  2. certify(): CEGIS trains the policy residuals, V's network parts phi, the barrier
     networks and Upsilon on top of the prior until every query is proven (DIR);
  3. ablation: the final certificate with its learned parts zeroed is verified again
     from files (the queries round 0 refuted; DIR/zeroed): refuted again
     (--ablate-parts: every query, zeroing the policy residuals, h or phi alone);
  4. rollouts of the learned controllers from the initial set.
Prints one JSON report (also DIR/learning.json); exits 0 iff every query is unsat within
its box budget with no wall-clock cap hit, the side checks pass, round 0 and the
ablation each have an onnxruntime-confirmed refutation, and no rollout is unsafe or
misses the goal.  Afterwards the CLI works on DIR, with this folder on PYTHONPATH (the
certificate records the factory chain:chain_factory):

    PYTHONPATH=tools/examples/double_integrator_chain corwa simulate --cert-dir DIR --runs 20
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # so that the recorded factory "chain:chain_factory" imports

import torch  # noqa: E402

import corwa_crown as cc  # noqa: E402
from corwa_crown.certificate.ablation import (confirmed_refutations, learned_magnitudes, verify_from_onnx,  # noqa: E402
                                              zero_learned_parts)
from corwa_crown.certify import initial_nets, with_fixed_levels  # noqa: E402
from corwa_crown.sim import closed_loop, policy_controller, reach_avoid_metrics  # noqa: E402
from chain import chain_factory  # noqa: E402


def verdicts(res: dict) -> dict:
    return {k: {"verdict": v["verdict"], "boxes": v["boxes"], "seconds": round(v["seconds"], 2),
                "onnxruntime_output": (v["counterexample"] or {}).get("y_onnxruntime")} for k, v in res.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="chain_certificate", help="certificate directory (default chain_certificate)")
    ap.add_argument("--runs", type=int, default=1000, help="simulated runs from the initial set")
    ap.add_argument("--ablate-parts", action="store_true",
                    help="also verify every query with one learned part (pi, h, phi) zeroed at a time (slower)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cc.register("chain", chain_factory, overwrite=True)
    cfg = cc.load_certify_config(HERE / "config.yaml")
    system, out, t0 = cfg.build_system(), Path(args.out), time.monotonic()
    log = lambda s: print(f"[{time.monotonic() - t0:6.1f} s] {s}", file=sys.stderr, flush=True)  # noqa: E731
    # the same box budget and search settings as certify()'s final pass: load-independent verdicts
    budget = dict(timeout=cfg.train.final_timeout, max_boxes=cfg.train.final_max_boxes, bab=cfg.train.bab)

    prior = initial_nets(system, cfg)                      # what CEGIS starts from
    round0 = verify_from_onnx(system, zero_learned_parts(prior), with_fixed_levels(system, prior, cfg).certificate,
                              out / "round0", log=lambda s: log("round 0 " + s), **budget)
    refuted0 = confirmed_refutations(round0)
    t1 = time.monotonic()

    cert = cc.certify(system, cfg, out=out, log=log)
    t2 = time.monotonic()

    zeroed = verify_from_onnx(system, zero_learned_parts(cert.nets), cert.config.certificate, out / "zeroed",
                              names=refuted0 or None, log=lambda s: log("zeroed " + s), **budget)
    refuted_zeroed = confirmed_refutations(zeroed)
    parts = {part: confirmed_refutations(verify_from_onnx(
        system, zero_learned_parts(cert.nets, [part]), cert.config.certificate, out / f"zeroed_{part}",
        log=lambda s, p=part: log(f"{p} zeroed " + s), **budget)) for part in ("pi", "h", "phi") if args.ablate_parts}
    t3 = time.monotonic()

    run = closed_loop(system, policy_controller(system, cert.nets.pi), n_steps=300, n_runs=args.runs, seed=0)
    sim = reach_avoid_metrics(system, run)
    caps = cert.report["budgets"]["wall_clock_caps_hit"] + [
        f"{tag} {k}" for tag, res in (("round0", round0), ("zeroed", zeroed)) for k, v in res.items()
        if v["stopped_by"] == "wall_cap"]
    final = {q["name"]: {"verdict": q["verdict"], "boxes": q["boxes"], "seconds": round(q["seconds"], 2)}
             for q in cert.report["queries"]}
    learned = learned_magnitudes(system, cert.nets)
    report = {
        "round0": verdicts(round0), "round0_refuted_confirmed_by_onnxruntime": refuted0,
        "final": final, "all_unsat": cert.all_unsat, "side_checks_ok": cert.report["checks"]["ok"],
        "rounds": cert.report["rounds"],
        "zeroed": verdicts(zeroed), "zeroed_refuted_confirmed_by_onnxruntime": refuted_zeroed,
        "one_part_zeroed_refuted_confirmed_by_onnxruntime": parts or "not run (--ablate-parts)",
        "max_abs_pi_minus_nominal_on_initial": {i: m["max_abs_pi_minus_nominal_on_initial"] for i, m in learned.items()},
        "learned": learned, "simulation": sim, "wall_clock_caps_hit": caps,
        "box_budgets": cert.report["budgets"],
        "seconds": {"round0": round(t1 - t0, 1), "certify": round(t2 - t1, 1), "zeroed": round(t3 - t2, 1),
                    "total": round(time.monotonic() - t0, 1)},
    }
    report["ok"] = bool(cert.ok and refuted0 and refuted_zeroed and not caps and sim["unsafe_runs"] == 0
                        and sim["left_operating_box_runs"] == 0 and sim["goal_at_end_runs"] == sim["runs"])
    (out / "learning.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
