"""Measure the verifier on the 6-D closed-loop Lyapunov query (tools/examples/closed_loop_6d)
and print JSON: per run the form of the condition, the search settings, verdict, boxes,
seconds and the load average around it.

    python tools/bench_closed_loop.py [--dir DIR] [--max-boxes 400000]
        [--cap 300] [--run FORM:METHOD:BRANCHING:BATCH[:noquad] ...]

DIR (default /tmp/closed_loop_6d) is built with build.py unless it already holds the
example.  FORM is the ONNX file: reference (closed_loop.onnx), difference or plain
(closed_loop_difference.onnx / closed_loop_plain.onnx): three graphs of the same
function (quadrotor.py, ClosedLoopCondition), on roa.vnnlib; net, net_lqr, net_nopsi
(closed_loop_net*.onnx: the learned Lyapunov network and its two ablations) on
roa_net.vnnlib.  ``:noquad`` switches the quadratic head bound off (BabConfig.quad_head).
Each run uses a fresh Verifier with one thread, the box budget --max-boxes (the verdict
and boxes do not depend on machine load) and the wall-clock safety cap --cap; seconds do
depend on load, so read them with ``loadavg``.  The default runs: `corwa verify`'s
defaults (crown, smart, 512, quadratic head on) on each form, the plain form without
the quadratic head, and the learned network with its ablations.

Measured 2026-12-25 (seed 0, one thread, `corwa verify` defaults; the plain runs on a
quiet machine, some learned-net runs with other jobs beside them, so read the seconds as
a range):

| run | query | verdict | search boxes | all boxes | s |
|---|---|---|---|---|---|
| plain:crown:smart:512 | roa | unsat | 58,208 | 87,324 | 15.7-18.2 |
| plain:crown:smart:512:noquad | roa | not re-run; before the quadratic head existed: unknown, 21.7 % certified | 400,000 (budget) | 466,161 | (below) |
| net:crown:smart:512 | roa_net | unsat | 131,134 | 196,712 | 43.8-58.6 |
| net_lqr, net_nopsi | roa_net | sat (falsification) | 0 | 0 | about 1 |

Earlier (before the quadratic head; query roa, load average 4.4-7, other jobs beside):

| form:method:branching:batch | verdict | search boxes | all boxes | wall s | CPU s |
|---|---|---|---|---|---|
| plain:crown:smart:512 (today's default) | unknown, 21.7 % certified | 400,000 (budget) | 466,161 | 120.7 | 62.0 |
| difference:crown:smart:512 | unknown, 39.7 % certified | 400,000 (budget) | 522,617 | 83.9 | 69.3 |
| reference:crown:smart:512 | unsat | 216,874 | 325,316 | 48.8 | 44.3 |
| reference:crown:widest:512 | unsat | 183,582 | 275,379 | 49.6 | 39.8 |
| reference:crown:widest:8192 | unsat | 183,582 | 275,379 | 24.1 | 22.5 |
| reference:crown:mixed:8192 | unsat | 152,264 | 228,401 | 28.9 | 22.1 |

("all boxes" adds the float64 re-bounds of certified boxes.)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
BUILD = ROOT / "tools" / "examples" / "closed_loop_6d" / "build.py"

FILES = {"reference": "closed_loop.onnx", "difference": "closed_loop_difference.onnx",
         "plain": "closed_loop_plain.onnx", "net": "closed_loop_net.onnx",
         "net_lqr": "closed_loop_net_lqr.onnx", "net_nopsi": "closed_loop_net_nopsi.onnx"}
QUERY = {"net": "roa_net", "net_lqr": "roa_net", "net_nopsi": "roa_net"}   # others: roa
DEFAULT_RUNS = ("plain:crown:smart:512", "difference:crown:smart:512", "reference:crown:smart:512",
                "plain:crown:smart:512:noquad", "net:crown:smart:512", "net_lqr:crown:smart:512",
                "net_nopsi:crown:smart:512")


def ensure_example(d: Path) -> None:
    """Build the example into ``d`` unless its files are there."""
    need = [*FILES.values(), "roa.vnnlib", "roa_small.vnnlib", "roa_net.vnnlib", "meta.json"]
    if all((d / f).is_file() for f in need):
        return
    subprocess.run([sys.executable, str(BUILD), "--out", str(d)], check=True,
                   stdout=subprocess.DEVNULL)


def run_one(d: Path, query: Optional[str], run: str, max_boxes: int, cap: float) -> dict:
    from corwa_crown.spec.vnnlib import read_vnnlib
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    form, method, branching, batch, *rest = run.split(":")
    quad = not rest
    query = query or QUERY.get(form, "roa")
    cfg = VerifyConfig(bab=BabConfig(method=method, branching=branching, batch_size=int(batch),
                                     max_boxes=max_boxes, quad_head=quad), threads=1)
    load0 = [round(x, 2) for x in os.getloadavg()]
    cpu0 = time.process_time()
    t0 = time.monotonic()
    r = Verifier(cfg).verify(d / FILES[form], read_vnnlib(d / f"{query}.vnnlib"), timeout=cap)
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0  # this process's CPU seconds: near wall = not starved
    return {"run": run, "query": query, "quad_head": quad, "form": form, "method": method, "branching": branching,
            "batch_size": int(batch), "verdict": r.verdict, "boxes": r.boxes,
            "search_boxes": r.search_boxes, "certified_fraction": round(r.certified_fraction, 5),
            "stopped_by": r.stopped_by, "seconds": round(r.time_s, 2), "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "boxes_per_s": round(r.boxes / max(r.time_s, 1e-9)),
            "loadavg_before": load0, "loadavg_after": [round(x, 2) for x in os.getloadavg()]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", default="/tmp/closed_loop_6d", help="example folder (built if missing)")
    p.add_argument("--query", default=None,
                   help="VNN-LIB name in DIR without .vnnlib (default: roa_net for the net forms, roa otherwise)")
    p.add_argument("--max-boxes", type=int, default=400_000, help="box budget per run")
    p.add_argument("--cap", type=float, default=300.0, help="wall-clock safety cap per run [s]")
    p.add_argument("--run", action="append", default=None, metavar="FORM:METHOD:BRANCHING:BATCH[:noquad]",
                   help=f"a run (repeatable; default: {', '.join(DEFAULT_RUNS)})")
    a = p.parse_args(argv)
    runs = a.run or DEFAULT_RUNS
    for run in runs:
        parts = run.split(":")
        if (len(parts) not in (4, 5) or parts[0] not in FILES or not parts[3].isdigit()
                or int(parts[3]) < 1 or (len(parts) == 5 and parts[4] != "noquad")):
            p.error(f"--run {run!r}: expected FORM:METHOD:BRANCHING:BATCH[:noquad] with FORM one "
                    f"of {sorted(FILES)} and BATCH a positive integer")
    d = Path(a.dir)
    ensure_example(d)
    if a.query is not None and not (d / f"{a.query}.vnnlib").is_file():
        p.error(f"--query {a.query!r}: {d / (a.query + '.vnnlib')} does not exist")
    import torch

    rows = []
    for run in runs:
        rows.append(run_one(d, a.query, run, a.max_boxes, a.cap))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)  # progress while it runs
    print(json.dumps({"dir": str(d), "query": a.query, "max_boxes": a.max_boxes, "cap_s": a.cap,
                      "threads": 1, "torch": torch.__version__, "cpus": os.cpu_count(),
                      "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
