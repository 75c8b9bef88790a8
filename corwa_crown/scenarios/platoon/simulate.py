"""``corwa simulate`` on the platoon: closed-loop simulations, the paper's Table 1 and plots.

Controllers compared on the same initial states and leader speeds:
``nominal`` (the clipped linear law) always; ``certified`` (the policies in a
certificate directory, --cert-dir) and ``untrained`` (freshly built nets, whose
policy starts as the clipped nominal law; --fresh-nets) and ``imitation`` (small
MLP policies fitted to the nominal law, the paper's "Original" analogue;
--imitation) when asked.

A certificate directory must hold ``nets.pt`` or ``checkpoints/last.pt`` (the
CEGIS checkpoint): a torch state_dict of the CertificateNets built by
``build_platoon_nets``, or a dict holding it under "nets" or "state_dict"; an
optional ``config.yaml`` / ``platoon.yaml`` / ``setup.yaml`` (configs/platoon.yaml
format) in it takes precedence over --config.

Writes to --out: table.md, table.json (rows + Monte Carlo checks + settings),
rollout_<controller>.png and, for nets, contours_<controller>_agent<k>.png.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

# looked for in this order; checkpoints/last.pt is what corwa_crown.train.cegis writes
CERT_WEIGHTS = ("nets.pt", "checkpoints/last.pt")
CERT_CONFIG = ("config.yaml", "platoon.yaml", "setup.yaml")


class SimulateError(RuntimeError):
    """Bad input to ``corwa simulate`` (message names the file / option)."""


def _setup(args):
    from .setup import PlatoonSetup, load_platoon_setup
    cfg_path = None
    if args.cert_dir is not None:
        d = Path(args.cert_dir)
        if not d.is_dir():
            raise SimulateError(f"--cert-dir {d}: not a directory")
        cfg_path = next((d / n for n in CERT_CONFIG if (d / n).is_file()), None)
    if cfg_path is None and args.config is not None:
        cfg_path = Path(args.config)
        if not cfg_path.is_file():
            raise SimulateError(f"--config {cfg_path}: no such file")
    if cfg_path is None and Path("configs/platoon.yaml").is_file():
        cfg_path = Path("configs/platoon.yaml")
    return (load_platoon_setup(cfg_path) if cfg_path else PlatoonSetup()), cfg_path


def load_cert_nets(cert_dir, system, nets_cfg):
    """CertificateNets with the weights from ``cert_dir``/nets.pt (SimulateError if unusable)."""
    import torch
    from .nets import build_platoon_nets
    d = Path(cert_dir)
    wpath = next((d / n for n in CERT_WEIGHTS if (d / n).is_file()), None)
    if wpath is None:
        found = sorted(p.name for p in d.iterdir())[:20]
        raise SimulateError(f"--cert-dir {d}: no weights file (expected one of {list(CERT_WEIGHTS)}); "
                            f"found {found}")
    try:
        sd = torch.load(wpath, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt / not a torch file: say which file
        raise SimulateError(f"{wpath}: cannot be read as torch weights ({type(e).__name__}: {e})") from e
    for key in ("nets", "state_dict"):  # a checkpoint wrapping the nets' state_dict
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
            break
    if not isinstance(sd, dict):
        raise SimulateError(f"{wpath}: expected a state_dict (dict of tensors), got {type(sd).__name__}")
    nets = build_platoon_nets(system, nets_cfg)
    try:
        nets.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise SimulateError(f"{wpath}: weights do not match the nets built from the config: {e}") from e
    return nets.eval()


def run_cli(args) -> int:
    """``corwa simulate`` on the platoon (the Table-1 comparison)."""
    try:
        report = run_simulate(args)
    except SimulateError as e:
        print(f"corwa simulate: error: {e}", file=sys.stderr)
        return 2
    print(report["markdown"])
    print(f"\nwrote {', '.join(report['files'])}")
    return 0


def run_simulate(args) -> dict:
    import torch
    from .nets import build_platoon_nets
    from .sim import (DEFAULT_TTC_CAP_S, monte_carlo_check, nets_controller,
                                         nominal_controller, plot_contours, plot_rollout, policies_controller,
                                         rollout, rollout_values, sample_initial_states, simulate_table)
    from .sim.table import leader_profiles
    from ...systems import make

    for name in ("steps", "runs", "plot_steps"):
        if getattr(args, name) < 1:
            raise SimulateError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.mc_runs < 0:
        raise SimulateError(f"--mc-runs must be >= 0, got {args.mc_runs}")
    setup, cfg_path = _setup(args)
    system = make(setup.system_name, config=setup.system)
    ctrls, nets_by = {"nominal": nominal_controller(system)}, {}
    if args.cert_dir is not None:
        nets_by["certified"] = load_cert_nets(args.cert_dir, system, setup.nets)
    if args.fresh_nets:
        torch.manual_seed(0)
        nets_by["untrained"] = build_platoon_nets(system, setup.nets).eval()
    for k, n in nets_by.items():
        ctrls[k] = nets_controller(system, n)
    if args.imitation:
        from ...nets import fit_nominal_policy
        torch.manual_seed(0)
        pols = [fit_nominal_policy(system, i, seed=i)[0].eval() for i in range(system.q)]
        ctrls["imitation"] = policies_controller(system, pols)
    try:
        profiles = {k: v for k, v in leader_profiles(system).items() if k in args.profiles}
    except (ValueError, FileNotFoundError) as e:
        raise SimulateError(f"leader profiles: {e}") from e
    cap = DEFAULT_TTC_CAP_S if args.ttc_cap is None else float(args.ttc_cap)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, md = simulate_table(system, ctrls, profiles, args.seeds, n_steps=args.steps, n_runs=args.runs,
                              ttc_cap_s=cap)
    mc = {k: monte_carlo_check(system, c, n_runs=args.mc_runs, n_steps=args.steps, seed=args.seeds[0])
          for k, c in ctrls.items()} if args.mc_runs else {}
    files = []
    if not args.no_plots:
        prof_name = "random" if "random" in profiles else next(iter(profiles))
        x0 = sample_initial_states(system, 1, args.seeds[0])
        for k, c in ctrls.items():
            r = rollout(system, c, profiles[prof_name], x0, args.plot_steps, args.seeds[0])
            V = h = None
            if k in nets_by:
                V, h = rollout_values(system, nets_by[k], r)
            files.append(str(plot_rollout(r, system, out / f"rollout_{k}.png", V, h,
                                          title=f"{k} controller, {prof_name} leader, seed {args.seeds[0]}")))
        for k, n in nets_by.items():
            for i in range(system.q):
                files.append(str(plot_contours(n, system, i, out / f"contours_{k}_agent{i + 1}.png")))
    if mc:
        md += "\n\nMonte Carlo check (configured leader, initial states uniform in the initial box):\n\n"
        md += "| controller | runs | unsafe runs | goal reached | stayed in operating box | min spacing [m] |\n"
        md += "|---|---|---|---|---|---|\n"
        for k, m in mc.items():
            md += (f"| {k} | {m['runs']} | {m['unsafe_runs']} | {m['goal_reached_runs']} | "
                   f"{m['stayed_in_operating_box_runs']} | {m['min_spacing_m']:.2f} |\n")
    (out / "table.md").write_text(md + "\n", encoding="utf-8")
    settings = {"config": str(cfg_path) if cfg_path else None, "cert_dir": args.cert_dir, "steps": args.steps,
                "runs": args.runs, "seeds": list(args.seeds), "profiles": list(profiles), "ttc_cap_s": cap,
                "mc_runs": args.mc_runs, "wall_s": round(time.perf_counter() - t0, 2)}
    (out / "table.json").write_text(json.dumps({"settings": settings, "rows": rows, "monte_carlo": mc}, indent=2),
                                    encoding="utf-8")
    files = [str(out / "table.md"), str(out / "table.json")] + files
    return {"markdown": md, "rows": rows, "monte_carlo": mc, "files": files, "settings": settings}

