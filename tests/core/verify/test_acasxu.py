"""A reduced ACAS Xu batch (VNN-COMP): both verdicts, zero wrong answers.

Ground truth is the consensus of five verifiers in shared/benchmarks/acasxu/expected.csv.
The full benchmark is run by tools/bench_acasxu.py.
"""
import csv
import os
from pathlib import Path

import numpy as np
import pytest

from corwa_crown.spec.ort import run_onnx
from corwa_crown.spec.vnnlib import read_vnnlib
from corwa_crown.verify.batch import run_batch

REPO = Path(__file__).resolve().parents[3]
CANDIDATES = [Path(os.environ["CORWA_SHARED"]) / "benchmarks" / "acasxu"] if os.environ.get("CORWA_SHARED") else []
CANDIDATES += [REPO.parent / "shared" / "benchmarks" / "acasxu", REPO / "shared" / "benchmarks" / "acasxu"]
ROOT = next((c for c in CANDIDATES if (c / "expected.csv").is_file()), None)

pytestmark = pytest.mark.skipif(
    ROOT is None, reason=f"ACAS Xu benchmark not found (looked in {[str(c) for c in CANDIDATES]})")

# A spread of properties; the verdicts come from expected.csv, not from here.
SUBSET = [
    ("1_1", 1), ("2_3", 1), ("3_1", 3), ("4_5", 4), ("4_5", 10),     # expected unsat
    ("2_1", 2), ("3_5", 2), ("5_3", 2), ("2_9", 8), ("1_7", 3),      # expected sat
]


def _expected():
    with open(ROOT / "expected.csv", newline="") as fh:
        return {(r["onnx"], r["vnnlib"]): r["expected"] for r in csv.DictReader(fh)}


def _parse_cex(text):
    vals = {}
    toks = text.replace("(", " ").replace(")", " ").split()[1:]
    for i in range(0, len(toks) - 1, 2):
        vals[toks[i]] = float(toks[i + 1])
    return vals


def test_reduced_acasxu_batch(tmp_path):
    exp = _expected()
    rows = [(f"onnx/ACASXU_run2a_{n}_batch_2000.onnx", f"vnnlib/prop_{p}.vnnlib") for n, p in SUBSET]
    verdicts = {exp[r] for r in rows}
    assert verdicts == {"sat", "unsat"}, "the subset must contain both verdicts"
    inst = tmp_path / "instances.csv"
    inst.write_text("".join(f"{a},{b},116\n" for a, b in rows))
    res = tmp_path / "results.csv"
    summary = run_batch(inst, ROOT, res, workers=2, cex_dir=tmp_path / "cex", show_progress=False)
    with open(res, newline="") as fh:
        got = {(r["onnx"], r["vnnlib"]): r for r in csv.DictReader(fh)}
    assert set(got) == set(rows)
    wrong = [(k, r["result"], exp[k]) for k, r in got.items()
             if r["result"] in ("sat", "unsat") and r["result"] != exp[k]]
    assert not wrong, wrong
    for k, r in got.items():
        assert r["result"] != "error", r["message"]
        if r["result"] == "sat":
            # the written counterexample violates the property when onnxruntime runs the file
            vals = _parse_cex(Path(r["counterexample_file"]).read_text())
            spec = read_vnnlib(ROOT / k[1])
            x = np.array([[vals[f"X_{i}"] for i in range(spec.n_in)]], dtype=np.float32)
            y = run_onnx(str(ROOT / k[0]), x)
            assert spec.is_violation(x.astype(np.float64), y)[0], (k, x, y)
    solved = sum(1 for k, r in got.items() if r["result"] == exp[k])
    print(f"reduced ACAS Xu: {solved}/{len(rows)} solved, summary {summary}")
