#!/usr/bin/env python3
"""Wall time of ``corwa batch`` with the process pool and with Ray, and Ray's per-task overhead.

  python3 tools/bench_batch_backends.py                 # all 186 ACAS Xu instances, both backends
  python3 tools/bench_batch_backends.py --subset 30     # 30 of them (half sat), as bench_acasxu.py picks

Each backend runs ``corwa batch`` in its own process (``--repeat`` times, alternating
which goes first) with the same ``--workers`` (2:
two pool processes, or a local Ray with 2 CPUs and one task per instance), into its
own fresh results file; "wall_s" is the whole command (start-up of Ray and of the
workers included), "batch_wall_s" the batch's own clock.  Verdicts are compared
instance by instance; a sat/unsat disagreement makes the exit status 1.

Overhead: 100 trivial instances (a 3-16-1 ReLU net, 100 boxes it is certified on
in milliseconds) through both backends, and 100 no-op jobs through both executors
after their workers are up; both reported as milliseconds per task.
Timings on a shared machine vary with its load: the load average is printed beside them.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO))

from bench_acasxu import default_root, pick_subset, read_expected  # noqa: E402


def _load() -> list:
    return [round(x, 2) for x in os.getloadavg()]


def run_cli_batch(inst: Path, root: Path, results: Path, backend: str, workers: int, extra=()) -> dict:
    summary = results.with_suffix(".summary.json")
    cmd = [sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--root", str(root),
           "--results", str(results), "--workers", str(workers), "--no-progress",
           "--backend", backend, "--summary-json", str(summary), *extra]
    load0 = _load()
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"corwa batch --backend {backend} exited {proc.returncode}: {proc.stderr[-2000:]}")
    s = json.loads(summary.read_text())
    with open(results, newline="") as fh:
        verdicts = {(r["onnx"], r["vnnlib"]): r["result"] for r in csv.DictReader(fh)}
    return {"backend": backend, "wall_s": round(wall, 2), "batch_wall_s": s["wall_s_this_run"],
            "sum_instance_s": s["total_time_s"], "counts": s["counts"], "instances": s["instances"],
            "threads_per_worker": s["threads_per_worker"], "load_before": load0, "load_after": _load(),
            "_verdicts": verdicts}


def compare(a: dict, b: dict) -> dict:
    va, vb = a.pop("_verdicts"), b.pop("_verdicts")
    differ = sorted(k for k in va if va[k] != vb.get(k))
    contradict = [k for k in differ if {va[k], vb.get(k)} == {"sat", "unsat"}]
    return {"same_instances": set(va) == set(vb), "differ": [[*k, va[k], vb.get(k)] for k in differ],
            "sat_unsat_contradictions": len(contradict)}


def trivial_instances(folder: Path, n: int) -> Path:
    import numpy as np
    import torch
    from corwa_crown import Spec, export_onnx, write_vnnlib
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1))
    with torch.no_grad():
        net[-1].bias.fill_(100.0)  # output >= 0 everywhere near the origin: unsat at the first bound
    export_onnx(net, 3, folder / "tiny.onnx")
    rows = []
    for i in range(n):
        c = np.full(3, 0.01 * i)
        write_vnnlib(Spec.all_nonnegative(c - 0.1, c + 0.1, 1), folder / f"box{i}.vnnlib")
        rows.append(f"tiny.onnx,box{i}.vnnlib,30\n")
    inst = folder / "instances.csv"
    inst.write_text("".join(rows))
    return inst


def _noop(job):
    return job


def executor_overhead(kind: str, workers: int, n: int) -> dict:
    from corwa_crown.verify.executor import make_executor
    t0 = time.monotonic()
    with make_executor(kind, workers) as ex:
        list(ex.imap_unordered(_noop, range(2 * workers)))  # workers up
        up = time.monotonic() - t0
        t1 = time.monotonic()
        out = list(ex.imap_unordered(_noop, range(n)))
        dt = time.monotonic() - t1
    assert sorted(i for i, _ in out) == list(range(n))
    return {"start_s": round(up, 2), "ms_per_task": round(1000 * dt / n, 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=None, help="ACAS Xu folder (instances.csv, expected.csv)")
    ap.add_argument("--subset", type=int, default=0, help="only this many ACAS Xu instances (half sat); 0 = all")
    ap.add_argument("--timeout", type=float, default=None, help="override every instance's timeout")
    ap.add_argument("--workers", type=int, default=2, help="pool processes / local Ray CPUs (default 2)")
    ap.add_argument("--trivial", type=int, default=100, help="trivial instances for the overhead (default 100)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="ACAS Xu runs per backend, in alternating order (default 1)")
    ap.add_argument("--skip-acasxu", action="store_true", help="only the overhead measurements")
    ap.add_argument("--json-out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    try:
        import ray  # noqa: F401
    except ImportError:
        print(json.dumps({"error": "ray is not installed: pip install 'corwa-crown[ray]'"}))
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="bench_backends_"))
    out = {"benchmark": "batch_backends", "workers": args.workers, "cpu_count": os.cpu_count()}
    bad = 0
    if not args.skip_acasxu:
        root = (args.root or default_root()).resolve()
        if not (root / "instances.csv").is_file():
            print(json.dumps({"error": f"{root}/instances.csv not found"}))
            return 2
        with open(root / "instances.csv", newline="") as fh:
            rows = [r for r in csv.reader(fh) if r]
        if args.subset:
            rows = pick_subset(root, read_expected(root), args.subset)
        if args.timeout:
            rows = [[r[0], r[1], str(args.timeout)] for r in rows]
        inst = tmp / "acasxu.csv"
        with open(inst, "w", newline="") as fh:
            csv.writer(fh).writerows(rows)
        runs = []
        for rep in range(args.repeat):
            # alternate the order (pool first, then Ray first, ...) so a load trend favours neither
            order = ("process", "ray") if rep % 2 == 0 else ("ray", "process")
            got = {b: run_cli_batch(inst, root, tmp / f"acas_{b}_{rep}.csv", b, args.workers) for b in order}
            cmp_ = compare(got["process"], got["ray"])
            bad += cmp_["sat_unsat_contradictions"]
            runs.append({"order": list(order), "process": got["process"], "ray": got["ray"], "verdicts": cmp_,
                         "ray_over_pool_wall": round(got["ray"]["wall_s"] / got["process"]["wall_s"], 3)})
        ratios = sorted(r["ray_over_pool_wall"] for r in runs)
        out["acasxu"] = {"instances": len(rows), "subset": bool(args.subset), "runs": runs,
                         "ray_over_pool_wall_median": ratios[len(ratios) // 2],
                         "ray_over_pool_wall_all": ratios}
    if args.trivial:
        inst = trivial_instances(tmp, args.trivial)
        pool = run_cli_batch(inst, tmp, tmp / "triv_pool.csv", "process", args.workers)
        rayr = run_cli_batch(inst, tmp, tmp / "triv_ray.csv", "ray", args.workers)
        cmp_ = compare(pool, rayr)
        bad += cmp_["sat_unsat_contradictions"]
        n = args.trivial
        out["trivial"] = {
            "instances": n, "process": pool, "ray": rayr, "verdicts": cmp_,
            "ray_extra_ms_per_instance_wall": round(1000 * (rayr["wall_s"] - pool["wall_s"]) / n, 1),
            "ray_extra_ms_per_instance_batch": round(1000 * (rayr["batch_wall_s"] - pool["batch_wall_s"]) / n, 1),
            "noop_process": executor_overhead("process", args.workers, n),
            "noop_ray": executor_overhead("ray", args.workers, n),
        }
    out["results_dir"] = str(tmp)
    text = json.dumps(out, indent=2)
    print(text)
    if args.json_out:
        args.json_out.write_text(text + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
