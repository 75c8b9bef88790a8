"""``corwa demo``: the main job (end-to-end run on a bundled example)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import register


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="corwa_demo", help="output folder (default corwa_demo)")


def _run(args) -> int:
    from ..demo import run_demo
    report = run_demo(Path(args.out))
    print(json.dumps(report, indent=2))
    return 0 if report.get("ok") else 1


register("demo", "run the main end-to-end job and write its outputs to --out", _add, _run)
