"""The paper's platoon Table 1 (tracking RMSE, average TTC) side by side for several
controllers and leader profiles, and a Monte Carlo safety/reach check.

Fairness: for each seed, the same initial states (uniform in the initial box)
and the same leader speed sequences are used for every controller.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .metrics import DEFAULT_TTC_CAP_S, DEFAULT_TTC_THRESHOLD_S, compute_metrics, in_box_all_time
from .rollout import Controller, RolloutResult, rollout, sample_initial_states

# the row label of metrics over every leader profile together (simulate_table(pooled=True))
POOLED = "all leaders"
# paper Table 1 (platoon): column, tracking RMSE [m/s], average TTC [s]; keyed by the
# prefix of our controller label it is compared with
PAPER_TABLE1 = {"nominal": ("Original", 0.3844, 27.3826), "non-cooperative": ("Non-Cooperative", 0.4354, 24.0206),
                "cooperative": ("Cooperative", 0.4294, 27.8819)}

# (column title, metrics key, format) of the markdown table
COLUMNS = [
    ("tracking RMSE vs v0 [m/s]", "tracking_rmse", "{:.4f}"),
    ("RMSE vs v* [m/s]", "tracking_rmse_vstar", "{:.4f}"),
    ("avg TTC [s]", "avg_ttc_s", "{:.2f}"),
    ("min TTC [s]", "min_ttc_s", "{:.2f}"),
    ("TET [s/run]", "tet_s", "{:.2f}"),
    ("min spacing [m]", "min_spacing_m", "{:.2f}"),
    ("unsafe runs", "unsafe_runs", "{:d}"),
    ("collision runs", "collision_runs", "{:d}"),
    ("goal reached", "goal_reached_runs", "{:d}"),
    ("mean goal time [s]", "goal_time_s_mean", "{:.1f}"),
]


def leader_profiles(system) -> Dict[str, object]:
    """The three leader profiles of the system's leader config: "constant" (its
    speed), "random" (bounded random acceleration) and "trace" (the recorded CSV,
    checked against the leader assumption)."""
    from ..leader import make_leader
    lc = system.cfg.leader
    return {k: make_leader(dataclasses.replace(lc, kind=k), system.dt) for k in ("constant", "random", "trace")}


def _concat(results: Sequence[RolloutResult]) -> RolloutResult:
    return RolloutResult(np.concatenate([r.states for r in results]), np.concatenate([r.v0 for r in results]),
                         np.concatenate([r.u for r in results]), results[0].dt, dict(results[0].info))


def _fmt(v, fmt: str) -> str:
    if v is None:
        return "n/a"
    return fmt.format(int(v)) if fmt.endswith("d}") else fmt.format(float(v))


def markdown_table(rows: List[dict], ttc_cap_s: float = DEFAULT_TTC_CAP_S) -> str:
    """Markdown table of ``rows`` (one per controller x profile) with a footnote."""
    ttc_threshold_s = rows[0].get("ttc_threshold_s", DEFAULT_TTC_THRESHOLD_S) if rows else DEFAULT_TTC_THRESHOLD_S
    head = ["controller", "leader", "runs"] + [c[0] for c in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["controller"]), str(r["profile"]), str(r["runs"])] + [_fmt(r.get(k), f) for _, k, f in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"Tracking RMSE: sqrt of the mean of (v_i - v0)^2 over runs, followers and steps (v0 = leader "
                 f"speed); avg TTC: mean of min(s_i / (v_i - v_pred), {ttc_cap_s:g} s) over samples with positive "
                 f"closing speed; TET: time per run with TTC <= {ttc_threshold_s:g} s (summed over followers); "
                 f"unsafe: s < s_min; collision: s <= 0; goal reached: runs ending with every follower settled in "
                 f"the goal box.")
    return "\n".join(lines)


def simulate_table(system, controllers: Dict[str, Controller], profiles: Dict[str, object], seeds: Sequence[int],
                   n_steps: int = 2000, n_runs: int = 100, ttc_cap_s: float = DEFAULT_TTC_CAP_S,
                   x0: Optional[np.ndarray] = None, pooled: bool = False) -> Tuple[List[dict], str]:
    """Rows (one per (controller, profile), metrics pooled over seeds x n_runs runs)
    and the markdown table.

    For seed s: initial states ``sample_initial_states(system, n_runs, s)`` (or the
    given x0 (n_runs, q, 2) for every seed) and leader speeds
    ``profile.speeds(n_steps, n_runs, s)``, shared by every controller.
    pooled: also one row per controller with profile ``POOLED`` whose metrics are
    computed on the runs of every profile together (what :func:`paper_table` reads).
    """
    if not controllers or not profiles or not list(seeds):
        raise ValueError("need at least one controller, one profile and one seed")
    rows: List[dict] = []
    cache = {}
    for pname, prof in profiles.items():
        for seed in seeds:
            x = sample_initial_states(system, n_runs, seed) if x0 is None else np.asarray(x0, dtype=np.float64)
            cache[(pname, seed)] = (x, prof.speeds(int(n_steps), int(x.shape[0]), int(seed)))
    for cname, ctrl in controllers.items():
        every: List[RolloutResult] = []
        for pname, prof in profiles.items():
            t0 = time.perf_counter()
            res = [rollout(system, ctrl, prof, cache[(pname, s)][0], n_steps, s, v0=cache[(pname, s)][1])
                   for s in seeds]
            every.extend(res)
            m = compute_metrics(system, _concat(res), ttc_cap_s=ttc_cap_s)
            row = {"controller": cname, "profile": pname, "seeds": [int(s) for s in seeds]}
            row.update(m)
            row["wall_s"] = round(time.perf_counter() - t0, 3)
            rows.append(row)
        if pooled:
            row = {"controller": cname, "profile": POOLED, "seeds": [int(s) for s in seeds]}
            row.update(compute_metrics(system, _concat(every), ttc_cap_s=ttc_cap_s))
            rows.append(row)
    return rows, markdown_table(rows, ttc_cap_s)


def paper_table(rows: List[dict], paper: Dict[str, Tuple[str, float, float]] = None,
                ttc_cap_s: float = DEFAULT_TTC_CAP_S) -> str:
    """Markdown: tracking RMSE and average TTC of each controller (its ``POOLED``
    row: every leader profile together) beside the paper's Table 1.  paper maps a
    prefix of our controller name to (the paper's column, RMSE, avg TTC)."""
    paper = PAPER_TABLE1 if paper is None else paper
    lines = ["| controller (ours) | tracking RMSE [m/s] | avg TTC [s] | paper column | paper RMSE | paper avg TTC |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        if r["profile"] != POOLED:
            continue
        ref = next((v for k, v in paper.items() if str(r["controller"]).startswith(k)), None)
        ours = [_fmt(r.get("tracking_rmse"), "{:.4f}"), _fmt(r.get("avg_ttc_s"), "{:.2f}")]
        theirs = [ref[0], f"{ref[1]:.4f}", f"{ref[2]:.2f}"] if ref else ["-", "-", "-"]
        lines.append("| " + " | ".join([str(r["controller"])] + ours + theirs) + " |")
    lines.append("")
    lines.append(f"Ours: {rows[0]['runs'] if rows else 0} runs per leader profile, pooled over the constant, random "
                 f"and trace leaders; TTC capped at {ttc_cap_s:g} s. The paper's Original is a MAPPO-trained "
                 f"policy (ours: the clipped linear law) and it does not state its platoon's spacing, TTC cap or "
                 f"leader profile, so only the ordering of the columns is comparable.")
    return "\n".join(lines)


def monte_carlo_check(system, controller: Controller, n_runs: int = 1000, n_steps: int = 2000, seed: int = 0,
                      leader=None) -> Dict[str, object]:
    """Roll out n_runs random initial states (uniform in the initial box) under
    ``leader`` (default: the system's configured leader) and count runs that
    ever enter the unsafe set (s < s_min), that end settled in the goal box, and
    that stay in the operating box throughout."""
    leader = system.make_leader() if leader is None else leader
    x0 = sample_initial_states(system, n_runs, seed)
    t0 = time.perf_counter()
    res = rollout(system, controller, leader, x0, n_steps, seed)
    wall = time.perf_counter() - t0
    m = compute_metrics(system, res)
    op = system.cfg.operating
    stay = in_box_all_time(res, op.s, op.v)
    return {"runs": int(n_runs), "steps": int(n_steps), "seed": int(seed),
            "unsafe_runs": m["unsafe_runs"], "goal_reached_runs": m["goal_reached_runs"],
            "stayed_in_operating_box_runs": int(stay.sum()), "min_spacing_m": m["min_spacing_m"],
            "goal_time_s_max": m["goal_time_s_max"], "rollout_wall_s": round(wall, 3)}
