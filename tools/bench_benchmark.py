"""Time corwa-crown's verifier on a whole benchmark folder (default: the shipped
vnnlib/corwa_platoon) and print JSON: per-verdict counts, total / max / median
seconds, and whether every verdict equals expected.csv.

    python tools/bench_benchmark.py [DIR] [--threads 1] [--subset K] [--out results.json]

``--subset K`` verifies K instances only (CI's reduced size): every instance that
expected.csv calls sat, up to K/2, and the rest spread evenly over the others in
instances.csv order; the output says which were picked.

Each instance is verified from its files (ONNX via load_onnx, VNN-LIB via
read_vnnlib) with the timeout of instances.csv, in one process (networks are
cached as in ``corwa batch``).  Exit code 1 if any verdict differs from expected.csv.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def pick_subset(insts, expected: dict, k: int) -> list:
    """k instances: those expected sat (up to k // 2, in order), then the others at an
    even stride; returned in instances.csv order."""
    if k < 1:
        raise SystemExit(f"bench_benchmark: --subset must be >= 1, got {k}")
    is_sat = [expected.get((i.onnx, i.vnnlib), {}).get("result") == "sat" for i in insts]
    sat = [j for j, f in enumerate(is_sat) if f][: k // 2]
    rest = [j for j, f in enumerate(is_sat) if not f]
    n = min(k - len(sat), len(rest))
    picked = set(sat) | {rest[int(t * len(rest) / n)] for t in range(n)} if n > 0 else set(sat)
    return [insts[j] for j in sorted(picked)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dir", nargs="?", default=str(ROOT / "vnnlib" / "corwa_platoon"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the JSON (with per-instance rows) here")
    p.add_argument("--subset", type=int, default=None, metavar="K",
                   help="verify K instances only: the expected-sat ones (up to K/2), the rest evenly spread")
    a = p.parse_args()

    import torch

    from corwa_crown.benchmark import read_expected_csv
    from corwa_crown.spec.vnnlib import read_vnnlib
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.batch import read_instances

    torch.set_num_threads(a.threads)
    root = Path(a.dir)
    insts = read_instances(root / "instances.csv", malformed="raise")
    exp_path = root / "expected.csv"
    expected = read_expected_csv(exp_path) if exp_path.is_file() else {}
    n_all = len(insts)
    if a.subset is not None:
        insts = pick_subset(insts, expected, a.subset)
    ver = Verifier(VerifyConfig(threads=a.threads))
    rows, t_all = [], time.monotonic()
    for inst in insts:
        t0 = time.monotonic()
        r = ver.verify(root / inst.onnx, read_vnnlib(root / inst.vnnlib), timeout=inst.timeout)
        wall = time.monotonic() - t0
        exp = expected.get((inst.onnx, inst.vnnlib), {}).get("result")
        rows.append({"vnnlib": inst.vnnlib, "onnx": inst.onnx, "result": r.verdict, "time_s": round(r.time_s, 3),
                     "wall_s": round(wall, 3), "boxes": r.boxes, "expected": exp})
    total = time.monotonic() - t_all
    times = [r["time_s"] for r in rows]
    mism = [r for r in rows if r["expected"] is not None and r["expected"] != r["result"]]
    out = {"dir": str(root), "instances": len(rows), "of_instances": n_all, "subset": a.subset,
           "verdicts": dict(Counter(r["result"] for r in rows)),
           "total_wall_s": round(total, 2), "sum_verify_s": round(sum(times), 2),
           "max_s": round(max(times), 3) if times else None,
           "median_s": round(statistics.median(times), 3) if times else None,
           "expected_compared": sum(r["expected"] is not None for r in rows), "mismatches": mism,
           "picked": [r["vnnlib"] for r in rows] if a.subset is not None else None,
           "threads": a.threads, "torch": torch.__version__, "python": platform.python_version(),
           "machine": platform.machine()}
    print(json.dumps(out, indent=1))
    if a.out:
        Path(a.out).write_text(json.dumps({**out, "rows": rows}, indent=1) + "\n")
    return 1 if mism else 0


if __name__ == "__main__":
    sys.exit(main())
