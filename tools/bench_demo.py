"""Run the demo once and print wall time and per-stage times as JSON.

usage: python tools/bench_demo.py [--out DIR] [--quick] [--config FILE] [--no-sim]
Stages: train_s (CEGIS training), cegis_verify_s (verification inside the CEGIS
rounds), final_verify_s (last pass on the frozen modules), export_s (ONNX +
VNN-LIB files), simulation_s, total wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="output folder (default: a fresh temporary folder)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--config", default=None)
    ap.add_argument("--no-sim", action="store_true")
    a = ap.parse_args()
    t0 = time.monotonic()
    from corwa_crown.scenarios.platoon.demo import run_demo  # import time counts: a fresh run pays it too
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="corwa_bench_"))
    res = run_demo(out, config_path=Path(a.config) if a.config else None, quick=a.quick, simulate=not a.no_sim)
    wall = time.monotonic() - t0
    rep = json.loads((out / "report.json").read_text())
    times = dict(rep.get("times", {}))
    sim = rep.get("simulation") or {}
    if isinstance(sim, dict) and "seconds" in sim:
        times["simulation_s"] = sim["seconds"]
    print(json.dumps({"wall_s": round(wall, 1), "ok": res["ok"], "all_unsat": res["all_unsat"],
                      "unsat": res["unsat"], "queries": res["queries"], "rounds": res["rounds"],
                      "stages_s": {k: round(float(v), 1) for k, v in times.items()},
                      "per_query": [{k: q[k] for k in ("name", "verdict", "seconds", "boxes", "source")}
                                    for q in rep["queries"]],
                      "cpu_count": os.cpu_count(), "out": str(out)}, indent=2))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
