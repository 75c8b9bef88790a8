"""``corwa demo``: certify the 3-follower platoon end to end and simulate it.

run_demo(out) = load the demo config (configs/train_platoon_learned.yaml, the
certified-learning run: trained policy residuals, V and h networks on the modal
prior, for a leader band the prior alone does not prove; with quick=True
configs/train_platoon_ci.yaml; configs/train_platoon.yaml is the designed
certificate of the narrower band), train + verify the cooperative
certificate (corwa_crown.certify), write the certificate directory to ``out``,
then roll out nominal vs certified controllers (corwa_crown.scenarios.platoon.sim) and add the
table to report.json / summary.md.  Returns a JSON-able dict; "ok" is true iff
every query is unsat and the side conditions pass (quick mode: iff the
pipeline ran end to end and wrote every file).
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

CONFIG_DIR = Path(__file__).resolve().parents[3] / "configs"
DEFAULT_CONFIG = "train_platoon_learned.yaml"
QUICK_CONFIG = "train_platoon_ci.yaml"


def find_config(config_path: Optional[Path], quick: bool) -> Path:
    """The given file, else the bundled demo config (repository configs/)."""
    if config_path is not None:
        p = Path(config_path)
        if not p.is_file():
            raise FileNotFoundError(f"demo config {p}: no such file")
        return p
    for base in (CONFIG_DIR, Path.cwd() / "configs"):
        p = base / (QUICK_CONFIG if quick else DEFAULT_CONFIG)
        if p.is_file():
            return p
    raise FileNotFoundError(f"demo config {QUICK_CONFIG if quick else DEFAULT_CONFIG} not found in "
                            f"{CONFIG_DIR} or ./configs; pass config_path")


def _label(kind: str, certified: bool) -> str:
    return f"{kind} ({'certified' if certified else 'NOT certified'})"


def _simulate(system, nets, out: Path, quick: bool, certified: bool, noncoop=None) -> dict:
    """Nominal vs learned rollouts (table + Monte Carlo check + one plot);
    noncoop: optional (nets, certified) of the non-cooperative baseline."""
    from .sim import monte_carlo_check, nets_controller, nominal_controller, plot_rollout, rollout
    from .sim import leader_profiles, rollout_values, sample_initial_states, simulate_table
    from .sim.plots import plot_contours
    from .sim.table import paper_table

    t0 = time.monotonic()
    # the paper's Table 1 runs 2000 steps; the safety/reach check runs 1000 rollouts
    steps, runs, mc_runs = (300, 10, 100) if quick else (2000, 50, 1000)
    coop = _label("cooperative", certified)
    ctrls = {"nominal": nominal_controller(system)}
    if noncoop is not None:
        ctrls[_label("non-cooperative", noncoop[1])] = nets_controller(system, noncoop[0])
    ctrls[coop] = nets_controller(system, nets)
    profiles = leader_profiles(system)
    rows, table = simulate_table(system, ctrls, profiles, seeds=[0], n_steps=steps, n_runs=runs, pooled=True)
    # under the configured leader and under the random one (any speed in the band, |a| bounded:
    # the certificate's leader assumption), which is what separates the controllers
    mc = {f"{name} / {lname} leader": monte_carlo_check(system, c, n_runs=mc_runs, n_steps=steps,
                                                       leader=None if lname == "configured" else profiles[lname])
          for name, c in ctrls.items() if name != "nominal" for lname in ("configured", "random")}
    files = []
    try:
        x0 = sample_initial_states(system, 1, seed=0)
        res = rollout(system, ctrls[coop], profiles["random"], x0, min(steps, 600), 0)
        V, h = rollout_values(system, nets, res)  # V_p(t), h_p(t) panels
        files.append(str(plot_rollout(res, system, out / "plots" / "rollout_cooperative.png", V, h,
                                      title="cooperative controller, random leader, seed 0")))
        for i in range(system.q):
            files.append(str(plot_contours(nets, system, i, out / "plots" / f"contours_agent{i + 1}.png")))
    except Exception as e:  # plotting is a convenience; the table is the result
        files.append(f"plot failed: {type(e).__name__}: {e}")
    return {"rows": rows, "table_md": table, "paper_table_md": paper_table(rows), "monte_carlo": mc, "files": files,
            "seconds": time.monotonic() - t0}


def run_demo(out: Path, config_path: Optional[Path] = None, quick: bool = False,
             simulate: bool = True, noncooperative: bool = False, executor_flags=None) -> dict:
    """Train, verify and write the platoon certificate under ``out``; see module doc.
    noncooperative=True also trains the diagonal-coupling baseline (same config,
    train.cooperative = false) into ``out/noncooperative`` and adds it to the table.
    executor_flags: an argparse namespace whose workers / backend / address override the
    config's train section (verify.executor_options); one executor serves both runs.
    Raises executor_options.SettingsError / executor.ExecutorError for unusable settings
    before anything is written."""
    from ...certify import apply_executor_flags, load_certify_config

    t0 = time.monotonic()
    cfg_file = find_config(config_path, quick)
    cfg = load_certify_config(cfg_file)
    if executor_flags is not None:
        cfg = apply_executor_flags(cfg, executor_flags)
    executor = cfg.train.executor_settings().make()
    try:
        return _run_demo(Path(out), cfg, cfg_file, quick, simulate, noncooperative, executor, t0)
    finally:
        if executor is not None:
            executor.close()


def _run_demo(out: Path, cfg, cfg_file: Path, quick: bool, simulate: bool, noncooperative: bool,
              executor, t0: float) -> dict:
    import torch

    from ...certify import _jsonable, _write_report, certify
    from ...systems.registry import make

    system = make(cfg.system_name, config=cfg.system)
    logs = []

    def log(msg: str) -> None:
        line = f"[{time.monotonic() - t0:7.1f}s] {msg}"
        logs.append(line)
        import sys
        print(line, file=sys.stderr, flush=True)

    cert = certify(system, cfg, out=out, log=log, executor=executor)
    rep = cert.report
    t_cert = time.monotonic() - t0
    nc = None
    if noncooperative:
        import dataclasses
        nc_cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, cooperative=False))
        nc_cert = certify(system, nc_cfg, out=out / "noncooperative", log=log, executor=executor)
        nc = (nc_cert.nets, nc_cert.ok)
        rep["noncooperative"] = {"ok": nc_cert.ok, "unsat": sum(q["verdict"] == "unsat" for q in nc_cert.report["queries"]),
                                 "queries": len(nc_cert.report["queries"]), "dir": str(out / "noncooperative")}
    sim = None
    if simulate:
        try:
            import importlib
            importlib.import_module("corwa_crown.scenarios.platoon.sim")
            sim = _simulate(system, cert.nets, out, quick, bool(rep["ok"]), nc)
            rep["simulation"] = sim
        except ImportError as e:
            rep["simulation"] = {"skipped": f"corwa_crown.scenarios.platoon.sim not available ({e})"}
    rep.setdefault("times", {})["demo_total_s"] = time.monotonic() - t0
    _write_report(cert, out)
    files_ok = all((out / f).exists() for f in ("config.yaml", "train.yaml", "nets.pt", "report.json",
                                               "summary.md")) and \
        (not cfg.export.onnx or (out / "instances.csv").is_file())
    verdicts = {q["name"]: q["verdict"] for q in rep["queries"]}
    # a certified controller that leaves the safe set or misses the goal in simulation
    # would contradict its certificate: the demo fails loudly then
    mc_ok = sim is None or quick or all(m["unsafe_runs"] == 0 and m["goal_reached_runs"] == m["runs"]
                                        for name, m in sim["monte_carlo"].items() if name.startswith("cooperative"))
    result = {
        "ok": bool(files_ok and (rep["ok"] or quick) and mc_ok),
        "simulation_ok": bool(mc_ok),
        "certified": bool(rep["ok"]),
        "all_unsat": bool(rep["all_unsat"]),
        "side_conditions_ok": bool(rep["checks"]["ok"]),
        "quick": bool(quick),
        "config": str(cfg_file),
        "out": str(out),
        "rounds": rep["rounds"],
        "unsat": sum(v == "unsat" for v in verdicts.values()),
        "queries": len(verdicts),
        "verdicts": verdicts,
        "times_s": {"certify": round(t_cert, 1), "total": round(time.monotonic() - t0, 1),
                    **{k: round(float(v), 1) for k, v in rep["times"].items()}},
        "executor": rep.get("executor"),
        "noncooperative": rep.get("noncooperative"),
        "simulation": None if sim is None else {"table_md": sim["table_md"], "paper_table_md": sim["paper_table_md"],
                                                "monte_carlo": sim["monte_carlo"]},
    }
    return _jsonable(result)
