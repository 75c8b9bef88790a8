"""Compare branch-and-bound settings (plain CROWN vs selective alpha-CROWN, ...) on
the same instances and print JSON: per set and setting the verdicts, total boxes,
search boxes and seconds, plus one row per instance.

    python tools/bench_bounds.py [--set platoon|acasxu|all] [--subset K]
        [--max-boxes N] [--acas-max-boxes N] [--variant NAME:key=val,key=val ...]
        [--out results.json]

Sets:
* platoon: the K (default 30) instances of vnnlib/corwa_platoon with the most boxes
  in its expected.csv;
* acasxu: a fixed sample of prop_1 / prop_2 instances of ACAS Xu (--acas-root,
  default ../shared/benchmarks/acasxu), including the two hard prop_2 ones (3_3, 4_2),
  with a box budget (--acas-max-boxes) so that they end.

Settings (``--variant``, repeatable; default ``crown`` and ``alpha``): a name and
BabConfig fields, e.g. ``alpha:alpha_depth=4,alpha_iters=5``; ``crown`` alone is the
default BabConfig.  Every instance runs each setting in turn, one after the other in
one process (networks stay loaded), so a load change hits all settings alike; boxes do
not depend on load, seconds do: compare seconds only within one run, and read the
load averages in the output.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ACAS_SAMPLE = [  # (network i_j, property): prop_2 unsat incl. the two hard ones, one sat, prop_1
    ("3_3", "prop_2"), ("4_2", "prop_2"), ("1_1", "prop_2"), ("1_7", "prop_2"), ("1_9", "prop_2"),
    ("2_1", "prop_2"), ("1_1", "prop_1"), ("2_4", "prop_1"), ("3_5", "prop_1"), ("4_1", "prop_1"),
    ("5_3", "prop_1"),
]
DEFAULT_VARIANTS = ["crown", "alpha:alpha_depth=4,alpha_iters=5"]


def parse_variant(text: str) -> Tuple[str, Dict]:
    """'name:key=val,key=val' -> (name, {key: value}); values are read as JSON when they
    parse (numbers, null, true), else kept as strings."""
    name, _, rest = text.partition(":")
    fields: Dict = {}
    for part in filter(None, rest.split(",")):
        k, sep, v = part.partition("=")
        if not sep:
            raise SystemExit(f"bench_bounds: --variant {text!r}: {part!r} is not key=value")
        try:
            fields[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            fields[k.strip()] = v.strip()
    from corwa_crown.verify.bab import BabConfig
    bad = sorted(set(fields) - set(BabConfig.__dataclass_fields__))
    if not name.strip():
        raise SystemExit(f"bench_bounds: --variant {text!r}: give a name before ':'")
    if bad:
        raise SystemExit(f"bench_bounds: --variant {text!r}: {bad} are not BabConfig fields "
                         f"(see corwa_crown/verify/bab.py)")
    return name.strip(), fields


def platoon_instances(k: int) -> List[dict]:
    root = ROOT / "vnnlib" / "corwa_platoon"
    with open(root / "expected.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    rows.sort(key=lambda r: (-int(r["boxes"]), r["vnnlib"]))
    return [{"set": "platoon", "onnx": root / r["onnx"], "vnnlib": root / r["vnnlib"],
             "name": Path(r["vnnlib"]).stem, "expected": r["result"], "ref_boxes": int(r["boxes"])}
            for r in rows[:k]]


def acas_instances(root: Path, k: int) -> List[dict]:
    exp = {}
    with open(root / "expected.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            exp[(r["onnx"], r["vnnlib"])] = r["expected"]
    out = []
    for net, prop in ACAS_SAMPLE[:k]:
        onnx = f"onnx/ACASXU_run2a_{net}_batch_2000.onnx"
        vn = f"vnnlib/{prop}.vnnlib"
        out.append({"set": "acasxu", "onnx": root / onnx, "vnnlib": root / vn,
                    "name": f"{net}_{prop}", "expected": exp.get((onnx, vn))})
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", choices=["platoon", "acasxu", "all"], default="all")
    p.add_argument("--subset", type=int, default=None, metavar="K",
                   help="instances per set (platoon: the K hardest, default 30; acasxu: the first K "
                        f"of the sample of {len(ACAS_SAMPLE)})")
    p.add_argument("--max-boxes", type=int, default=None, help="box budget for platoon (default none)")
    p.add_argument("--acas-max-boxes", type=int, default=50_000, help="box budget for ACAS Xu (default 50000)")
    p.add_argument("--acas-root", type=Path, default=ROOT.parent / "shared" / "benchmarks" / "acasxu")
    p.add_argument("--timeout", type=float, default=300.0, help="wall-clock safety cap per run, s")
    p.add_argument("--variant", action="append", default=None, metavar="NAME:key=val,...")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="also write the JSON here")
    a = p.parse_args()

    import torch

    from corwa_crown.spec.vnnlib import read_vnnlib
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    torch.set_num_threads(a.threads)
    variants = [parse_variant(v) for v in (a.variant or DEFAULT_VARIANTS)]
    insts: List[dict] = []
    if a.set in ("platoon", "all"):
        insts += platoon_instances(a.subset or 30)
    if a.set in ("acasxu", "all"):
        if not (a.acas_root / "instances.csv").is_file():
            raise SystemExit(f"bench_bounds: no ACAS Xu benchmark at {a.acas_root}")
        insts += acas_instances(a.acas_root, a.subset or len(ACAS_SAMPLE))
    verifiers = {}
    for name, fields in variants:
        budget = {"platoon": a.max_boxes, "acasxu": a.acas_max_boxes}
        verifiers[name] = {s: Verifier(VerifyConfig(bab=BabConfig(max_boxes=b, **fields), threads=a.threads))
                           for s, b in budget.items()}
    load0, t_all = [round(x, 2) for x in os.getloadavg()], time.monotonic()
    rows = []
    for inst in insts:
        spec = read_vnnlib(inst["vnnlib"])
        row = {"set": inst["set"], "name": inst["name"], "expected": inst["expected"]}
        for name, _ in variants:
            t0 = time.monotonic()
            r = verifiers[name][inst["set"]].verify(inst["onnx"], spec, timeout=a.timeout)
            row[name] = {"verdict": r.verdict, "boxes": r.boxes, "search_boxes": r.search_boxes,
                         "certified": round(r.certified_fraction, 6), "time_s": round(r.time_s, 3),
                         "wall_s": round(time.monotonic() - t0, 3), "stopped_by": r.stopped_by}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    summary: Dict = {}
    for s in sorted({r["set"] for r in rows}):
        rs = [r for r in rows if r["set"] == s]
        summary[s] = {}
        for name, _ in variants:
            vs = [r[name] for r in rs]
            wrong = sum(1 for r in rs if r["expected"] in ("sat", "unsat")
                        and r[name]["verdict"] in ("sat", "unsat") and r[name]["verdict"] != r["expected"])
            summary[s][name] = {
                "instances": len(rs), "solved": sum(v["verdict"] in ("sat", "unsat") for v in vs),
                "wrong": wrong, "boxes": sum(v["boxes"] for v in vs),
                "search_boxes": sum(v["search_boxes"] for v in vs),
                "time_s": round(sum(v["time_s"] for v in vs), 2)}
    out = {"variants": {n: f for n, f in variants}, "platoon_max_boxes": a.max_boxes,
           "acas_max_boxes": a.acas_max_boxes, "summary": summary, "rows": rows,
           "load_before": load0, "load_after": [round(x, 2) for x in os.getloadavg()],
           "total_wall_s": round(time.monotonic() - t_all, 1), "threads": a.threads,
           "torch": torch.__version__, "python": platform.python_version(), "cpus": os.cpu_count()}
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 1 if any(v["wrong"] for s in summary.values() for v in s.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
