#!/usr/bin/env python3
"""Inter-robot DL-VCBF queries (issue #16): optionally train the shared policy by CEGIS with the
pair queries in the loss, then dense-sample and verify every pair query; prints JSON.

    python3 tools/robots_pair.py --encoder deepsets --train-steps 300 --timeout 60 --out out/pair.json

Timings are wall-clock on whatever machine runs it (say how loaded it was when you quote them)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", default="deepsets", choices=["mlp", "deepsets", "gnn"])
    ap.add_argument("--seed", type=int, default=0, help="training / initialisation seed")
    ap.add_argument("--train-steps", type=int, default=0,
                    help="CEGIS optimiser steps with the pair queries in the hinge loss (0: the initialised policy)")
    ap.add_argument("--timeout", type=float, default=60.0, help="verifier timeout per pair query [s] (0: no verification)")
    ap.add_argument("--samples", type=int, default=100000, help="dense samples per query")
    ap.add_argument("--agent-gain", type=float, default=None, help="override the neighbour push gain [1/s]")
    ap.add_argument("--crowd", type=float, default=None,
                    help="pair_crowd [m]: split multi-neighbour queries at this L-inf distance of the other neighbours")
    ap.add_argument("--crowded", action="store_true",
                    help="also emit the '_crowded' queries (refuted for every policy under the even split)")
    ap.add_argument("--designed-push", action="store_true",
                    help="the designed neighbour push instead of the learned one (agent_learned false)")
    ap.add_argument("--agnostic", action="store_true", help="the policy-agnostic form of the pair queries")
    ap.add_argument("--only", default="", help="comma-separated query names (default: all pair queries)")
    ap.add_argument("--simulate", type=int, default=0,
                    help="roll the (trained) team out from this many initial states and measure the assumptions")
    ap.add_argument("--sim-steps", type=int, default=2400, help="steps per rollout (dt = 0.05 s)")
    ap.add_argument("--out", default=None, help="write the JSON here as well")
    a = ap.parse_args(argv)

    import numpy as np
    import torch

    from corwa_crown.certificate.query import query_fingerprint
    from corwa_crown.report import print_json
    from corwa_crown.scenarios.robots.cegis import (RobotCegisConfig, depends_on_training, robot_queries,
                                                    run_robots_cegis, verify_queries)
    from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
    from corwa_crown.scenarios.robots.pair_barrier import pair_coupling_report, pair_free_radius
    from corwa_crown.scenarios.robots.system import RobotTeamSystem

    torch.set_num_threads(1)
    system = RobotTeamSystem()
    cc = RobotCertConfig(pair_crowded_queries=a.crowded, agent_learned=not a.designed_push)
    if a.crowd is not None:
        cc = dataclasses.replace(cc, pair_crowd=a.crowd)
    if a.agent_gain is not None:
        cc = dataclasses.replace(cc, agent_gain=a.agent_gain)
    cfg = RobotCegisConfig(encoder=a.encoder, seed=a.seed, cert=cc, pair_barrier=True, pair_agnostic=a.agnostic,
                           verify=False,
                           rounds=1, steps=max(1, a.train_steps), time_budget_s=1e9)
    t0 = time.monotonic()
    if a.train_steps > 0:
        res = run_robots_cegis(system, cfg)
        cert = res.cert
        train = {"steps": a.train_steps, "seconds": res.train_seconds, "imitation_mse": res.imitation_mse}
    else:
        cert = RobotCertificate(system, cc, encoder=a.encoder, seed=a.seed)
        train = None
    qs = robot_queries(cert, cfg)
    dep = [q.name for q in qs if depends_on_training(q, cfg)]
    want = set(n for n in a.only.split(",") if n)
    pair = [q for q in qs if q.kind in ("pair_barrier", "pair_far") and (not want or q.name in want)]
    g = torch.Generator().manual_seed(123)
    rows = []
    for q in pair:
        z = q.sample(a.samples, g)
        with torch.no_grad():
            y = q.module(z).min(dim=1).values
        row = {"name": q.name, "n_in": q.n_in, "n_boxes": len(q.boxes), "sampled_min": float(y.min()),
               "sampled_argmin": z[int(torch.argmin(y))].tolist(), "fingerprint": query_fingerprint(q)[:16]}
        if a.timeout > 0:
            r = verify_queries([q], a.timeout)[0]
            row.update(verdict=r.verdict, seconds=r.seconds, certified_fraction=r.certified_fraction,
                       boxes=r.boxes, message=r.message, counterexample=r.counterexample)
        rows.append(row)
    sim = None
    if a.simulate > 0:
        from corwa_crown.scenarios.robots.metrics import robot_metrics, simulate
        from corwa_crown.scenarios.robots.nominal import policies_controller
        from corwa_crown.scenarios.robots.pair_barrier import pair_assumption_stats
        xs = torch.stack([system.initial_states(1, torch.Generator().manual_seed(s))[0] for s in range(a.simulate)])
        ro = simulate(system, policies_controller(system, cert.policies()), x0=xs, n_steps=a.sim_steps)
        sim = pair_assumption_stats(system, ro.states, cert)
        met = robot_metrics(system, ro)
        sim["mean_speed"] = float(np.mean(met.mean_speed))
    rep = {"encoder": a.encoder, "seed": a.seed, "agent_gain": cc.agent_gain, "train": train,
           "n_queries_with_pair": len(qs), "depend_on_training": dep, "n_depend_on_training": len(dep),
           "pair_free_radius": pair_free_radius(cert), "coupling": pair_coupling_report(cert),
           "queries": rows, "simulation": sim, "seconds": time.monotonic() - t0}
    print_json(rep, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
