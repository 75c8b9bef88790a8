"""``corwa demo``: the main job (end-to-end run on a bundled example)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import register


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="corwa_demo", help="output folder (default corwa_demo)")
    p.add_argument("--config", default=None,
                   help="training config YAML (default configs/train_platoon.yaml, or _ci with --quick)")
    p.add_argument("--quick", action="store_true",
                   help="reduced CI run: trains, verifies and writes everything, all-unsat not required")
    p.add_argument("--no-sim", action="store_true", help="skip the closed-loop simulation table")
    p.add_argument("--noncoop", action="store_true",
                   help="also train the non-cooperative baseline (diagonal couplings) and add it to the table")


def _run(args) -> int:
    from ..demo import run_demo
    cfg = getattr(args, "config", None)
    report = run_demo(Path(args.out), config_path=Path(cfg) if cfg else None, quick=bool(getattr(args, "quick", False)),
                      simulate=not getattr(args, "no_sim", False), noncooperative=bool(getattr(args, "noncoop", False)))
    print(json.dumps(report, indent=2))
    return 0 if report.get("ok") else 1


register("demo", "run the main end-to-end job and write its outputs to --out", _add, _run)
