"""``corwa batch instances.csv``: a resumable VNN-COMP batch job."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import register
from .verify_cmd import EXIT_ERROR, add_verify_options, bab_options


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("instances", help="VNN-COMP instances.csv (onnx,vnnlib,timeout per line)")
    p.add_argument("--root", default=None,
                   help="folder the csv's paths are relative to (default: the csv's folder)")
    p.add_argument("--results", default="results.csv",
                   help="results CSV, appended and flushed per instance; rows already there are "
                        "skipped, so re-running resumes (default results.csv)")
    p.add_argument("--workers", type=int, default=2,
                   help="worker processes, one instance each (default 2); with --backend ray and "
                        "no --address, the CPUs of the local Ray started for the run")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads per worker, set before anything is loaded (default 1; "
                        "more only help on an otherwise idle machine)")
    p.add_argument("--backend", choices=["process", "ray"], default="process",
                   help="process: a local process pool (default); ray: every instance a Ray task "
                        "(needs pip install 'corwa-crown[ray]'); this process alone writes the results")
    p.add_argument("--address", default=None,
                   help="with --backend ray: the cluster, 'auto' or HOST:PORT of a `ray start --head` "
                        "node (default: start a local Ray for this run)")
    p.add_argument("--cex-dir", default=None,
                   help="write each instance's VNN-COMP result file here (counterexamples for sat)")
    p.add_argument("--summary-json", default=None, help="also write the summary as JSON here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verify_options(p)


def _run(args) -> int:
    from ..verify.batch import InstancesError, run_batch
    from ..verify.executor import ExecutorError
    if args.address is not None and args.backend != "ray":
        print("error: --address needs --backend ray", file=sys.stderr)
        return EXIT_ERROR
    inst = Path(args.instances)
    root = Path(args.root) if args.root else inst.parent
    try:
        summary = run_batch(inst, root, Path(args.results), workers=args.workers,
                            threads=args.threads, cex_dir=args.cex_dir,
                            show_progress=not args.no_progress, options=bab_options(args),
                            verify_options={"probe_samples": args.probe_samples},
                            backend=args.backend, address=args.address)
    except (InstancesError, ExecutorError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    text = json.dumps(summary, indent=2)
    print(text)
    if args.summary_json:
        Path(args.summary_json).write_text(text + "\n")
    return 0


register("batch", "verify every instance of a VNN-COMP instances.csv (resumable)", _add, _run)
