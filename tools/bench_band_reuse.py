"""Reuse at scale with a VERIFIED source: the band-chain certificate (paper Table 2 analogue).

    python tools/bench_band_reuse.py [--config configs/platoon_band.yaml] [--source-dir DIR]
        [--sizes 3,6,30,300,10000,100000] [--full-sizes 3,6,30 --full-cap 600]
        [--sim-n 300 --sim-leaders constant,random,trace] [--out DIR]
        [--workers N [--backend process|ray] [--address A]]

1. Source: the q-follower band certificate (docs/theory.md 6.2) is verified once
   (``certify_band``; or loaded from --source-dir): its seconds are the one-off cost.
2. RedVer: ``reuse_band`` on the N-follower chain for every --sizes entry (map, sparse
   assembly, checks; best of --repeat), with the tracemalloc peak of one extra run.
3. Full verification: every query of every one of the N followers verified from scratch
   (no reuse, no shared verdicts), for --full-sizes under a wall cap of --full-cap
   seconds per N (``timeout`` with the number of queries done if the cap is hit).  The
   certificate is designed, not trained, so "full" is verification only.  With --workers
   (--backend, --address) the verifier calls of 1. and 3. fan out over a process pool or Ray.
4. Simulation: --sim-n followers with the certified law under each leader profile:
   collisions, spacing and headway errors, TTC statistics, and whether the certified
   bounds b_bar held; PNG heat maps per leader.

Prints one JSON document (and a markdown table on stderr); --out writes bench.json,
table.md and the PNGs.  Exit code 1 if the source is not fully proven or any N in
--sizes up to --must-certify is refused.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from corwa_crown.verify.executor import ExecutorError  # noqa: E402
from corwa_crown.verify.executor_options import SettingsError, add_executor_arguments, settings_from_args  # noqa: E402


def full_verification(k, n: int, cap: float, executor=None) -> dict:
    """Every query of the n-follower chain from scratch, within ``cap`` seconds (each
    query at most 120 s); on ``executor`` (corwa_crown.verify.executor) its verifier
    calls fan out, started in order while the cap lasts (no verdict is shared)."""
    from corwa_crown.scenarios.band.queries import build_band_queries
    from corwa_crown.scenarios.band.certify import band_verify_config

    cfg = band_verify_config(1)
    qs = build_band_queries(k, n)
    t0 = time.perf_counter()
    if executor is None:
        done, unsat = _full_serial(qs, cfg, cap, t0)
    else:
        done, unsat = _full_fanned_out(qs, cfg, cap, t0, executor)
    wall = time.perf_counter() - t0
    status = "timeout" if done < len(qs) else ("certified" if unsat == len(qs) else f"{unsat}/{len(qs)} unsat")
    return {"N": n, "status": status, "seconds": wall, "cap_s": cap, "queries": len(qs), "done": done, "unsat": unsat}


def _full_serial(qs, cfg, cap: float, t0: float):
    from corwa_crown.verify.api import verify

    done = unsat = 0
    for q in qs:
        left = cap - (time.perf_counter() - t0)
        if left <= 0:
            break
        r = verify(q.module, q.spec(), timeout=min(120.0, left), config=cfg)
        if r.verdict == "timeout" and time.perf_counter() - t0 >= cap:
            break
        done += 1
        unsat += r.verdict == "unsat"
    return done, unsat


def _full_fanned_out(qs, cfg, cap: float, t0: float, executor):
    """As _full_serial; a query cut short by the cap (its timeout was the rest of the cap,
    under 120 s, and it timed out) or never started is not done."""
    from corwa_crown.certificate.query import _verify_job
    from corwa_crown.verify.executor import JobFailed

    used = {}

    def jobs():
        for j, q in enumerate(qs):
            left = cap - (time.perf_counter() - t0)
            if left <= 0:
                return
            used[j] = min(120.0, left)
            yield (q.module, q.spec(), used[j], cfg)

    done = unsat = 0
    for j, r in executor.imap_unordered(_verify_job, jobs()):
        verdict = "error" if isinstance(r, JobFailed) else r.verdict
        if verdict == "timeout" and used[j] < 120.0:
            continue
        done += 1
        unsat += verdict == "unsat"
    return done, unsat


def table(source_s, reuse_rows, full_rows) -> str:
    full = {r["N"]: r for r in full_rows}
    lines = ["| N | RedVer [s] | verdict | traced peak [MiB] | RedVer + source [s] | full verification |",
             "|---|---|---|---|---|---|"]
    for r in reuse_rows:
        f = full.get(r["N"])
        ftxt = "not run" if f is None else (f"timeout at cap {f['cap_s']:g} s ({f['done']}/{f['queries']} queries)"
                                            if f["status"] == "timeout" else f"{f['status']} in {f['seconds']:.1f} s")
        lines.append(f"| {r['N']} | {r['reuse_s']:.4f} | {r['verdict']} | {r['traced_peak_mib']:.1f} | "
                     f"{r['reuse_s'] + source_s:.1f} | {ftxt} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "platoon_band.yaml"))
    p.add_argument("--source-dir", default=None, help="load this verified source instead of verifying one")
    p.add_argument("--sizes", default="3,6,30,300,10000,100000")
    p.add_argument("--must-certify", type=int, default=100000, help="exit 1 if an N <= this is refused")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--full-sizes", default="", help="e.g. 3,6,30 (empty: skip)")
    p.add_argument("--full-cap", type=float, default=600.0, help="wall cap per full verification [s]")
    p.add_argument("--sim-n", type=int, default=300, help="followers in the simulation (0: skip)")
    p.add_argument("--sim-leaders", default="constant,random,trace")
    p.add_argument("--sim-steps", type=int, default=1200)
    p.add_argument("--sim-runs", type=int, default=4)
    p.add_argument("--out", default=None)
    p.add_argument("--no-progress", action="store_true")
    add_executor_arguments(p, "the verifier calls of the source and of every full verification")
    a = p.parse_args(argv)
    try:
        settings = settings_from_args(a)
    except SettingsError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    try:
        ex = settings.make()   # None: in this process
    except ExecutorError as e:   # Ray missing (the message says how to install it), cluster unreachable
        print(f"bench_band_reuse: error: {e}", file=sys.stderr)
        return 2
    try:
        return _main(a, ex)
    finally:
        if ex is not None:
            ex.close()


def _main(a, ex) -> int:
    from corwa_crown.scenarios.band.certify import certify_band, load_band_source
    from corwa_crown.scenarios.band.reuse import band_chain_target, reuse_band
    from corwa_crown.scenarios.band.sim import plot_band_chain, simulate_band_chain

    out = Path(a.out) if a.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    if a.source_dir:
        src = load_band_source(a.source_dir)
    else:
        src = certify_band(a.config, out=(out / "source") if out else None, progress=not a.no_progress,
                           executor=ex)
    source_s = float(src.source_seconds or 0.0)
    doc = {"source": {"origin": src.origin, "n_followers": src.n_followers, "all_unsat": src.all_unsat,
                      "seconds": source_s, "verdicts": sorted(set(src.verdicts.values()))},
           "machine_note": "2-core CPU, torch threads 1"}
    rows, ok = [], src.all_unsat
    for n in [int(s) for s in a.sizes.split(",") if s]:
        best, rep = None, None
        for _ in range(max(1, a.repeat)):
            t = time.perf_counter()
            rep = reuse_band(src, band_chain_target(src, n))
            w = time.perf_counter() - t
            best = w if best is None else min(best, w)
        traced = reuse_band(src, band_chain_target(src, n), trace_memory=True).memory["traced_peak_mib"]
        lv = rep.checks.get("levels", {})
        rows.append({"N": n, "verdict": rep.verdict, "reuse_s": best, "steps_s": rep.seconds,
                     "traced_peak_mib": traced, "peak_rss_mib_process": rep.memory["peak_rss_mib_process"],
                     "b_bar_max": lv.get("b_bar_max"), "c_bar_max": lv.get("c_bar_max"), "reasons": rep.reasons[:2]})
        if n <= a.must_certify and not rep.certified:
            ok = False
        print(f"RedVer N={n}: {rep.verdict} in {best:.4f} s", file=sys.stderr)
    doc["redver"] = rows
    doc["chain_limit_estimate"] = lv.get("chain_limit_estimate")
    full = [full_verification(src.constants, int(n), a.full_cap, ex) for n in a.full_sizes.split(",") if n]
    doc["executor"] = ex.describe() if ex is not None else {"backend": "in-process", "workers": 1}
    for f in full:
        print(f"full N={f['N']}: {f['status']} ({f['seconds']:.1f} s)", file=sys.stderr)
    doc["full_verification"] = full
    sims = []
    if a.sim_n > 0:
        rep = reuse_band(src, band_chain_target(src, a.sim_n))
        bb = rep.checks.get("levels", {}).get("b_bar_max")
        for kind in [s for s in a.sim_leaders.split(",") if s]:
            r = simulate_band_chain(src.constants, src.platoon, a.sim_n, kind, steps=a.sim_steps, runs=a.sim_runs,
                                    b_bar=bb)
            if out:
                r["png"] = plot_band_chain(src.constants, r, out / f"sim_{a.sim_n}_{kind}.png")
            sims.append({k: v for k, v in r.items() if not k.startswith("_")})
            if r["collision_runs"] or not r.get("certified_bounds_held", False):
                ok = False
    doc["simulation"] = sims
    doc["ok"] = bool(ok)
    md = table(source_s, rows, full)
    print(md, file=sys.stderr)
    if out:
        (out / "bench.json").write_text(json.dumps(doc, indent=2))
        (out / "table.md").write_text(md + "\n")
    print(json.dumps(doc, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
