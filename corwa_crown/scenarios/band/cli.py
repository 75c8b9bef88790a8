"""CLI hooks of the band scenario.

``corwa band-certify [--config FILE] --out DIR``: verify the speed-band chain
certificate of a q-follower platoon source (docs/theory.md section 6.2) and write
DIR/config.yaml, DIR/report.json (and with --export every query as ONNX +
VNN-LIB).  Exit code 0 if every query is unsat, 1 otherwise, 2 for unusable input.
``corwa reuse DIR --agents N`` then certifies the N-follower chain (:func:`reuse_cli`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ...verify.executor_options import SettingsError, add_executor_arguments, settings_from_args

DEFAULT = Path(__file__).resolve().parents[3] / "configs" / "platoon_band.yaml"


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(DEFAULT), help=f"YAML with sections system and band (default {DEFAULT.name})")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--max-boxes", type=int, default=None,
                   help="box budget per query that decides the verdicts (default 400000; the same on a quiet "
                        "or a busy machine)")
    p.add_argument("--timeout", type=float, default=900.0,
                   help="wall-clock safety cap per query in seconds (default 900; reported when it stops a query)")
    p.add_argument("--export", action="store_true", help="also write every query as ONNX + VNN-LIB under DIR/queries")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(p, "the queries")


def _run(args) -> int:
    from ...systems.configio import ConfigError
    from .certify import certify_band

    from ...verify.executor import ExecutorError
    from .certify import BAND_MAX_BOXES

    try:
        ex = settings_from_args(args).make()   # None: in this process
    except (ExecutorError, SettingsError) as e:
        print(f"corwa band-certify: error: {e}", file=sys.stderr)
        return 2
    try:
        src = certify_band(args.config, out=args.out, timeout=args.timeout, export=args.export,
                           progress=not args.no_progress,
                           max_boxes=BAND_MAX_BOXES if args.max_boxes is None else args.max_boxes, executor=ex)
    except (OSError, ValueError, ConfigError) as e:
        print(f"corwa band-certify: error: {e}", file=sys.stderr)
        return 2
    finally:
        if ex is not None:
            ex.close()
    counts = {}
    for v in src.verdicts.values():
        counts[v] = counts.get(v, 0) + 1
    print(json.dumps({"all_unsat": src.all_unsat, "verdicts": counts, "seconds": round(src.source_seconds, 2),
                      "report": str(Path(args.out) / "report.json")}))
    return 0 if src.all_unsat else 1


COMMAND = ("band-certify", "verify the speed-band chain certificate of a platoon source (reusable to long chains)",
           _add_args, _run)


def reuse_cli(args, d: Path, load) -> int:
    """``corwa reuse DIR`` on a band-chain source: role map and trajectory bound
    (docs/theory.md 6.2).  ``load(loader, d)`` reads it (errors already printed)."""
    from .certify import load_band_source
    from .reuse import band_chain_target, reuse_band

    src, load_s = load(load_band_source, d)
    if src is None:
        return 2
    rep = reuse_band(src, band_chain_target(src, args.agents, args.topology), trace_memory=args.trace_memory)
    rep.seconds["load_source"] = load_s
    return rep
