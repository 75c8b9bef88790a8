"""Certified learning for the platoon: train + verify the learned config, verify the
zeroed-weights copy (round 0 / ablation) from ONNX files, print a JSON summary.

usage: python tools/platoon_learned.py [--out DIR] [--config FILE] [--ablation-timeout S]
                                       [--ablation-only NAME,NAME]
Writes DIR/certificate (the certificate directory), DIR/zeroed (ONNX + VNN-LIB of the
zeroed queries) and DIR/learned_report.json.  Exit 0 iff every query of the learned
certificate is unsat, the side conditions pass and at least one zeroed query is refuted
with a counterexample onnxruntime confirms.  Times are wall-clock on this machine.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="output folder (default: a fresh temporary folder)")
    ap.add_argument("--config", default=None, help="default: configs/train_platoon_learned.yaml")
    ap.add_argument("--ablation-timeout", type=float, default=600.0,
                    help="wall-clock safety cap per zeroed query [s] (the verdicts come from the final box budget)")
    ap.add_argument("--ablation-only", default=None, help="comma-separated query names to verify zeroed")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args()
    t0 = time.monotonic()
    import torch

    torch.set_num_threads(1)
    from corwa_crown.scenarios.platoon.learned import run_learned

    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="corwa_learned_"))
    log = (lambda s: None) if a.quiet else (lambda s: print(f"[{time.monotonic() - t0:7.1f} s] {s}",
                                                              file=sys.stderr, flush=True))
    rep = run_learned(out, a.config, a.ablation_timeout,
                      a.ablation_only.split(",") if a.ablation_only else None, log=log)
    summary = {"out": str(out), "wall_s": round(time.monotonic() - t0, 1), "ok": rep["ok"],
               "all_unsat": rep["all_unsat"], "rounds": rep["rounds"], "final": rep["final"],
               "zeroed": {k: v["verdict"] for k, v in rep["zeroed"].items()},
               "zeroed_refuted_confirmed_by_onnxruntime": rep["zeroed_refuted_confirmed_by_onnxruntime"],
               "learned_weights_decide": rep["learned_weights_decide"],
               "times_s": {k: round(float(v), 1) for k, v in rep["times"].items()},
               "round_history": [{k: h.get(k) for k in ("round", "unsat", "total", "failed", "seconds")}
                                 for h in rep["history"]]}
    print(json.dumps(summary, indent=2))
    return 0 if (rep["ok"] and rep["learned_weights_decide"]) else 1


if __name__ == "__main__":
    sys.exit(main())
