"""CLI hooks of the platoon scenario (``corwa demo platoon``, the default demo)."""
from __future__ import annotations

import json
from pathlib import Path


def run_demo_cli(args) -> int:
    """Train, verify and simulate the platoon certificate; print the JSON summary."""
    from .demo import run_demo

    cfg = getattr(args, "config", None)
    report = run_demo(Path(args.out), config_path=Path(cfg) if cfg else None, quick=bool(getattr(args, "quick", False)),
                      simulate=not getattr(args, "no_sim", False), noncooperative=bool(getattr(args, "noncoop", False)))
    print(json.dumps(report, indent=2))
    return 0 if report.get("ok") else 1
