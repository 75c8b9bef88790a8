"""Per-query verdicts and box counts of verification runs, collected and compared.

    python tools/bench_boxes.py collect [NAME=]PATH ... [--pass quiet|busy] [--out FILE]
    python tools/bench_boxes.py diff BEFORE AFTER [--markdown] [--out FILE]

``collect`` reads each PATH into one job of {name, verdict, boxes} entries and prints
the collection as JSON.  PATH may be:

* a report.json (or the folder holding it) of ``corwa demo``, ``corwa demo robots`` /
  tools/robots_ablation.py, ``corwa band-certify``, ``corwa certify``: every dict with a
  "verdict" key, named and counted as tools/bench_load.py compares them
  (``bench_load.report_entries``: "boxes" or band-certify's "bab_boxes"; a repeated name,
  as in the robot report's per-encoder lists, as name@PATH);
* the ``--out`` JSON of tools/bench_benchmark.py (its "rows") or a benchmark's
  expected.csv: one entry per instance, named "onnx,vnnlib";
* the JSON of tools/bench_load.py: one job per command (NAME) and "batch", from the pass
  that ``--pass`` names (default quiet);
* a collection written by ``collect`` (its jobs are taken as they are).

NAME (default: the file's stem, or its folder's name for report.json) names the job;
a bench_load JSON gives its own job names, prefixed with NAME/ where NAME is given.

``diff`` compares two collections (or two PATHs as ``collect`` reads them) job by job
(jobs of the same name; with one job on each side those two) and entry by entry: verdict
before and after, boxes before and after, and per job the entries only on one side, the
changed verdicts, the box totals over the entries present on both sides, and how many
needed more / fewer / the same boxes.  ``--markdown`` prints the tables as markdown
instead of the JSON.
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path
from typing import Dict, List, Optional

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_load import report_entries  # noqa: E402  (one reader of report.json verdicts)

_VERDICT_BOXES = re.compile(r"^(?P<verdict>\S+)(?: \((?P<boxes>\d+) boxes\))?$")


def _entry(name, verdict, boxes) -> dict:
    return {"name": str(name), "verdict": None if verdict is None else str(verdict),
            "boxes": None if boxes is None else int(boxes)}


def _from_verdict_string(name: str, s: Optional[str]) -> dict:
    """bench_load's "verdict (N boxes)" string back into an entry."""
    m = _VERDICT_BOXES.match(s or "")
    if not m:
        return _entry(name, s, None)
    return _entry(name, m["verdict"], m["boxes"])


def _from_expected_csv(path: Path) -> List[dict]:
    with path.open(newline="") as f:
        return [_entry(f"{r['onnx']},{r['vnnlib']}", r.get("result"), r.get("boxes") or None)
                for r in csv.DictReader(f)]


def _from_bench_load(obj: dict, which: str) -> Dict[str, List[dict]]:
    jobs: Dict[str, List[dict]] = {}
    if "batch" in obj:
        rows = obj["batch"]["rows"]
        jobs["batch"] = [_entry(r["instance"], r.get(which), r.get(f"{which}_boxes")) for r in rows]
    for name, c in obj.get("commands", {}).items():
        jobs[name] = [_from_verdict_string(r["query"], r.get(which)) for r in c["rows"]]
    return jobs


def read_source(path: str, which: str = "quiet") -> Dict[str, dict]:
    """The job(s) in one PATH (see the module doc) as {job name: {"source", "entries"}}."""
    p = Path(path)
    if p.is_dir():
        p = p / "report.json"
    if not p.is_file():
        raise SystemExit(f"bench_boxes: no such file: {p}")
    stem = p.parent.name if p.name == "report.json" else p.stem
    if p.suffix == ".csv":
        return {stem: {"source": str(p), "entries": _from_expected_csv(p)}}
    try:
        obj = json.loads(p.read_text())
    except ValueError as exc:
        raise SystemExit(f"bench_boxes: {p} is not JSON: {exc}")
    if isinstance(obj, dict) and obj.get("bench_boxes") == 1:
        return obj["jobs"]
    if isinstance(obj, dict) and "all_identical" in obj and ("commands" in obj or "batch" in obj):
        return {name: {"source": f"{p} ({which} pass)", "entries": e}
                for name, e in _from_bench_load(obj, which).items()}
    if isinstance(obj, dict) and isinstance(obj.get("rows"), list) and obj["rows"] \
            and "vnnlib" in obj["rows"][0] and "result" in obj["rows"][0]:
        return {stem: {"source": str(p), "entries": [_entry(f"{r['onnx']},{r['vnnlib']}", r["result"],
                                                            r.get("boxes")) for r in obj["rows"]]}}
    entries = [dict(_entry(k, e["verdict"], e["boxes"])) for k, e in report_entries(obj).items()]
    return {stem: {"source": str(p), "entries": entries}}


def collect(sources: List[str], which: str = "quiet") -> dict:
    jobs: Dict[str, dict] = {}
    for s in sources:
        name, path = s.split("=", 1) if "=" in s and not Path(s).exists() else (None, s)
        got = read_source(path, which)
        if name is not None:
            got = ({name: next(iter(got.values()))} if len(got) == 1
                   else {f"{name}/{k}": v for k, v in got.items()})
        for k, v in got.items():
            if k in jobs:
                raise SystemExit(f"bench_boxes: job {k!r} given twice (name them: NAME=PATH)")
            jobs[k] = v
    for v in jobs.values():
        v["summary"] = summarise(v["entries"])
    return {"bench_boxes": 1, "jobs": jobs}


def summarise(entries: List[dict]) -> dict:
    verdicts: Dict[str, int] = {}
    for e in entries:
        verdicts[str(e["verdict"])] = verdicts.get(str(e["verdict"]), 0) + 1
    counted = [e["boxes"] for e in entries if e["boxes"] is not None]
    return {"queries": len(entries), "verdicts": verdicts, "boxes": sum(counted),
            "with_box_count": len(counted)}


def diff_jobs(before: List[dict], after: List[dict]) -> dict:
    a = {e["name"]: e for e in before}
    b = {e["name"]: e for e in after}
    rows, changed, grew, shrank, same = [], [], 0, 0, 0
    tb = ta = 0
    for n in list(a) + [n for n in b if n not in a]:
        x, y = a.get(n), b.get(n)
        r = {"name": n, "verdict_before": x and x["verdict"], "verdict_after": y and y["verdict"],
             "boxes_before": x and x["boxes"], "boxes_after": y and y["boxes"], "delta": None}
        if x and y:
            if x["verdict"] != y["verdict"]:
                changed.append(n)
            if x["boxes"] is not None and y["boxes"] is not None:
                r["delta"] = y["boxes"] - x["boxes"]
                tb, ta = tb + x["boxes"], ta + y["boxes"]
                grew, shrank, same = grew + (r["delta"] > 0), shrank + (r["delta"] < 0), same + (r["delta"] == 0)
        rows.append(r)
    return {"before": summarise(before), "after": summarise(after),
            "common": sum(1 for n in a if n in b),
            "only_before": [n for n in a if n not in b], "only_after": [n for n in b if n not in a],
            "verdict_changed": changed,
            "boxes_common_before": tb, "boxes_common_after": ta,
            "grew": grew, "shrank": shrank, "same_boxes": same, "rows": rows}


def diff(before: dict, after: dict) -> dict:
    jb, ja = before["jobs"], after["jobs"]
    renamed = len(jb) == 1 and len(ja) == 1 and set(jb) != set(ja)
    if renamed:
        (kb, xb), (ka, xa) = next(iter(jb.items())), next(iter(ja.items()))
        pairs = [(f"{kb} -> {ka}", xb, xa)]
    else:
        pairs = [(k, jb[k], ja[k]) for k in jb if k in ja]
    out = {"jobs": {k: {"source_before": x["source"], "source_after": y["source"],
                        **diff_jobs(x["entries"], y["entries"])} for k, x, y in pairs}}
    out["unmatched_jobs"] = {"before": [] if renamed else [k for k in jb if k not in ja],
                             "after": [] if renamed else [k for k in ja if k not in jb]}
    return out


def _cell(v) -> str:
    return "-" if v is None else (f"{v:,}" if isinstance(v, int) else str(v))


def markdown(d: dict) -> str:
    parts = []
    for k, j in d["jobs"].items():
        parts.append(f"### {k}\n")
        parts.append(f"before: {j['source_before']}; after: {j['source_after']}\n")
        parts.append("| query | verdict before | verdict after | boxes before | boxes after | delta |")
        parts.append("|---|---|---|---:|---:|---:|")
        for r in j["rows"]:
            mark = " **(changed)**" if r["name"] in j["verdict_changed"] else ""
            delta = r["delta"]
            parts.append(f"| {r['name']} | {_cell(r['verdict_before'])} | {_cell(r['verdict_after'])}{mark} | "
                         f"{_cell(r['boxes_before'])} | {_cell(r['boxes_after'])} | "
                         f"{'-' if delta is None else f'{delta:+,}'} |")
        vb = ", ".join(f"{n} {v}" for v, n in sorted(j["before"]["verdicts"].items()))
        va = ", ".join(f"{n} {v}" for v, n in sorted(j["after"]["verdicts"].items()))
        parts.append("")
        parts.append(f"{j['before']['queries']} queries before ({vb}), {j['after']['queries']} after ({va}); "
                     f"{j['common']} on both sides, {len(j['verdict_changed'])} verdict(s) changed; "
                     f"boxes over those {j['common']}: {j['boxes_common_before']:,} before, "
                     f"{j['boxes_common_after']:,} after; {j['grew']} needed more boxes, {j['shrank']} fewer, "
                     f"{j['same_boxes']} the same"
                     + (f"; only before: {len(j['only_before'])}" if j["only_before"] else "")
                     + (f"; only after: {len(j['only_after'])}" if j["only_after"] else "") + ".\n")
    return "\n".join(parts)


def _load_side(arg: str, which: str) -> dict:
    return collect([arg], which)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="per-query {name, verdict, boxes} of one or more runs")
    c.add_argument("sources", nargs="+", metavar="[NAME=]PATH")
    c.add_argument("--pass", dest="which", choices=["quiet", "busy"], default="quiet",
                   help="which pass of a bench_load JSON (default quiet)")
    c.add_argument("--out", default=None, help="also write the JSON here")
    d = sub.add_parser("diff", help="compare two collections (or two PATHs) job by job")
    d.add_argument("before", metavar="BEFORE")
    d.add_argument("after", metavar="AFTER")
    d.add_argument("--pass", dest="which", choices=["quiet", "busy"], default="quiet",
                   help="which pass of a bench_load JSON (default quiet)")
    d.add_argument("--markdown", action="store_true", help="print markdown tables instead of JSON")
    d.add_argument("--out", default=None, help="also write the JSON here")
    a = ap.parse_args(argv)
    if a.cmd == "collect":
        out = collect(a.sources, a.which)
    else:
        out = diff(_load_side(a.before, a.which), _load_side(a.after, a.which))
    text = json.dumps(out, indent=1)
    if a.out:
        Path(a.out).write_text(text + "\n")
    print(markdown(out) if getattr(a, "markdown", False) else text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
