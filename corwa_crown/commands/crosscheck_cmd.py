"""``corwa crosscheck DIR --with marabou``: compare expected.csv with Marabou.

Runs Marabou on the ReLU-only instances of a benchmark folder and prints one line
per instance (agree / disagree / inconclusive / skipped) and a JSON summary.
Exit code 0 if nothing disagrees, 1 if some instance disagrees (or Marabou's sat
could not be confirmed), 2 if maraboupy is missing or the folder is unusable.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import register


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="benchmark folder with instances.csv and expected.csv")
    p.add_argument("--with", dest="tool", choices=["marabou"], default="marabou",
                   help="the other verifier (only marabou for now)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per instance for Marabou (default 60)")
    p.add_argument("--limit", type=int, default=None, help="only the first N instances")
    p.add_argument("--json", default=None, help="also write the per-instance results here (JSON)")


def _run(args) -> int:
    from dataclasses import asdict

    from ..verify.crosscheck import MarabouUnavailable, crosscheck, summary
    from ..verify.batch import InstancesError

    try:
        res = crosscheck(Path(args.dir), args.timeout, log=lambda s: print(s, flush=True), limit=args.limit)
    except MarabouUnavailable as exc:
        print(f"corwa crosscheck: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, InstancesError, ValueError) as exc:
        print(f"corwa crosscheck: error: {exc}", file=sys.stderr)
        return 2
    s = summary(res)
    errors = sum(r.other == "error" for r in res)
    s["marabou_errors"] = errors
    print(json.dumps(s, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(r) for r in res], indent=1) + "\n")
    if s["disagree"]:
        print(f"corwa crosscheck: {s['disagree']} instance(s) DISAGREE with expected.csv", file=sys.stderr)
        return 1
    if errors:
        print(f"corwa crosscheck: Marabou failed on {errors} instance(s)", file=sys.stderr)
        return 1
    return 0


register("crosscheck", "re-verify a benchmark folder's ReLU-only instances with Marabou and compare",
         _add_args, _run)
