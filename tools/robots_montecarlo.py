#!/usr/bin/env python3
"""Monte Carlo check of a trained robot team (issue 16): roll a certificate saved by
`corwa demo robots` (certificate_<variant>.pt in its --out folder) out from many random initial
states on the continuous-time plant (wheel speeds held over each period), and print JSON: obstacle
and wall contacts, inter-robot distances below the pair barrier's d and below contact, the pair
certificate's assumptions A1-A3 as counted on the runs, and the Table 3 metrics.

    python3 tools/robots_montecarlo.py --run out/robots --variant deepsets --runs 1000 --steps 600

This is sampling, not a proof: it says what these runs did."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    from corwa_crown.verify.executor_options import positive_int
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="output folder of `corwa demo robots`")
    ap.add_argument("--variant", default="deepsets", help="which certificate_<variant>.pt to load")
    ap.add_argument("--runs", type=positive_int, default=1000, help="random initial states (seeds 0..runs-1)")
    ap.add_argument("--steps", type=positive_int, default=600, help="steps per run (dt = 0.05 s; 600 = 30 s)")
    ap.add_argument("--robots", type=int, default=4, choices=[4, 16], help="team size (16: the reuse team)")
    ap.add_argument("--chunk", type=positive_int, default=100, help="runs simulated together (memory)")
    ap.add_argument("--out", default=None, help="write the JSON here as well")
    a = ap.parse_args(argv)
    path = Path(a.run) / f"certificate_{a.variant}.pt"
    if not path.is_file():
        ap.error(f"{path}: no such file (run `corwa demo robots --out {a.run}` first)")

    import numpy as np
    import torch

    from corwa_crown.report import print_json
    from corwa_crown.scenarios.robots.continuous import SampledRobotTeam
    from corwa_crown.scenarios.robots.demo import load_certificate, sixteen_robot_config
    from corwa_crown.scenarios.robots.metrics import robot_metrics, simulate
    from corwa_crown.scenarios.robots.nominal import policies_controller
    from corwa_crown.scenarios.robots.pair_barrier import pair_assumption_stats
    from corwa_crown.scenarios.robots.policy import team_policies
    from corwa_crown.scenarios.robots.system import RobotTeamSystem

    torch.set_num_threads(1)
    t0 = time.monotonic()
    base = RobotTeamSystem()
    cfg = base.cfg if a.robots == 4 else sixteen_robot_config(base.cfg)
    system, cont = RobotTeamSystem(cfg), SampledRobotTeam(cfg)
    cert = load_certificate(path, system)
    pols = team_policies(cont, cert.core, cert.cfg, cert.blind)
    mins = {"obstacle": [], "inter": []}
    speeds, stats = [], []
    for s0 in range(0, a.runs, a.chunk):
        seeds = range(s0, min(a.runs, s0 + a.chunk))
        x0 = torch.stack([system.initial_states(1, torch.Generator().manual_seed(s))[0] for s in seeds])
        with torch.no_grad():
            ro = simulate(cont, policies_controller(cont, pols), x0=x0, n_steps=a.steps)
        m = robot_metrics(cont, ro)
        mins["obstacle"].append(m.min_obstacle_distance)
        mins["inter"].append(m.min_inter_agent_distance)
        speeds.append(m.mean_speed_episode)
        stats.append(pair_assumption_stats(system, ro.states, cert))
    obs, inter = np.concatenate(mins["obstacle"]), np.concatenate(mins["inter"])
    d = float(cert.cfg.pair_distance)
    rep = {"run": str(path), "variant": a.variant, "robots": a.robots, "runs": a.runs, "steps": a.steps,
           "plant": "continuous (wheel speeds held over each period)",
           "obstacle_or_wall_contacts": int((obs <= 0.0).sum()), "min_obstacle_distance": float(obs.min()),
           "runs_with_pair_below_d": int((inter < d).sum()), "pair_distance_d": d,
           "min_inter_agent_distance": float(inter.min()),
           "mean_speed_episode": float(np.mean(np.concatenate(speeds))),
           "assumptions": {k: sum(st[k] for st in stats) for k in
                           ("A1_robot_steps_outside_pair_region", "A1_pushed_robot_steps", "A1_violations",
                            "A2_violations", "crowded_robot_steps",
                            "robot_steps", "pair_steps_below_d")},
           "note": "sampled runs, not a proof", "seconds": time.monotonic() - t0}
    print_json(rep, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
