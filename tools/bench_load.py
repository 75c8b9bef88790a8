"""Do verdicts depend on machine load?  Run the same verification jobs once on the
machine as it is ("quiet") and once with every core busy (one CPU-burning process
per core, started and killed by this script), and print JSON: the verdicts side by
side, whether they are identical, and the times.

    python tools/bench_load.py [--benchmark DIR] [--max-boxes 20000] [--limit K]
        [--command NAME='rm -rf /tmp/d && corwa demo --out /tmp/d' --report NAME=/tmp/d/report.json] ...

(``corwa demo`` and ``corwa certify`` resume from the checkpoints in their --out folder:
a command that does not start from an empty folder lets the busy pass reuse the quiet
pass's training, so clear it first, as above.)

Jobs:
* batch: every instance of a VNN-COMP benchmark folder (default: the shipped
  vnnlib/corwa_platoon) through the Python API with a box budget
  (``BabConfig.max_boxes``) and one thread; the instance timeout becomes a safety cap
  (``--cap``, default 600 s).  A verdict is identical when verdict, search boxes,
  certified fraction and ``stopped_by`` all agree; a ``wall_cap`` stop is listed as
  load-dependent by definition.
* commands (optional, repeatable): a shell command and the report.json it writes;
  every dict in that JSON with a "verdict" key is one verdict, named by its "name"
  (else agent/condition, else its position; a name met again, as in the robot report's
  per-encoder lists, as name@PATH), with its box count ("boxes" or "bab_boxes") where the
  report gives one.  Whether those verdicts are
  load-independent depends on the budgets the command's pipeline uses.

The "quiet" pass runs on the machine as found (other jobs may be running: the load
averages before and after each pass are in the output).  Exit code 0 when every
compared verdict is identical, 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class Burners:
    """One ``while True: pass`` process per core while the context is open; always killed."""

    def __init__(self, n: int):
        self.n = n
        self.procs: List[subprocess.Popen] = []

    def __enter__(self):
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                      for _ in range(self.n)]
        time.sleep(0.5)  # let them reach full speed
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()
        self.procs = []
        return False


def _load() -> List[float]:
    return [round(x, 2) for x in os.getloadavg()]


# -- batch part -------------------------------------------------------------------
def run_batch_pass(root: Path, insts, max_boxes: Optional[int], cap: float, threads: int) -> dict:
    """Verify each instance with a fresh Verifier (nothing cached from the other pass)."""
    from corwa_crown.spec.vnnlib import read_vnnlib
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig
    ver = Verifier(VerifyConfig(bab=BabConfig(max_boxes=max_boxes), threads=threads))
    rows, t0, load0 = {}, time.monotonic(), _load()
    for inst in insts:
        key = f"{inst.onnx},{inst.vnnlib}"
        try:
            spec = read_vnnlib(root / inst.vnnlib)
            r = ver.verify(root / inst.onnx, spec, timeout=cap)
            rows[key] = {"verdict": r.verdict, "search_boxes": r.search_boxes, "boxes": r.boxes,
                         "certified_fraction": r.certified_fraction, "stopped_by": r.stopped_by,
                         "time_s": round(r.time_s, 3)}
        except Exception as exc:  # noqa: BLE001 - a bad instance is a row, not a crash
            rows[key] = {"verdict": "error", "message": str(exc)[:300], "time_s": None}
    return {"rows": rows, "wall_s": round(time.monotonic() - t0, 2),
            "loadavg_before": load0, "loadavg_after": _load()}


def compare_batch(quiet: dict, busy: dict) -> dict:
    fields = ("verdict", "search_boxes", "certified_fraction", "stopped_by")
    side, differ, wall_cap = [], [], []
    for key, q in quiet["rows"].items():
        b = busy["rows"].get(key, {})
        same = all(q.get(f) == b.get(f) for f in fields)
        side.append({"instance": key, "quiet": q.get("verdict"), "busy": b.get("verdict"),
                     "quiet_boxes": q.get("search_boxes"), "busy_boxes": b.get("search_boxes"),
                     "quiet_s": q.get("time_s"), "busy_s": b.get("time_s"), "identical": same})
        if not same:
            differ.append(key)
        if "wall_cap" in (q.get("stopped_by"), b.get("stopped_by")):
            wall_cap.append(key)
    counts = {}
    for r in quiet["rows"].values():
        counts[r["verdict"]] = counts.get(r["verdict"], 0) + 1
    return {"instances": len(side), "identical": not differ, "differing": differ,
            "stopped_by_wall_cap": wall_cap, "quiet_verdicts": counts,
            "quiet_wall_s": quiet["wall_s"], "busy_wall_s": busy["wall_s"],
            "quiet_loadavg": [quiet["loadavg_before"], quiet["loadavg_after"]],
            "busy_loadavg": [busy["loadavg_before"], busy["loadavg_after"]],
            "rows": side}


# -- command part -----------------------------------------------------------------
def report_entries(obj) -> Dict[str, dict]:
    """Every dict with a "verdict" key in a report.json, by name (see the module doc), as
    {"verdict": str, "boxes": int or None}; the box count is "boxes", or "bab_boxes" as
    band-certify's report names it.  A name met again (the robot report lists the same
    query names once per encoder variant and once more for the 16-robot team) is kept as
    ``name@PATH``, PATH the list or dict that holds it (``@PATH[i]`` if it repeats there too):
    every verdict of the report is compared, none is dropped for sharing a name."""
    out: Dict[str, dict] = {}

    def key_for(name: str, parent: str, path: str) -> str:
        for k in (name, f"{name}@{parent}", f"{name}@{path}"):
            if k not in out:
                return k
        i = 2
        while f"{name}@{path}#{i}" in out:
            i += 1
        return f"{name}@{path}#{i}"

    def walk(o, parent: str, path: str) -> None:
        if isinstance(o, dict):
            if isinstance(o.get("verdict"), str):
                name = o.get("name") or (f"agent{o['agent']}/{o['condition']}"
                                         if "agent" in o and "condition" in o else path or "root")
                nb = o.get("boxes", o.get("bab_boxes"))
                out[key_for(str(name), parent, path)] = {"verdict": o["verdict"],
                                                         "boxes": None if nb is None else int(nb)}
            for k, v in o.items():
                if isinstance(v, (dict, list)):
                    walk(v, f"{path}/{k}", f"{path}/{k}")
        elif isinstance(o, list):
            for i, v in enumerate(o):
                walk(v, path, f"{path}[{i}]")

    walk(obj, "", "")
    return out


def report_verdicts(obj) -> Dict[str, str]:
    """:func:`report_entries` as strings: "verdict", or "verdict (N boxes)" where the dict
    has a box count (identical verdicts that needed different numbers of boxes would still
    show that the search depends on load)."""
    return {k: e["verdict"] if e["boxes"] is None else f"{e['verdict']} ({e['boxes']} boxes)"
            for k, e in report_entries(obj).items()}


def run_command_pass(cmd: str, report: str, limit_s: float) -> dict:
    rp = Path(report)
    if rp.exists():
        rp.unlink()  # never read a report left by an earlier run
    t0, load0 = time.monotonic(), _load()
    try:
        p = subprocess.run(cmd, shell=True, cwd=ROOT, capture_output=True, text=True, timeout=limit_s)
        rc, tail = p.returncode, (p.stdout + p.stderr)[-1500:]
    except subprocess.TimeoutExpired:
        rc, tail = None, f"killed after {limit_s} s"
    verdicts = {}
    if rp.is_file():
        try:
            verdicts = report_verdicts(json.loads(rp.read_text()))
        except ValueError as exc:
            tail += f"\nreport {rp} is not JSON: {exc}"
    return {"rc": rc, "wall_s": round(time.monotonic() - t0, 2), "verdicts": verdicts,
            "loadavg_before": load0, "loadavg_after": _load(), "output_tail": tail if rc else ""}


def compare_command(quiet: dict, busy: dict) -> dict:
    names = sorted(set(quiet["verdicts"]) | set(busy["verdicts"]))
    side = [{"query": n, "quiet": quiet["verdicts"].get(n), "busy": busy["verdicts"].get(n)}
            for n in names]
    same = bool(names) and all(s["quiet"] == s["busy"] for s in side)
    return {"identical": same, "queries": len(names), "quiet_rc": quiet["rc"], "busy_rc": busy["rc"],
            "quiet_wall_s": quiet["wall_s"], "busy_wall_s": busy["wall_s"],
            "quiet_loadavg": [quiet["loadavg_before"], quiet["loadavg_after"]],
            "busy_loadavg": [busy["loadavg_before"], busy["loadavg_after"]],
            "quiet_output_tail": quiet["output_tail"], "busy_output_tail": busy["output_tail"],
            "differing": [s for s in side if s["quiet"] != s["busy"]], "rows": side}


def _pairs(items: List[str], what: str) -> Dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"bench_load: {what} {it!r} must be NAME=VALUE")
        k, v = it.split("=", 1)
        out[k.strip()] = v
    return out


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--benchmark", default=str(ROOT / "vnnlib" / "corwa_platoon"),
                   help="VNN-COMP folder with instances.csv (default: the shipped corwa_platoon)")
    p.add_argument("--no-batch", action="store_true", help="skip the benchmark part")
    p.add_argument("--max-boxes", type=int, default=20000,
                   help="box budget per instance (default 20000)")
    p.add_argument("--cap", type=float, default=600.0,
                   help="wall-clock safety cap per instance, seconds (default 600)")
    p.add_argument("--limit", type=int, default=None, help="only the first K instances")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--command", action="append", default=[], metavar="NAME=CMD",
                   help="a shell command to run in both passes (repeatable)")
    p.add_argument("--report", action="append", default=[], metavar="NAME=PATH",
                   help="the report.json that command NAME writes (its verdicts are compared)")
    p.add_argument("--command-limit", type=float, default=7200.0,
                   help="seconds before a command is killed (default 7200)")
    p.add_argument("--busy-procs", type=int, default=None,
                   help="CPU burners in the busy pass (default: one per core)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    a = p.parse_args(argv)

    cmds, reports = _pairs(a.command, "--command"), _pairs(a.report, "--report")
    missing = sorted(set(cmds) - set(reports))
    if missing:
        raise SystemExit(f"bench_load: no --report NAME=PATH for command(s) {missing}")
    ncores = os.cpu_count() or 1
    n_busy = a.busy_procs if a.busy_procs is not None else ncores

    import torch
    torch.set_num_threads(a.threads)
    out = {"machine": {"cpus": ncores, "python": platform.python_version(), "torch": torch.__version__,
                       "busy_procs": n_busy},
           "settings": {"max_boxes": a.max_boxes, "cap_s": a.cap, "threads": a.threads}}
    ok = True
    if not a.no_batch:
        from corwa_crown.verify.batch import read_instances
        root = Path(a.benchmark)
        insts = read_instances(root / "instances.csv")[: a.limit]
        quiet = run_batch_pass(root, insts, a.max_boxes, a.cap, a.threads)
        with Burners(n_busy):
            busy = run_batch_pass(root, insts, a.max_boxes, a.cap, a.threads)
        out["batch"] = {"benchmark": str(root), **compare_batch(quiet, busy)}
        ok &= out["batch"]["identical"]
    out["commands"] = {}
    for name, cmd in cmds.items():
        quiet = run_command_pass(cmd, reports[name], a.command_limit)
        with Burners(n_busy):
            busy = run_command_pass(cmd, reports[name], a.command_limit)
        out["commands"][name] = {"command": cmd, "report": reports[name], **compare_command(quiet, busy)}
        ok &= out["commands"][name]["identical"]
    out["all_identical"] = bool(ok)
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
