"""Benchmark of certificate reuse (paper Table 2 analogue): RedVer vs full retraining.

    python tools/bench_reuse.py --band [ARGS]   the study with a VERIFIED source: the
                                                band-chain certificate (tools/bench_band_reuse.py)

What follows is the generic reuse machinery on the learned per-vehicle certificates
(corwa certify directories), which a long chain cannot reuse (docs/theory.md 6.1):

    python tools/bench_reuse.py [--cert-dir DIR] [--sizes 3,6,30,300,10000,100000]
                                [--full-cap SECONDS --full-sizes 3,6,30] [--sim] [--out DIR]

RedVer (reuse) time for each N: ``reuse_certificate`` wall time (map + assembly +
checks) after the source exists; the one-off source cost is added from the
source's report.json when --cert-dir is given.  Without --cert-dir the source is
SYNTHETIC: 3 followers from ``build_platoon_nets`` (followers 2-3 with tied nets,
uniform couplings) with FAKE all-unsat verdicts, i.e. only the reuse step is
timed and nothing is verified.

Full retraining (``corwa_crown.certify.certify`` on the N-follower platoon from
scratch) runs in a subprocess per N under a hard wall-clock cap (--full-cap,
seconds; config --full-config, default configs/train_platoon.yaml; the CEGIS
time budget becomes cap - final_budget - 30 s); a run still going at the cap is
killed and reported as ``timeout``.  --full-cap 0 (default) skips it.  --workers N
--backend process|ray [--address A]: its verifier calls fan out (corwa certify's flags;
the verdicts and box counts do not change, the wall time does).

--sim: 300-vehicle closed-loop simulation with the transferred controllers
(corwa_crown.scenarios.platoon.sim.rollout), reporting collisions (s < s_min) and spacing-error
statistics, plus a PNG of |s - s*| over vehicle index and time.

Prints a JSON document and a markdown table; --out writes bench.json, table.md
(and sim_spacing.png).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from corwa_crown.verify.executor_options import SettingsError, add_executor_arguments, settings_from_args  # noqa: E402


def synthetic_source(headway: float = 1.0):
    """3 followers, freshly built nets (policies = the clipped nominal law with
    the given time headway [s]), followers 2-3 tied, couplings as initialised
    (all rows equal), explicit uniform levels b = c_hat = 1; FAKE all-unsat verdicts."""
    from corwa_crown.scenarios.platoon.nets import build_platoon_nets
    from corwa_crown.reuse import fake_verdicts, source_from_nets, tie_agents
    from corwa_crown.scenarios.platoon.system import NominalGains, PlatoonConfig, PlatoonSystem

    torch.manual_seed(0)
    system = PlatoonSystem(PlatoonConfig(n_followers=3, nominal=NominalGains(headway=float(headway))))
    nets = build_platoon_nets(system)
    tie_agents(nets, 1, [2])
    return source_from_nets(system, nets, fake_verdicts(system), b=np.ones(3), c_hat=np.ones(3),
                            origin="synthetic (FAKE verdicts, nothing verified)")


def falsify_source(src, n: int = 20000) -> dict:
    """Sample every local query of the source (built with its frozen levels):
    how many are violated somewhere on the samples (a lower bound on how many
    are false).  Only meaningful for sources with nets."""
    from corwa_crown.certificate import CertificateConfig, build_conditions

    if src.nets is None:
        return {"ran": False}
    g = torch.Generator().manual_seed(0)
    bad = {}
    for c in build_conditions(src.system, src.nets, CertificateConfig(), b=src.b, c=src.c_hat):
        with torch.no_grad():
            y = c(c.sample(n, g))
        frac = float((~c.holds(y)).double().mean())
        if frac > 0:
            bad[c.name] = frac
    return {"ran": True, "samples_per_query": n, "violated_queries": bad,
            "n_violated": len(bad)}


def bench_reuse(src, sizes, repeat: int, trace_memory: bool) -> list:
    from corwa_crown.reuse import reuse_certificate

    rows = []
    for n in sizes:
        best, rep = None, None
        for _ in range(repeat):
            t = time.perf_counter()
            rep = reuse_certificate(src, n_agents=n)
            w = time.perf_counter() - t
            best = w if best is None else min(best, w)
        row = {"N": n, "verdict": rep.verdict, "reuse_s": best, "steps_s": rep.seconds,
               "mapping": rep.mapping["counts"], "peak_rss_mib_process": rep.memory["peak_rss_mib_process"],
               "reasons": rep.reasons[:3]}
        if trace_memory:
            row["traced_peak_mib"] = reuse_certificate(src, n_agents=n, trace_memory=True).memory["traced_peak_mib"]
        if src.source_seconds is not None:
            row["reuse_plus_source_s"] = best + float(src.source_seconds)
        rows.append(row)
        print(f"reuse N={n}: {rep.verdict} in {best:.4f} s", file=sys.stderr)
    return rows


def _full_child(n: int, cap: float, out: str, config: str, executor: str = "") -> None:
    """Subprocess body: certify the n-follower platoon from scratch (CEGIS) with
    the YAML ``config`` ("" = CertifyConfig defaults), n_followers = n, the CEGIS
    time budget capped at ``cap``; ``executor`` "BACKEND,WORKERS[,ADDRESS]" overrides the
    config's train.backend / workers / address ("" keeps them)."""
    from corwa_crown.certify import CertifyConfig, certify, load_certify_config
    from corwa_crown.systems import make

    torch.set_num_threads(1)
    cfg = load_certify_config(config) if config else CertifyConfig(system_name="platoon")
    cfg.system = dataclasses.replace(cfg.system, n_followers=n)
    if executor:
        backend, workers, *address = executor.split(",", 2)
        cfg.train = dataclasses.replace(cfg.train, backend=backend, workers=int(workers),
                                        address=address[0] if address else None)
    # CEGIS may use the cap minus the final verification pass and writing (the
    # subprocess is killed at the cap regardless)
    cfg.train.time_budget = max(30.0, float(cap) - float(cfg.train.final_budget) - 30.0)
    cfg.train.progress = False
    cfg.export.onnx = False
    t = time.perf_counter()
    cert = certify(make("platoon", config=cfg.system), cfg, out=out)
    q = cert.report["queries"]
    print(json.dumps({"ok": cert.ok, "all_unsat": cert.all_unsat, "seconds": time.perf_counter() - t,
                      "unsat": sum(r["verdict"] == "unsat" for r in q), "queries": len(q),
                      "executor": cert.report.get("executor")}))


def bench_full(sizes, caps, workdir: Path, config: str, executor: str = "") -> list:
    """Full retraining per N in a subprocess; ``executor``: see :func:`_full_child`."""
    rows = []
    for n, cap in zip(sizes, caps):
        out = workdir / f"full_{n}"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_full-child", str(n), str(cap), str(out), config,
               executor]
        t = time.perf_counter()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, timeout=cap, cwd=str(ROOT),
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
            wall = time.perf_counter() - t
            last = (p.stdout.strip().splitlines() or [""])[-1]
            if p.returncode != 0:
                rows.append({"N": n, "status": "error", "seconds": wall, "cap_s": cap,
                         "message": p.stderr.strip()[-500:]})
            else:
                info = json.loads(last)
                status = "certified" if info["ok"] else f"not certified ({info['unsat']}/{info['queries']} unsat)"
                rows.append({"N": n, "status": status, "seconds": wall, "cap_s": cap, **info})
        except subprocess.TimeoutExpired:
            rows.append({"N": n, "status": "timeout", "seconds": cap, "cap_s": cap})
        print(f"full N={n}: {rows[-1]['status']} ({rows[-1]['seconds']:.1f} s)", file=sys.stderr)
    return rows


def simulate(src, n: int, steps: int, runs: int, png) -> dict:
    from corwa_crown.reuse import reuse_certificate
    from corwa_crown.scenarios.platoon.targets import transferred_controller
    from corwa_crown.scenarios.platoon.sim import rollout, sample_initial_states
    from corwa_crown.scenarios.platoon.leader import make_leader

    rep = reuse_certificate(src, n_agents=n)
    if not rep.certified:
        return {"ran": False, "why": "reuse refused: " + "; ".join(rep.reasons[:2])}
    if src.nets is None:
        return {"ran": False, "why": "source carries no nets"}
    system = rep.target
    ctrl = transferred_controller(src, system, rep.phi)
    leader = make_leader(dataclasses.replace(system.cfg.leader, kind="random"), system.dt)
    x0 = sample_initial_states(system, runs, seed=0)
    t = time.perf_counter()
    res = rollout(system, ctrl, leader, x0, n_steps=steps, seed=0)
    wall = time.perf_counter() - t
    s, c = res.states[..., 0], system.cfg
    err = s - c.s_star
    op = system.operating_box(0)
    inside = (res.states[..., 0] >= op.lo[0]) & (res.states[..., 0] <= op.hi[0]) & \
             (res.states[..., 1] >= op.lo[1]) & (res.states[..., 1] <= op.hi[1])
    per_vehicle_rms = np.sqrt((err ** 2).mean(axis=(0, 1)))
    out = {"ran": True, "N": n, "runs": runs, "steps": steps, "dt": system.dt, "leader": "random", "seconds": wall,
           "collisions_runs": int(np.any(s < c.s_min, axis=(1, 2)).sum()),
           "min_spacing_m": float(s.min()), "max_abs_spacing_error_m": float(np.abs(err).max()),
           "rms_spacing_error_m": float(np.sqrt((err ** 2).mean())),
           "rms_spacing_error_first_last_vehicle_m": [float(per_vehicle_rms[0]), float(per_vehicle_rms[-1])],
           "fraction_states_in_operating_box": float(inside.mean()),
           "policy_note": src.origin}
    if png is not None:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.5))
        im = a0.imshow(np.abs(err[0]).T, aspect="auto", origin="lower", cmap="viridis",
                       extent=[0, steps * system.dt, 1, n])
        a0.set_xlabel("time [s]")
        a0.set_ylabel("vehicle index")
        a0.set_title(f"|s - s*| [m], run 0 of {runs}")
        fig.colorbar(im, ax=a0)
        a1.plot(np.arange(1, n + 1), per_vehicle_rms)
        a1.set_xlabel("vehicle index")
        a1.set_ylabel("RMS spacing error [m]")
        a1.set_title("RMS over runs and time")
        fig.tight_layout()
        fig.savefig(png, dpi=110)
        plt.close(fig)
        out["png"] = str(png)
    return out


def table(reuse_rows, full_rows, origin: str = "") -> str:
    full = {r["N"]: r for r in full_rows}
    lines = ["| N | RedVer reuse [s] | RedVer verdict | reuse + source [s] | Full retraining |",
             "|---|---|---|---|---|"]
    for r in reuse_rows:
        f = full.get(r["N"])
        ftxt = "not run" if f is None else (f"timeout (cap {f['cap_s']:g} s)" if f["status"] == "timeout"
                                            else f"{f['status']} in {f['seconds']:.1f} s")
        both = f"{r['reuse_plus_source_s']:.1f}" if "reuse_plus_source_s" in r else "n/a"
        # a synthetic source's "certified" only means the map and the matrix checks passed
        verdict = r["verdict"] + (" (FAKE source: map + checks only)" if "FAKE" in origin else "")
        lines.append(f"| {r['N']} | {r['reuse_s']:.4f} | {verdict} | {both} | {ftxt} |")
    if origin:
        lines.append(f"\nRedVer source: {origin}")
    return "\n".join(lines)


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--band":
        # the study with a verified source (the band-chain certificate): tools/bench_band_reuse.py
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_band_reuse import main as band_main
        return band_main(argv[1:])
    if argv and argv[0] == "--_full-child":
        _full_child(int(argv[1]), float(argv[2]), argv[3], argv[4], argv[5] if len(argv) > 5 else "")
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cert-dir", default=None, help="verified source certificate directory (else synthetic)")
    p.add_argument("--sizes", default="3,6,30,300,10000,100000")
    p.add_argument("--repeat", type=int, default=1, help="reuse repetitions per N (best time kept)")
    p.add_argument("--trace-memory", action="store_true", help="extra traced run per N for the tracemalloc peak")
    p.add_argument("--full-cap", default="0",
                   help="wall cap per full retraining run [s], one value or one per --full-sizes entry; 0 skips")
    p.add_argument("--full-sizes", default="3,6,30")
    p.add_argument("--full-config", default=str(ROOT / "configs" / "train_platoon.yaml"),
                   help="certify config YAML for full retraining ('' = CertifyConfig defaults)")
    p.add_argument("--sim", action="store_true", help="simulate the 300-vehicle platoon with transferred controllers")
    p.add_argument("--sim-steps", type=int, default=600)
    p.add_argument("--sim-runs", type=int, default=8)
    p.add_argument("--headway", type=float, default=1.0,
                   help="synthetic source: nominal time headway [s] (0 = constant spacing, string unstable)")
    p.add_argument("--out", default=None)
    add_executor_arguments(p, "the verifier calls of every full retraining run (override its train section)")
    a = p.parse_args(argv)
    try:
        ex = settings_from_args(a) if (a.workers or a.backend or a.address) else None
    except SettingsError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    from corwa_crown.certify import load_source

    src = load_source(a.cert_dir) if a.cert_dir else synthetic_source(a.headway)
    sizes = [int(s) for s in a.sizes.split(",") if s]
    out = Path(a.out) if a.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    doc = {"source": {"origin": src.origin, "q": src.q, "source_seconds": src.source_seconds},
           "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads()},
           "reuse": bench_reuse(src, sizes, a.repeat, a.trace_memory)}
    if not a.cert_dir:
        doc["source"]["sampling_check"] = falsify_source(src)
    full_rows = []
    fsizes = [int(s) for s in a.full_sizes.split(",") if s]
    caps = [float(c) for c in a.full_cap.split(",") if c]
    caps = caps * len(fsizes) if len(caps) == 1 else caps
    if len(caps) != len(fsizes):
        p.error(f"--full-cap needs 1 or {len(fsizes)} values, got {len(caps)}")
    if any(c > 0 for c in caps):
        work = out if out else Path("bench_reuse_full")
        keep = [(n, c) for n, c in zip(fsizes, caps) if c > 0]
        spec = f"{ex.backend},{ex.workers}" + (f",{ex.address}" if ex.address else "") if ex else ""
        full_rows = bench_full([n for n, _ in keep], [c for _, c in keep], work, a.full_config, spec)
        doc["full_retraining"] = {"rows": full_rows, "config": a.full_config or "CertifyConfig defaults",
                                  "executor": ex.describe() if ex else "the config's train section"}
    else:
        doc["full_retraining"] = {"rows": [], "note": "not run (--full-cap 0)"}
    if a.sim:
        doc["simulation"] = simulate(src, 300, a.sim_steps, a.sim_runs, (out / "sim_spacing.png") if out else None)
    md = table(doc["reuse"], full_rows, src.origin)
    doc["table_md"] = md
    print(json.dumps(doc, indent=2, default=float))
    print(md)
    if out:
        (out / "bench.json").write_text(json.dumps(doc, indent=2, default=float))
        (out / "table.md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
