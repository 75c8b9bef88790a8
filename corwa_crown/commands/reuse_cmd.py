"""``corwa reuse CERT_DIR --agents N --out DIR``: certify an N-follower platoon by
reusing a verified certificate directory (corwa_crown.reuse, the paper's RedVer).

CERT_DIR is either a ``corwa certify`` directory (the generic local-structure map,
corwa_crown.reuse.transfer) or a ``corwa band-certify`` directory (report kind
band_chain: role map and trajectory bound, corwa_crown.reuse.band; docs/theory.md 6.2).
Writes DIR/report.json (mapping summary, checks, verdict 'certified' or
'refused' with reasons, seconds, peak memory) and DIR/mapping.npy.  Exit code 0
if certified, 1 if refused, 2 for unusable input (message names the file).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from . import register


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("cert_dir", help="certificate directory written by corwa certify (config.yaml, nets.pt, "
                   "report.json) or by corwa band-certify (report.json kind band_chain)")
    p.add_argument("--agents", type=int, required=True, help="number of followers N of the target platoon")
    p.add_argument("--out", required=True, help="output directory for report.json")
    p.add_argument("--topology", choices=("chain", "ring"), default="chain",
                   help="target graph: predecessor chain behind the leader (default) or a ring road")
    p.add_argument("--trace-memory", action="store_true",
                   help="also report the tracemalloc peak of the reuse step (slower)")


def _run(args) -> int:
    from ..reuse import PlatoonTarget, load_source, reuse_certificate
    from ..systems.platoon import PlatoonSystem

    d = Path(args.cert_dir)
    if not d.is_dir():
        print(f"corwa reuse: error: {d}: not a directory", file=sys.stderr)
        return 2
    if args.agents < 1:
        print(f"corwa reuse: error: --agents must be >= 1, got {args.agents}", file=sys.stderr)
        return 2
    from ..certificate.band_certify import is_band_dir
    if is_band_dir(d):
        return _run_band(args, d)
    src, load_s = _load(load_source, d)
    if src is None:
        return 2
    if args.topology == "ring":
        if not isinstance(src.system, PlatoonSystem):
            print("corwa reuse: error: --topology ring needs a platoon certificate", file=sys.stderr)
            return 2
        target = PlatoonTarget(dataclasses.replace(src.system.cfg, n_followers=args.agents), topology="ring")
        rep = reuse_certificate(src, target=target, trace_memory=args.trace_memory)
    else:
        rep = reuse_certificate(src, n_agents=args.agents, trace_memory=args.trace_memory)
    rep.seconds["load_source"] = load_s  # reading the directory, not part of the reuse step
    return _finish(rep, args)


def _run_band(args, d: Path) -> int:
    """A band-chain source (corwa band-certify; docs/theory.md 6.2)."""
    from ..certificate.band_certify import load_band_source
    from ..reuse.band import band_chain_target, reuse_band

    src, load_s = _load(load_band_source, d)
    if src is None:
        return 2
    rep = reuse_band(src, band_chain_target(src, args.agents, args.topology), trace_memory=args.trace_memory)
    rep.seconds["load_source"] = load_s
    return _finish(rep, args)


def _load(loader, d: Path):
    """(source, seconds) or (None, 0) after printing the error (names the file)."""
    t0 = time.perf_counter()
    try:
        return loader(d), time.perf_counter() - t0
    except (OSError, ValueError, KeyError) as e:
        print(f"corwa reuse: error: {e}", file=sys.stderr)
        return None, 0.0


def _finish(rep, args) -> int:
    path = rep.write(args.out)
    print(json.dumps({"verdict": rep.verdict, "n_agents": rep.n_agents, "mapping": rep.mapping["counts"],
                      "seconds": round(rep.seconds.get("total", 0.0), 4), "report": str(path)}))
    for r in rep.reasons:
        print(f"refused: {r}")
    return 0 if rep.certified else 1


register("reuse", "certify an N-agent platoon by reusing a verified certificate (RedVer)", _add_args, _run)
