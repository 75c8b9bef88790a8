"""Robot-team demo and ablation (issue #6): paper Table 3 analogue plus per-query verdicts.

``run_ablation`` trains one certificate per variant with
:func:`corwa_crown.scenarios.robots.cegis.run_robots_cegis` (MLP, DeepSets, GNN
encoders, and a non-cooperative baseline: DeepSets with its neighbour slots
masked out and barrier coupling mu_c = 0), simulates every trained team policy
and the APF nominal law on the same ``n_seeds`` initial states (drawn from the
initial boxes with seeds 0..n_seeds-1), reports mean +- std over those seeds of
mean speed, minimum obstacle distance and minimum inter-agent distance, runs the
same learned controllers on a 16-robot team, writes PNG plots and a report.json
with every query's verdict.  ``run_robots_demo(out_dir, quick)`` is the entry
point for ``corwa demo robots``.

Seeds are initial-condition seeds; by default each variant is trained once (training
seed ``train_seed``), so the std says nothing about training variance; with
``train_seeds`` > 1 every variant is trained and verified that many times and the
tables pool all runs (mean +- std over training seeds x initial states).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from .certificate import RobotCertConfig, RobotCertificate, coupling_report
from .policy import team_policies
from .metrics import RobotRollout, plot_robots, robot_metrics, simulate
from .plots import ablation_plots, plot_sampled_deviation
from ...report import write_report
from .system import RobotTeamConfig, RobotTeamSystem
from .continuous import SampledRobotTeam
from .nominal import policies_controller
from .queries import initial_positions_safe
from .cegis import RobotCegisConfig, budget_kwargs, robot_queries, run_robots_cegis, verify_queries

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "robots.yaml"


@dataclass
class RobotBudgets:
    """What decides the verdicts of one ablation run, and its safety caps.

    max_boxes / barrier_max_boxes / pair_max_boxes: box budgets per query (see
    RobotCegisConfig; None: unbudgeted, then the wall clock decides); query_timeout_s,
    barrier_timeout_s, pair_timeout_s (None: query_timeout_s) and budget_per_variant_s
    [s]: wall-clock caps, reported in report.json ``budgets`` when they stop anything.
    The built-in values are the unbudgeted ones of before; configs/robots.yaml
    (section ``budgets``) sets the budgets."""

    max_boxes: Optional[int] = None
    barrier_max_boxes: Optional[int] = None
    pair_max_boxes: Optional[int] = None
    query_timeout_s: float = 30.0
    barrier_timeout_s: float = 150.0
    pair_timeout_s: Optional[float] = None
    budget_per_variant_s: float = 300.0


def _quick_budgets() -> RobotBudgets:
    return RobotBudgets(query_timeout_s=1.5, barrier_timeout_s=1.5, budget_per_variant_s=40.0)


@dataclass
class RobotBudgetsConfig:
    """Section ``budgets`` of configs/robots.yaml: the default run and the --quick one."""

    default: RobotBudgets = field(default_factory=RobotBudgets)
    quick: RobotBudgets = field(default_factory=_quick_budgets)


def load_budgets(path: Optional[str] = None) -> RobotBudgetsConfig:
    """The ``budgets`` section of ``path`` (default configs/robots.yaml); built-in
    defaults when the file or the section is missing."""
    from ...systems.configio import from_mapping, load_yaml
    p = Path(path) if path is not None else CONFIG
    if path is None and not p.is_file():
        return RobotBudgetsConfig()
    data = load_yaml(p)
    if "budgets" not in data:
        return RobotBudgetsConfig()
    return from_mapping(RobotBudgetsConfig, data["budgets"] or {}, f"{p.name}: budgets")


def budgets_report(b: RobotBudgets, pair_barrier: bool, cegis: Dict[str, dict], cert16: Dict[str, dict]) -> dict:
    """report.json ``budgets``: the budgets, whether they alone decide the verdicts, and
    every place a wall-clock cap acted (queries it stopped or skipped, training it cut)."""
    hit, cut = [], []

    def scan(label, queries):
        for q in queries:
            if q.get("stopped_by") == "wall_cap" or q.get("source") == "skipped":
                hit.append(f"{label}:{q['name']}")

    for name, r in cegis.items():
        for k, run in enumerate([r] + list(r.get("other_train_seeds", []))):
            label = name if k == 0 else f"{name}#seed{k}"
            scan(label, run.get("queries", []))
            if run.get("time_budget_hit"):
                cut.append(label)
    for name, c in cert16.items():
        scan(f"{name}@{c.get('n_robots', 16)}", c.get("queries", []))
    # every query has a budget when max_boxes (the fallback of the other two) is set
    return {"max_boxes": b.max_boxes, "barrier_max_boxes": b.barrier_max_boxes,
            "pair_max_boxes": b.pair_max_boxes if pair_barrier else None,
            "deterministic": b.max_boxes is not None and not hit and not cut,
            "wall_clock_caps_s": {"query": b.query_timeout_s, "barrier": b.barrier_timeout_s,
                                  "pair": b.pair_timeout_s, "per_variant": b.budget_per_variant_s},
            "wall_clock_caps_hit": hit, "training_cut_by_time_budget": cut}

METRICS = ("mean_speed", "mean_speed_episode", "min_obstacle_distance", "min_inter_agent_distance", "formation_error",
           "final_formation_error", "leader_final_distance")

PROVEN = (
    "Barrier queries (barrier_decrease, barrier_hmax, barrier_unsafe, barrier_safe), when all unsat: every robot "
    "that starts in S_0 never enters an obstacle disc (the barrier is on the Euclidean distance) and never "
    "leaves X_in, for any team size and "
    "any neighbourhood (one policy-agnostic decrease query covers k = 0..M-1 present neighbours: the learned term "
    "is a free input in the twist box, the coupling mu_c sum_j h_j is bounded by k H with H >= h proven by "
    "barrier_hmax), {plant}. Lyapunov queries (lyap_*), when all unsat: "
    "while a robot is in its arrival box (leader: P_L; follower i: P_i, chosen so that the leader is then in the "
    "push-free gate region Q) with V(e) <= b and every present neighbour at L-inf distance >= lyap_min_sep, "
    "V(e+) <= (1 - T a_V) V(e) + T delta, {V <= b} stays inside E_L and {V <= delta/a_V} inside the goal box of e. "
    "Leader reach queries (lyap_reach_*), when all unsat: from V(e) <= reach_level (|e| up to about 3 m, inside "
    "Q) the leader's V drops by T reach_rate per step until V <= b, so it reaches the level set above in at most "
    "(reach_level - b) / (T reach_rate) steps, under the same neighbour-separation condition. "
    "Inside Q the policy is the fixed formation prior (the learned encoder term is gated off there and the "
    "neighbour push is off at that separation), so the Lyapunov verdicts do not depend on the encoder; the "
    "queries are posed over (e, d) / (e, d - v0) only, which is exact on their boxes. NOT proven: the leader reaching "
    "{V <= reach_level} through the obstacle field, the followers' convergence outside their boxes P_i. "
    "Pair queries (pair_*, inter-robot DL-VCBF h_ij = |p_j - p_i|^2 - d^2 over the potential-communication "
    "pairs, Upsilon_pair = -a_pair I), when all unsat: every pair that starts at distance >= d keeps it at every "
    "sample step ({plant_pair}), for every mask pattern (prefix k = 1..M-1 present slots) and every "
    "switching sequence, through the learned neighbour push (the queries read its weights; the encoder term is a "
    "free input in the twist box), under three assumptions that are measured on the rollouts "
    "(pair_barrier.assumptions), not proven: A1 no robot whose obstacle or wall push acts has another robot "
    "closer than rho_free (pair_far proves every pair beyond it for every twist), A2 every pair closer than "
    "d + 2 step_reach in both robots' slots (implied by A3 with the default constants: "
    "coupling.A2_implied_by_A3), A3 no robot with a neighbour closer than rho_free and another robot at L-inf "
    "distance < pair_crowd (the pushed and the crowded cases are refuted for every policy under the even split "
    "of the pair condition). "
    "A sat/timeout/unknown query proves nothing. Verdicts marked 'reused' come from an identical query "
    "(same function and boxes, by fingerprint) verified earlier in the same run.")

PLANTS = {
    "sampled": "on the continuous-time plant with wheel speeds held over each period, at the sample instants, and "
               "between samples for the unsafe set (drift inputs widened by the sound bound eta, barrier_unsafe on "
               "the unsafe set grown by one period's reach: see model_error)",
    "euler": "on the forward-Euler model of the plant (no statement about the continuous-time plant)",
    "theorem3": "on the forward-Euler model with the paper's Theorem 3 margins e^V, e^h subtracted; those margins are "
                "built from estimated constants (model_error.theorem3), so the continuous-time reading rests on "
                "estimates, not bounds",
}


def what_is_proven(margins: str) -> str:
    """The statement an all-unsat set makes, for plant reading ``margins``."""
    pair = ("the continuous-time plant at the samples, distance >= d - 2 step_reach between them"
            if margins == "sampled" else "the forward-Euler model")
    return PROVEN.replace("{plant}", PLANTS[margins]).replace("{plant_pair}", pair)


def save_certificate(path: Path, cert: RobotCertificate, cfg: RobotCegisConfig) -> None:
    """The trained nets and what rebuilds them (:func:`load_certificate`)."""
    torch.save({"state_dict": cert.state_dict(), "cert_config": dataclasses.asdict(cert.cfg),
                "encoder": cfg.encoder, "hidden": list(cfg.hidden), "seed": cfg.seed, "blind": cfg.blind,
                "h_net_scale": cfg.h_net_scale}, path)


def load_certificate(path: Path, system: RobotTeamSystem) -> RobotCertificate:
    """A certificate saved by :func:`save_certificate`, for ``system`` (same K and obstacles; the
    team size may differ, as for the 16-robot reuse)."""
    d = torch.load(path, map_location="cpu", weights_only=False)
    cert = RobotCertificate(system, RobotCertConfig(**d["cert_config"]), encoder=d["encoder"],
                            hidden=tuple(d["hidden"]), seed=d["seed"], blind=d["blind"], h_net_scale=d["h_net_scale"])
    cert.load_state_dict(d["state_dict"])
    return cert


def pair_section(system: RobotTeamSystem, cert: RobotCertificate, cfg: RobotCegisConfig, rollout: RobotRollout,
                 cache: dict, max_boxes: int = 20000) -> dict:
    """The pair barrier's side conditions for one trained variant: Upsilon_pair (pair_coupling_report),
    the assumptions A1-A3 measured on ``rollout`` (pair_assumption_stats), and the learned push's
    ablation: every pair query re-verified with the push net zeroed (box budget ``max_boxes``), whose
    refutations show that the trained weights carry the proofs."""
    import copy

    from .pair_barrier import pair_assumption_stats, pair_coupling_report
    out = {"coupling": pair_coupling_report(cert), "assumptions": pair_assumption_stats(system, rollout.states, cert)}
    if not cert.core.agent.learned:
        out["zeroed_push"] = None
        return out
    zero = copy.deepcopy(cert)
    zero.core.agent.zero_()
    qs = [q for q in robot_queries(zero, cfg) if q.kind == "pair_barrier"]
    res = verify_queries(qs, cfg.query_timeout_s, cfg.probe_samples, cache=cache, max_boxes=max_boxes)
    out["zeroed_push"] = {"n_queries": len(res), "n_sat": sum(r.verdict == "sat" for r in res),
                          "max_boxes": max_boxes, "verdicts": {r.name: r.verdict for r in res}}
    return out


def sixteen_robot_config(base: RobotTeamConfig) -> RobotTeamConfig:
    """The same scene with 16 robots: 15 followers on a 3 x 5 grid behind the leader."""
    offs = [[-float(r + 1), 0.8 * (c - 2)] for r in range(3) for c in range(5)]
    return dataclasses.replace(base, n_robots=16, formation_offsets=offs)


def _pool(runs: List[RobotRollout]) -> RobotRollout:
    """One rollout holding the runs of several (same length, same dt)."""
    if len(runs) == 1:
        return runs[0]
    return RobotRollout(states=np.concatenate([r.states for r in runs]), u=np.concatenate([r.u for r in runs]),
                        dt=runs[0].dt)


def _summ(m) -> Dict[str, float]:
    s = m.summary()
    return {k: s[k] for k in list(METRICS) + [k + "_std" for k in METRICS] + ["leader_reached_frac"]}


def _variants(encoders: Sequence[str], noncoop: bool) -> List[dict]:
    out = [{"name": e, "encoder": e, "blind": False} for e in encoders]
    if noncoop:
        out.append({"name": "noncoop", "encoder": "deepsets", "blind": True})
    return out


def markdown_table(rows: Dict[str, Dict[str, float]]) -> str:
    head = ("| controller | mean speed, first 30 s [m/s] | mean speed, whole run [m/s] | min obstacle dist [m] | "
            "min inter-agent dist [m] | formation err [m] | leader reached |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for name, s in rows.items():
        f = lambda k: f"{s[k]:.3f} ± {s[k + '_std']:.3f}"  # noqa: E731
        lines.append(f"| {name} | {f('mean_speed_episode')} | {f('mean_speed')} | {f('min_obstacle_distance')} | "
                     f"{f('min_inter_agent_distance')} | {f('formation_error')} | {s['leader_reached_frac']:.2f} |")
    return "\n".join(lines)


def verdict_table(results: Dict[str, dict]) -> str:
    names = []
    for r in results.values():
        for q in r["queries"]:
            if q["name"] not in names:
                names.append(q["name"])
    lines = ["| query | " + " | ".join(results) + " |", "|---|" + "---|" * len(results)]
    for n in names:
        cells = []
        for r in results.values():
            q = next((q for q in r["queries"] if q["name"] == n), None)
            cells.append("-" if q is None else f"{q['verdict']} ({q['seconds']:.1f} s, {q['certified_fraction']:.2f})")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


MARGINS = ("sampled", "euler", "theorem3")


def model_error_section(system, margins: str, quick: bool) -> tuple:
    """(RobotCertConfig for the cooperative variants, report section) for ``margins``:
    "sampled" (default): queries on the continuous plant via the sound bound eta;
    "euler": the forward-Euler model exactly; "theorem3": the Euler model with the
    paper's e^V, e^h subtracted (computed here; built from estimates, so labelled)."""
    if margins not in MARGINS:
        raise ValueError(f"margins must be one of {MARGINS}, got {margins!r}")
    from .margins import sampled_data_bound
    from .theorem3 import robot_theorem3_margins, surrogate_eps_hat
    base = RobotCertConfig(plant_model="euler" if margins != "sampled" else "sampled")
    eps, sur = surrogate_eps_hat(system, n_runs=2 if quick else 4, steps=400 if quick else 1500)
    # V and h are not trained (RobotCegisConfig train_V / train_h off), so these constants,
    # computed on the untrained certificate, are those of every trained one
    t3 = robot_theorem3_margins(RobotCertificate(system, base), eps, n=1000 if quick else 4000)
    cc = dataclasses.replace(base, e_V=t3.e_V, e_h=t3.e_h) if margins == "theorem3" else base
    sec = {"margins": margins, "plant_model": cc.plant_model,
           "sampled_data": sampled_data_bound(system, cc).to_dict(), "surrogate": sur,
           "theorem3": t3.to_dict(), "theorem3_used_in_queries": margins == "theorem3",
           "per_step_budget": {"T_e_V": system.dt * t3.e_V, "T_e_h": system.dt * t3.e_h,
                               # the same with eps_hat = 0 (an exact model): the discretisation part alone
                               "T_e_V_exact_model": system.dt * (t3.e_V - t3.constants["L_V"].value * eps.value),
                               "T_e_h_exact_model": system.dt * (t3.e_h - t3.constants["L_h"].value * eps.value),
                               "T_delta": system.dt * cc.delta, "b": cc.b},
           "reading": ("sampled: every drift input of the queries is widened by eta and barrier_unsafe is posed on "
                       "the unsafe set grown by step_reach, all sound bounds, so an all-unsat set covers the "
                       "continuous plant (wheels held over each period) at the sample instants and keeps it out of "
                       "the unsafe set between them. euler: the forward-Euler model only. theorem3: the paper's "
                       "margins, whose L_Vdot, L_hdot and eps_hat are estimates (their premise fails for these "
                       "nonsmooth V and h), so even an all-unsat set would rest on estimates.")}
    return cc, sec


def certify_team(system: RobotTeamSystem, trained: RobotCertificate, cfg: RobotCegisConfig,
                 cache: dict, deadline: Optional[float] = None, executor=None) -> dict:
    """Verify the queries of a (larger) team ``system`` for the trained nets of ``trained``
    (same K, obstacles and constants): the barrier and leader queries, and every follower
    query whose function and boxes match one already verified, are taken from ``cache``
    by fingerprint; the rest are verified (on ``executor`` if given).  Returns {n_queries, n_unsat, n_reused,
    initial_positions_safe, all_unsat, seconds, queries}."""
    t0 = time.monotonic()
    cert = RobotCertificate(system, trained.cfg, encoder=cfg.encoder, hidden=tuple(cfg.hidden), seed=cfg.seed,
                            blind=cfg.blind, h_net_scale=cfg.h_net_scale)
    cert.load_state_dict(trained.state_dict())
    qs = robot_queries(cert, cfg)
    res = verify_queries(qs, cfg.query_timeout_s, cfg.probe_samples, deadline, cache=cache,
                         barrier_timeout=cfg.barrier_timeout_s, pair_timeout=cfg.pair_timeout_s, executor=executor,
                         **budget_kwargs(cfg))
    n_unsat = sum(r.verdict == "unsat" for r in res)
    safe0 = initial_positions_safe(system, cert)
    cpl = coupling_report(system, cert.cfg)
    if any(q.kind == "pair_barrier" for q in qs):   # Upsilon_pair over this team's potential pairs
        from .pair_barrier import pair_coupling_report
        cpl = dict(cpl, pair=pair_coupling_report(cert))
        cpl["ok"] = bool(cpl["ok"] and cpl["pair"]["ok"])
    return {"n_robots": system.q, "n_queries": len(res), "n_unsat": n_unsat,
            "n_reused": sum("reused" in r.message for r in res), "initial_positions_safe": bool(safe0),
            "coupling_ok": cpl["ok"], "coupling": cpl,
            "all_unsat": n_unsat == len(res) and safe0 and cpl["ok"], "seconds": time.monotonic() - t0,
            "queries": [dataclasses.asdict(r) for r in res]}


def run_ablation(out_dir, quick: bool = False, n_seeds: int = 5, encoders: Sequence[str] = ("mlp", "deepsets", "gnn"),
                 noncoop: bool = True, steps: Optional[int] = None, rounds: Optional[int] = None,
                 query_timeout: Optional[float] = None, budget_per_variant: Optional[float] = None,
                 sim_steps: Optional[int] = None, train_seed: int = 0, sixteen: bool = True,
                 show_progress: bool = True, barrier_timeout: Optional[float] = None,
                 margins: str = "sampled", train_seeds: int = 1, pair_barrier: bool = True,
                 pair_timeout: Optional[float] = None, pair_agnostic: bool = True,
                 pair_crowd: Optional[float] = None, budgets: Optional[RobotBudgets] = None,
                 max_boxes: Optional[int] = None, barrier_max_boxes: Optional[int] = None,
                 pair_max_boxes: Optional[int] = None, executor_settings=None) -> dict:
    """Train, verify, simulate (forward-Euler and continuous plant), plot; write
    report.json under out_dir and return it.  margins: see :func:`model_error_section`.
    pair_barrier: also train and verify the inter-robot DL-VCBF queries (default; never for the
    non-cooperative variant) (:mod:`corwa_crown.scenarios.robots.pair_barrier`; pair_timeout: their
    timeout, default the query timeout; pair_agnostic: their form over (r, t) through the learned
    neighbour push (default), else through the whole policy; pair_crowd: RobotCertConfig.pair_crowd).
    train_seeds: each learned variant is trained with seeds train_seed .. train_seed +
    train_seeds - 1 and every one is verified; the tables pool the runs of all of them
    (mean +- std over training seeds x initial states); plots, the verdict table and the
    16-robot team use the first.  budgets: box budgets and wall-clock caps (default: the
    ``budgets`` section of configs/robots.yaml, its ``quick`` entry with ``quick``); the
    explicit timeouts and max_boxes arguments override single fields of it.
    executor_settings (verify.executor_options.ExecutorSettings): where the query
    verification runs (default: this process); one executor serves every variant."""
    if int(train_seeds) < 1:
        raise ValueError(f"train_seeds must be >= 1, got {train_seeds}")
    kw = dict(locals())   # the arguments above, passed on by name
    kw.pop("executor_settings")
    executor = executor_settings.make() if executor_settings is not None else None
    try:
        return _run_ablation(executor=executor, **kw)
    finally:
        if executor is not None:
            executor.close()


def _run_ablation(out_dir, quick, n_seeds, encoders, noncoop, steps, rounds, query_timeout, budget_per_variant,
                  sim_steps, train_seed, sixteen, show_progress, barrier_timeout, margins, train_seeds, pair_barrier,
                  pair_timeout, pair_agnostic, pair_crowd, budgets, max_boxes, barrier_max_boxes, pair_max_boxes,
                  executor) -> dict:
    from ...progress import progress_bar
    torch.set_num_threads(1)
    t0 = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    system = RobotTeamSystem()
    cont = SampledRobotTeam(system.cfg)
    base_cc, model_error = model_error_section(system, margins, quick)
    if pair_crowd is not None:
        base_cc = dataclasses.replace(base_cc, pair_crowd=float(pair_crowd))
    steps = steps if steps is not None else (150 if quick else 800)
    rounds = rounds if rounds is not None else (1 if quick else 2)
    if budgets is None:
        conf = load_budgets()
        budgets = conf.quick if quick else conf.default
    given = {"max_boxes": max_boxes, "barrier_max_boxes": barrier_max_boxes, "pair_max_boxes": pair_max_boxes,
             "query_timeout_s": query_timeout, "barrier_timeout_s": barrier_timeout, "pair_timeout_s": pair_timeout,
             "budget_per_variant_s": budget_per_variant}
    budgets = dataclasses.replace(budgets, **{k: v for k, v in given.items() if v is not None})
    qt, bt, budget = budgets.query_timeout_s, budgets.barrier_timeout_s, budgets.budget_per_variant_s
    T_sim = sim_steps if sim_steps is not None else (1200 if quick else 2400)
    x0 = system.initial_states(n_seeds, torch.Generator().manual_seed(0)) if n_seeds > 1 else None
    if n_seeds > 1:  # seed s draws initial state s (seed 0: the nominal start)
        xs = [system.initial_states(1, torch.Generator().manual_seed(s))[0] for s in range(n_seeds)]
        x0 = torch.stack(xs)
    rows: Dict[str, Dict[str, float]] = {}
    rows_cont: Dict[str, Dict[str, float]] = {}   # the same controllers on the continuous plant
    cegis: Dict[str, dict] = {}
    rollouts = {}
    certs: Dict[str, RobotCertificate] = {}
    cfgs: Dict[str, RobotCegisConfig] = {}
    pairs: Dict[str, dict] = {}   # the pair barrier's coupling, measured assumptions, zeroed-push ablation
    variants = _variants(encoders, noncoop)
    cache: dict = {}   # verdicts of identical queries (same function, same boxes) are shared between variants
    bar = progress_bar(variants, desc="robots ablation", disable=not show_progress)
    for v in bar:
        bar.set_postfix_str(v["name"])
        cc = base_cc if not v["blind"] else dataclasses.replace(base_cc, mu_c=0.0)
        cfg = RobotCegisConfig(encoder=v["encoder"], blind=v["blind"], seed=train_seed, steps=steps, rounds=rounds,
                               query_timeout_s=qt, barrier_timeout_s=bt, time_budget_s=budget, cert=cc,
                               imitation_runs=2 if quick else 4, pgd_every=0 if quick else 100,
                               pair_barrier=bool(pair_barrier), pair_timeout_s=budgets.pair_timeout_s,
                               pair_agnostic=bool(pair_agnostic), max_boxes=budgets.max_boxes,
                               barrier_max_boxes=budgets.barrier_max_boxes, pair_max_boxes=budgets.pair_max_boxes)
        runs, runs_c = [], []
        for ts in range(int(train_seeds)):
            cfg_s = dataclasses.replace(cfg, seed=train_seed + ts)
            res = run_robots_cegis(system, cfg_s, cache=cache, executor=executor)
            if ts == 0:   # the first training seed's certificate: verdict table, plots, 16 robots
                cfgs[v["name"]], cegis[v["name"]], certs[v["name"]] = cfg_s, res.to_dict(), res.cert
                save_certificate(out / f"certificate_{v['name']}.pt", res.cert, cfg_s)
                cegis[v["name"]]["other_train_seeds"] = []
            else:
                cegis[v["name"]]["other_train_seeds"].append(res.to_dict())
            pols = res.cert.policies()
            runs.append(simulate(system, policies_controller(system, pols), x0=x0, n_steps=T_sim))
            runs_c.append(simulate(cont, policies_controller(cont, team_policies(cont, res.cert.core, res.cert.cfg,
                                                                                 v["blind"])),
                                   x0=x0, n_steps=T_sim))
        r, rc = _pool(runs), _pool(runs_c)
        if cfg.pair_barrier and not v["blind"]:
            pairs[v["name"]] = pair_section(system, certs[v["name"]], cfgs[v["name"]], rc, cache)
        rollouts[v["name"]] = r
        rows[v["name"]] = _summ(robot_metrics(system, r))
        rows_cont[v["name"]] = _summ(robot_metrics(cont, rc))
    r = simulate(system, None, x0=x0, n_steps=T_sim)
    rollouts["apf"] = r
    rows["apf"] = _summ(robot_metrics(system, r))
    rows_cont["apf"] = _summ(robot_metrics(cont, simulate(cont, None, x0=x0, n_steps=T_sim)))
    files: List[str] = []
    model_error["dense_check"] = plot_sampled_deviation(out, system, base_cc, n=2000 if quick else 20000)
    files.append(model_error["dense_check"]["plot"])
    main = "deepsets" if "deepsets" in certs else next(iter(certs))
    ablation_plots(out, system, rollouts, certs[main], files)
    big, cert16 = {}, {}
    if sixteen:
        s16 = RobotTeamSystem(sixteen_robot_config(system.cfg))
        x16 = s16.initial_states(n_seeds, torch.Generator().manual_seed(0))
        for name, cert in certs.items():
            cert16[name] = certify_team(s16, cert, cfgs[name], cache, time.monotonic() + budget, executor=executor)
            c16 = cert16[name]
            c16["summary"] = (f"{c16['n_unsat']}/{c16['n_queries']} unsat ({c16['n_reused']} reused from the 4-robot "
                              f"run), initial positions in S_0: {c16['initial_positions_safe']}, Lambda / Upsilon "
                              f"checks: {'ok' if c16['coupling_ok'] else 'FAILED'}")
            pols = team_policies(s16, cert.core, cert.cfg, cert.blind)
            r16 = simulate(s16, policies_controller(s16, pols), x0=x16, n_steps=T_sim)
            big[name] = _summ(robot_metrics(s16, r16))
            if name == main:
                files.append(str(plot_robots(s16, r16, out / "trajectory_16_robots.png",
                                             title=f"16 robots, {name} controller")))
        r16 = simulate(s16, None, x0=x16, n_steps=T_sim)
        big["apf"] = _summ(robot_metrics(s16, r16))
    report = {
        "quick": bool(quick), "n_seeds": n_seeds, "sim_steps": T_sim, "dt": system.dt,
        "train": {"steps_per_round": steps, "rounds": rounds, "query_timeout_s": qt, "barrier_timeout_s": bt,
                  "budget_per_variant_s": budget, "train_seed": train_seed, "train_seeds": int(train_seeds)},
        "cert_config": dataclasses.asdict(base_cc),
        "model_error": model_error,
        "coupling": {name: coupling_report(system, c.cfg) for name, c in certs.items()},
        "table": rows, "table_continuous_plant": rows_cont, "table_16_robots": big, "verification": cegis,
        "verification_16_robots": cert16,
        "pair_barrier": pairs,
        "budgets": budgets_report(budgets, bool(pair_barrier), cegis, cert16),
        "what_is_proven": what_is_proven(margins),
        "files": files, "seconds": time.monotonic() - t0,
        "executor": executor.describe() if executor is not None else {"backend": "in-process", "workers": 1},
    }
    report["markdown"] = markdown_table(rows)
    report["markdown_continuous"] = markdown_table(rows_cont)
    report["markdown_16_robots"] = markdown_table(big) if big else ""
    report["markdown_verdicts"] = verdict_table(cegis)
    write_report(out, report)
    return report


def run_robots_demo(out_dir, quick: bool, margins: str = "sampled", executor_settings=None) -> dict:
    """``corwa demo robots``: the ablation (quick: small budget, CI-sized)."""
    return run_ablation(out_dir, quick=quick, margins=margins, executor_settings=executor_settings)
