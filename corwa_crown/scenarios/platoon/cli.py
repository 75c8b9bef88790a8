"""CLI hooks of the platoon scenario (``corwa demo platoon``, the default demo)."""
from __future__ import annotations

import json
from pathlib import Path


def run_demo_cli(args) -> int:
    """Train, verify and simulate the platoon certificate; print the JSON summary."""
    import sys

    from ...verify.executor import ExecutorError
    from ...verify.executor_options import SettingsError
    from .demo import run_demo

    cfg = getattr(args, "config", None)
    try:
        report = run_demo(Path(args.out), config_path=Path(cfg) if cfg else None,
                          quick=bool(getattr(args, "quick", False)), simulate=not getattr(args, "no_sim", False),
                          noncooperative=bool(getattr(args, "noncoop", False)), executor_flags=args)
    except (SettingsError, ExecutorError) as e:   # bad flags; Ray missing (the message says how to
        # install it) or its cluster unreachable: nothing was written
        print(f"corwa demo platoon: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    return 0 if report.get("ok") else 1
