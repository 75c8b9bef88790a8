#!/usr/bin/env python3
"""Run ``corwa batch`` on the ACAS Xu VNN-COMP benchmark and print a JSON summary.

  python3 tools/bench_acasxu.py                      # all 186 instances
  python3 tools/bench_acasxu.py --subset 10          # reduced run (CI): 5 sat + 5 unsat

The verdicts are compared with expected.csv (consensus of five verifiers): "wrong"
counts any verdict that contradicts it (sat vs unsat); "solved" counts right sat/unsat.
Re-running with the same --results resumes.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def default_root() -> Path:
    for cand in (REPO.parent / "shared" / "benchmarks" / "acasxu",
                 REPO / "shared" / "benchmarks" / "acasxu"):
        if (cand / "instances.csv").is_file():
            return cand
    return REPO.parent / "shared" / "benchmarks" / "acasxu"


def read_expected(root: Path) -> dict:
    with open(root / "expected.csv", newline="") as fh:
        return {(r["onnx"], r["vnnlib"]): r for r in csv.DictReader(fh)}


def pick_subset(root: Path, expected: dict, k: int) -> list:
    """k instances, half sat and half unsat, those the reference tools found quickest."""
    rows = []
    with open(root / "instances.csv", newline="") as fh:
        rows = [r for r in csv.reader(fh) if r]
    def ref_time(r):
        e = expected.get((r[0], r[1]), {})
        return float(e.get("nnenum_time_s") or 1e9)
    sat = sorted([r for r in rows if expected.get((r[0], r[1]), {}).get("expected") == "sat"], key=ref_time)
    uns = sorted([r for r in rows if expected.get((r[0], r[1]), {}).get("expected") == "unsat"], key=ref_time)
    # spread over properties: take every other quick one rather than the quickest run
    return sat[: k // 2] + uns[::7][: k - k // 2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=None, help="benchmark folder (instances.csv, expected.csv)")
    ap.add_argument("--results", type=Path, default=None, help="results CSV (default: a temp file)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--subset", type=int, default=0, help="run only this many instances (half sat)")
    ap.add_argument("--timeout", type=float, default=None, help="override every instance's timeout")
    ap.add_argument("--branching", default="smart")
    ap.add_argument("--lp-depth", default=None,
                    help="passed to corwa batch (a depth or 'off'; default: corwa's)")
    ap.add_argument("--json-out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)

    root = (args.root or default_root()).resolve()
    if not (root / "instances.csv").is_file():
        print(json.dumps({"error": f"{root}/instances.csv not found"}))
        return 2
    expected = read_expected(root)
    tmp = Path(tempfile.mkdtemp(prefix="bench_acasxu_"))
    rows = []
    with open(root / "instances.csv", newline="") as fh:
        rows = [r for r in csv.reader(fh) if r]
    if args.subset:
        rows = pick_subset(root, expected, args.subset)
    if args.timeout:
        rows = [[r[0], r[1], str(args.timeout)] for r in rows]
    inst = tmp / "instances.csv"
    with open(inst, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    results = args.results or (tmp / "results.csv")
    cmd = [sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--root", str(root),
           "--results", str(results), "--workers", str(args.workers), "--no-progress",
           "--branching", args.branching, "--summary-json", str(tmp / "summary.json")]
    if args.threads:
        cmd += ["--threads", str(args.threads)]
    if args.lp_depth is not None:
        cmd += ["--lp-depth", str(args.lp_depth)]
    proc = subprocess.run(cmd, cwd=str(REPO), stdout=subprocess.PIPE, stderr=sys.stderr, text=True)
    if proc.returncode != 0:
        print(json.dumps({"error": f"corwa batch exited {proc.returncode}", "stdout": proc.stdout[-2000:]}))
        return 1
    batch_summary = json.loads((tmp / "summary.json").read_text())
    wanted = {(r[0], r[1]) for r in rows}
    with open(results, newline="") as fh:
        got = [r for r in csv.DictReader(fh) if (r["onnx"], r["vnnlib"]) in wanted]
    counts, wrong, solved, times, wrong_list = {}, 0, 0, [], []
    for r in got:
        v = r["result"]
        counts[v] = counts.get(v, 0) + 1
        times.append(float(r["time_s"]))
        exp = expected.get((r["onnx"], r["vnnlib"]), {}).get("expected")
        if v in ("sat", "unsat") and exp in ("sat", "unsat"):
            if v == exp:
                solved += 1
            else:
                wrong += 1
                wrong_list.append([r["onnx"], r["vnnlib"], v, exp])
    out = {
        "benchmark": "acasxu", "instances": len(got), "solved": solved, "wrong": wrong,
        "wrong_instances": wrong_list, "counts": counts,
        "total_time_s": round(sum(times), 2),
        "median_time_s": round(statistics.median(times), 3) if times else None,
        "max_time_s": round(max(times), 2) if times else None,
        "slowest": [[r["onnx"].split("/")[-1], r["vnnlib"].split("/")[-1], r["result"],
                     round(float(r["time_s"]), 2)]
                    for r in sorted(got, key=lambda r: -float(r["time_s"]))[:5]],
        "wall_s": batch_summary.get("wall_s_this_run"),
        "workers": batch_summary.get("workers"), "threads_per_worker": batch_summary.get("threads_per_worker"),
        "branching": args.branching, "lp_depth": args.lp_depth or "default",
        "cpu_count": os.cpu_count(), "results_csv": str(results),
    }
    text = json.dumps(out, indent=2)
    print(text)
    if args.json_out:
        args.json_out.write_text(text + "\n")
    return 0 if wrong == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
