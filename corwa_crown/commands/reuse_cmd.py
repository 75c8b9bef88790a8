"""``corwa reuse CERT_DIR --agents N --out DIR``: certify an N-agent system by
reusing a verified certificate directory (corwa_crown.reuse, the paper's RedVer).

CERT_DIR is a ``corwa certify`` / ``corwa demo`` directory (the generic local-structure
map, corwa_crown.reuse.transfer; the target is ``system.with_agents(N)`` of the
certified system), or a directory whose report.json ``kind`` belongs to a scenario
plug-in with its own reuse (e.g. ``corwa band-certify``: kind band_chain, role map
and trajectory bound, docs/theory.md 6.2).
Writes DIR/report.json (mapping summary, checks, verdict 'certified' or
'refused' with reasons, seconds, peak memory) and DIR/mapping.npy.  Exit code 0
if certified, 1 if refused, 2 for unusable input (message names the file).
"""
from __future__ import annotations

import argparse
import inspect
import json
import sys
import time
from pathlib import Path

from . import register


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("cert_dir", help="certificate directory written by corwa certify / corwa demo (config.yaml, "
                   "nets.pt, report.json) or by a scenario's own certification (e.g. corwa band-certify)")
    p.add_argument("--agents", type=int, required=True, help="number of agents N of the target system")
    p.add_argument("--out", required=True, help="output directory for report.json")
    p.add_argument("--topology", choices=("chain", "ring"), default="chain",
                   help="target graph, for systems that offer one (the platoon: predecessor chain behind the "
                        "leader, default, or a ring road)")
    p.add_argument("--system", default=None, metavar="MODULE:FACTORY",
                   help="factory that rebuilds the certified system (default: the one config.yaml records)")
    p.add_argument("--trace-memory", action="store_true",
                   help="also report the tracemalloc peak of the reuse step (slower)")


def _report_kind(d: Path):
    try:
        return json.loads((d / "report.json").read_text()).get("kind")
    except (OSError, ValueError, AttributeError):
        return None


def _run(args) -> int:
    from ..scenarios import for_report_kind

    d = Path(args.cert_dir)
    if not d.is_dir():
        print(f"corwa reuse: error: {d}: not a directory", file=sys.stderr)
        return 2
    if args.agents < 1:
        print(f"corwa reuse: error: --agents must be >= 1, got {args.agents}", file=sys.stderr)
        return 2
    sc = for_report_kind(_report_kind(d))
    if sc is not None and sc.reuse:
        rep = sc.hook("reuse")(args, d, _load)
        return rep if isinstance(rep, int) else _finish(rep, args)
    return _run_generic(args, d)


def _run_generic(args, d: Path) -> int:
    from ..certify import load_source
    from ..reuse import reuse_certificate

    src, load_s = _load(lambda p: load_source(p, args.system), d)
    if src is None:
        return 2
    grow = getattr(src.system, "with_agents", None)
    if not callable(grow):
        print(f"corwa reuse: error: {type(src.system).__name__} has no with_agents(n): it cannot say what its "
              f"{args.agents}-agent version is (see docs/adding_a_scenario.md)", file=sys.stderr)
        return 2
    if args.topology != "chain":
        if "topology" not in inspect.signature(grow).parameters:
            print(f"corwa reuse: error: --topology {args.topology}: {type(src.system).__name__}.with_agents "
                  f"offers no topologies", file=sys.stderr)
            return 2
        target = grow(args.agents, topology=args.topology)
    else:
        target = grow(args.agents)
    rep = reuse_certificate(src, target=target, trace_memory=args.trace_memory)
    rep.seconds["load_source"] = load_s  # reading the directory, not part of the reuse step
    return _finish(rep, args)


def _load(loader, d: Path):
    """(source, seconds) or (None, 0) after printing the error (names the file)."""
    from ..systems.configio import ConfigError

    t0 = time.perf_counter()
    try:
        return loader(d), time.perf_counter() - t0
    except (OSError, ValueError, KeyError, TypeError, ConfigError) as e:
        print(f"corwa reuse: error: {e}", file=sys.stderr)
        return None, 0.0


def _finish(rep, args) -> int:
    path = rep.write(args.out)
    print(json.dumps({"verdict": rep.verdict, "n_agents": rep.n_agents, "mapping": rep.mapping["counts"],
                      "seconds": round(rep.seconds.get("total", 0.0), 4), "report": str(path)}))
    for r in rep.reasons:
        print(f"refused: {r}")
    return 0 if rep.certified else 1


register("reuse", "certify an N-agent system by reusing a verified certificate (RedVer)", _add_args, _run)
