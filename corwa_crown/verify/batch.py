"""Resumable batch verification of a VNN-COMP ``instances.csv``.

Every finished instance is appended to the results CSV and flushed (fsync)
before the next result is taken, so a killed job loses at most the instances
in flight; re-running the same command skips rows already present.  A torn
last line (the process died mid-write) is cut off on resume.
"""
from __future__ import annotations

import csv
import io
import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Tuple

from .result import ERROR, VERDICTS
from .executor import JobFailed, make_executor

RESULT_COLUMNS = ["onnx", "vnnlib", "result", "time_s", "boxes", "certified_fraction",
                  "message", "counterexample_file"]


class InstancesError(ValueError):
    """An instances.csv that cannot be used at all (missing, empty, malformed)."""


@dataclass
class Instance:
    onnx: str        # as written in instances.csv (relative to the root)
    vnnlib: str
    timeout: float
    line: int        # 1-based line in instances.csv, for messages
    error: str = ""  # a malformed row: it becomes an ``error`` result, the job goes on

    @property
    def key(self) -> Tuple[str, str]:
        return (self.onnx, self.vnnlib)


def read_instances(path: Path, malformed: str = "error_row") -> List[Instance]:
    """Parse instances.csv rows ``onnx,vnnlib,timeout`` (no header, as in VNN-COMP).

    A malformed row (wrong column count, a timeout that is not a positive number)
    becomes an Instance with ``error`` set, so that the batch records an ``error``
    row for it and goes on (``malformed="raise"``: InstancesError instead).  An
    unusable file (missing, no rows) always raises.
    """
    path = Path(path)
    if not path.is_file():
        raise InstancesError(f"{path}: no such file")
    out: List[Instance] = []
    with open(path, newline="") as fh:
        for i, row in enumerate(csv.reader(fh), start=1):
            if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
                continue
            while row and not row[-1].strip():  # "a,b,60," has a trailing empty cell only
                row = row[:-1]
            cells = [c.strip() for c in row]
            # a malformed row is keyed by its line, so that it never shadows (or is
            # shadowed by) a valid row of the same files, also on resume
            onnx, bad_key = cells[0], f"<line {i}: malformed>"
            if len(cells) != 3:
                out.append(Instance(onnx, bad_key, 0.0, i,
                                    f"{path}:{i}: expected 3 columns 'onnx,vnnlib,timeout', "
                                    f"got {len(cells)}: {row!r}"))
                continue
            vnnlib = cells[1]
            try:
                timeout = float(cells[2])
            except ValueError:
                if i == 1:  # tolerate a header line
                    continue
                out.append(Instance(onnx, bad_key, 0.0, i,
                                    f"{path}:{i}: timeout {cells[2]!r} is not a number"))
                continue
            if not timeout > 0:
                out.append(Instance(onnx, bad_key, 0.0, i,
                                    f"{path}:{i}: timeout must be positive, got {cells[2]!r}"))
                continue
            out.append(Instance(onnx, vnnlib, timeout, i))
    if not out:
        raise InstancesError(f"{path}: no instances")
    bad = [inst for inst in out if inst.error]
    if bad and malformed == "raise":
        raise InstancesError(bad[0].error)
    return out


def load_done(results: Path) -> Dict[Tuple[str, str], dict]:
    """Rows already in the results file, by (onnx, vnnlib); repairs a torn last line."""
    results = Path(results)
    if not results.exists() or results.stat().st_size == 0:
        return {}
    raw = results.read_bytes()
    if not raw.endswith(b"\n"):
        # The writer died mid-row: drop the partial row so it is redone.
        raw = raw[: raw.rfind(b"\n") + 1]
        with open(results, "r+b") as fh:
            fh.truncate(len(raw))
    done = {}
    reader = csv.DictReader(io.StringIO(raw.decode()))
    for row in reader:
        if row.get("result") in VERDICTS and row.get("onnx") is not None:
            done[(row["onnx"], row["vnnlib"])] = row
    return done


def _worker_init(threads: int, options: Optional[dict] = None,
                 verify_options: Optional[dict] = None) -> None:
    """Per-process set-up: thread count and one Verifier that caches networks
    (options: BabConfig fields; verify_options: other VerifyConfig fields)."""
    import warnings
    import torch
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # torch.jit notices from auto_LiRPA
    torch.set_num_threads(threads)  # before anything is loaded
    global _VERIFIER
    from .api import Verifier, VerifyConfig
    from .bab import BabConfig
    from .preload import preload_heavy_modules
    preload_heavy_modules()  # here, where no instance's hard stop can cut an import short
    _VERIFIER = Verifier(VerifyConfig(bab=BabConfig(**(options or {})), threads=threads,
                                      **(verify_options or {})))


_VERIFIER = None


def run_instance(inst: Instance, root: str, cex_dir: Optional[str]) -> dict:
    """Verify one instance; never raises (errors become an ``error`` row)."""
    if inst.error:
        return {"onnx": inst.onnx, "vnnlib": inst.vnnlib, "result": ERROR, "time_s": "0.000",
                "boxes": 0, "certified_fraction": f"{0.0:.6f}", "message": inst.error[:500],
                "counterexample_file": ""}
    from .instance import verify_files
    global _VERIFIER
    if _VERIFIER is None:
        from .api import Verifier
        _VERIFIER = Verifier()
    onnx_path = os.path.join(root, inst.onnx)
    spec_path = os.path.join(root, inst.vnnlib)
    cex_file = None
    if cex_dir:
        stem = f"{Path(inst.onnx).stem}__{Path(inst.vnnlib).stem}.counterexample"
        cex_file = os.path.join(cex_dir, stem)
    # The result file's text travels back with the row and the driver writes it:
    # on a Ray cluster this worker may be on another machine.
    rec = verify_files(onnx_path, spec_path, inst.timeout, verifier=_VERIFIER)
    row = {"onnx": inst.onnx, "vnnlib": inst.vnnlib, "result": rec.verdict,
           "time_s": f"{rec.time_s:.3f}", "boxes": rec.boxes,
           "certified_fraction": f"{rec.certified_fraction:.6f}",
           "message": rec.message.replace("\n", " ")[:500],
           "counterexample_file": cex_file if (cex_file and rec.verdict == "sat") else ""}
    if cex_file:
        from .instance import format_result_file
        row[_RESULT_FILE] = (cex_file, format_result_file(rec))
    return row


_RESULT_FILE = "_result_file"  # (path, text) in a worker's row; popped by the driver


def _failed_row(inst: Instance, failed: JobFailed, cex_dir: Optional[str]) -> dict:
    """The ``error`` row of an instance whose worker kept dying (or that raised)."""
    row = {"onnx": inst.onnx, "vnnlib": inst.vnnlib, "result": ERROR, "time_s": "0.000", "boxes": 0,
           "certified_fraction": f"{0.0:.6f}", "message": failed.reason.replace("\n", " ")[:500],
           "counterexample_file": ""}
    if cex_dir:
        stem = f"{Path(inst.onnx).stem}__{Path(inst.vnnlib).stem}.counterexample"
        row[_RESULT_FILE] = (os.path.join(cex_dir, stem), ERROR + "\n")
    return row


def _write_text_atomic(path: str, text: str) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _star(args):
    return run_instance(*args)


def run_batch(instances_csv: Path, root: Path, results: Path, workers: int = 1,
              threads: Optional[int] = None, cex_dir: Optional[Path] = None,
              show_progress: bool = True, options: Optional[dict] = None,
              verify_options: Optional[dict] = None,
              backend: str = "process", address: Optional[str] = None) -> dict:
    """Run every instance not yet in ``results``; returns the summary of the whole file.

    options: BabConfig fields (branching, method, batch_size, ...) for every instance;
    verify_options: other VerifyConfig fields (probe_samples, ...).
    backend: "process" (local pool, ``workers`` processes) or "ray" (one task per
             instance on the cluster at ``address``; None starts a local Ray with
             ``workers`` CPUs); see verify/executor.py.  Only this process writes
             ``results`` and the result files.
    """
    from ..progress import progress_bar
    insts = read_instances(instances_csv)
    root = Path(root)
    results = Path(results)
    results.parent.mkdir(parents=True, exist_ok=True)
    if cex_dir is not None:
        Path(cex_dir).mkdir(parents=True, exist_ok=True)
    done = load_done(results)
    seen, todo = set(done), []
    for inst in insts:
        if inst.key not in seen:
            seen.add(inst.key)
            todo.append(inst)
    workers = max(1, int(workers))
    threads = threads or 1  # one per worker unless asked (see verify/threads.py)
    new_file = not results.exists() or results.stat().st_size == 0
    t0 = time.monotonic()
    cex_str = str(cex_dir) if cex_dir else None
    # Made before the results file is touched: a missing backend leaves nothing behind.
    ex = make_executor(backend, workers, address, init=_worker_init, initargs=(threads, options, verify_options),
                       threads=threads) if todo else None
    with open(results, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=RESULT_COLUMNS)
        if new_file:
            w.writeheader()
            fh.flush()
        args = [(inst, str(root), cex_str) for inst in todo]
        bar = progress_bar(total=len(todo), desc="instances", unit="inst", disable=not show_progress)
        it: Iterable = ex.imap_unordered(_star, args) if ex is not None else ()
        try:
            for idx, row in it:
                if isinstance(row, JobFailed):
                    row = _failed_row(todo[idx], row, cex_str)
                result_file = row.pop(_RESULT_FILE, None)
                if result_file is not None:
                    _write_text_atomic(*result_file)
                w.writerow(row)
                fh.flush()
                os.fsync(fh.fileno())
                bar.update(1)
                bar.set_postfix_str(f"{row['result']} {Path(row['onnx']).stem}")
        finally:
            bar.close()
            if ex is not None:
                ex.close()
    summary = summarize(results)
    summary["wall_s_this_run"] = round(time.monotonic() - t0, 3)
    summary["workers"], summary["threads_per_worker"] = workers, threads
    summary["backend"] = backend
    summary["skipped_already_done"] = len(insts) - len(todo)
    return summary


def summarize(results: Path) -> dict:
    """Counts per verdict, total and median time over the rows of a results CSV."""
    rows = list(load_done(results).values())
    counts = {v: 0 for v in VERDICTS}
    times = []
    for r in rows:
        counts[r["result"]] = counts.get(r["result"], 0) + 1
        try:
            times.append(float(r["time_s"]))
        except (TypeError, ValueError):
            pass
    return {"instances": len(rows), "counts": counts,
            "total_time_s": round(sum(times), 3),
            "median_time_s": round(statistics.median(times), 3) if times else None}
