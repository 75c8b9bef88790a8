"""`corwa verify` / `corwa batch` end to end on small generated instances: verdicts,
result files, bad input (one error row each, the job goes on) and resume after kill -9."""
import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from corwa_crown import Spec, export_onnx, write_vnnlib
from corwa_crown.spec.ort import run_onnx
from corwa_crown.verify.batch import InstancesError, load_done, read_instances

REPO = Path(__file__).resolve().parents[3]


def _corwa(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "corwa_crown.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def _net(seed, n_in=3, width=16, act=torch.nn.ReLU, n_out=1):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(n_in, width), act(), torch.nn.Linear(width, width),
                               act(), torch.nn.Linear(width, n_out))


def _shifted(net, lo, hi, margin):
    """Shift the output bias so that the sampled minimum of output 0 equals ``margin``."""
    x = torch.as_tensor(lo) + torch.rand(100_000, len(lo), dtype=torch.float64) * torch.as_tensor(hi - lo)
    with torch.no_grad():
        m = net.double()(x)[:, 0].min().item()
        net.float()
        net[-1].bias[0] += float(margin - m)
    return net


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    lo, hi = -np.ones(3), np.ones(3)
    export_onnx(_shifted(_net(0), lo, hi, 0.1), 3, d / "safe.onnx")
    export_onnx(_shifted(_net(1), lo, hi, -0.05), 3, d / "unsafe.onnx")
    write_vnnlib(Spec.all_nonnegative(lo, hi, 1), d / "pos.vnnlib")
    # bad inputs
    (d / "unbalanced.vnnlib").write_text("(declare-const X_0 Real)\n(assert (<= X_0 1.0)\n")
    (d / "undeclared.vnnlib").write_text(
        "(declare-const X_0 Real)\n(declare-const X_1 Real)\n(declare-const X_2 Real)\n"
        "(declare-const Y_0 Real)\n(assert (<= X_7 1.0))\n")
    write_vnnlib(Spec.all_nonnegative(-np.ones(2), np.ones(2), 1), d / "two_inputs.vnnlib")
    (d / "lohi.vnnlib").write_text(
        "(declare-const X_0 Real)\n(declare-const X_1 Real)\n(declare-const X_2 Real)\n"
        "(declare-const Y_0 Real)\n(assert (>= X_0 1.0))\n(assert (<= X_0 -1.0))\n"
        "(assert (>= X_1 0.0))\n(assert (<= X_1 1.0))\n(assert (>= X_2 0.0))\n(assert (<= X_2 1.0))\n"
        "(assert (<= Y_0 0.0))\n")
    _onnx_graph(d / "erf.onnx", "Erf", np.ones((3, 1), np.float32))
    _onnx_graph(d / "nan.onnx", "MatMul", np.array([[np.nan], [1.0], [1.0]], np.float32))
    return d


def _onnx_graph(path, op, w):
    X = helper.make_tensor_value_info("X", TensorProto.FLOAT, [None, 3])
    Y = helper.make_tensor_value_info("Y", TensorProto.FLOAT, [None, 1])
    W = helper.make_tensor("W", TensorProto.FLOAT, list(w.shape), w.flatten().tolist())
    if op == "Erf":
        nodes = [helper.make_node("MatMul", ["X", "W"], ["h"]), helper.make_node("Erf", ["h"], ["Y"])]
    else:
        nodes = [helper.make_node("MatMul", ["X", "W"], ["Y"])]
    g = helper.make_graph(nodes, "g", [X], [Y], initializer=[W])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))


def _parse_cex(text):
    vals = {}
    for tok in text.replace("(", " ").replace(")", " ").split("\n")[1:]:
        parts = tok.split()
        for i in range(0, len(parts) - 1, 2):
            vals[parts[i]] = float(parts[i + 1])
    return vals


def test_verify_cli_unsat_and_sat(bench, tmp_path):
    r = _corwa("verify", str(bench / "safe.onnx"), str(bench / "pos.vnnlib"), "--timeout", "60",
               "--result-file", str(tmp_path / "a.txt"), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a.txt").read_text().splitlines()[0] == "unsat"
    assert r.stdout.startswith("unsat")
    r = _corwa("verify", str(bench / "unsafe.onnx"), str(bench / "pos.vnnlib"), "--timeout", "60",
               "--result-file", str(tmp_path / "b.txt"), "--no-progress")
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "b.txt").read_text()
    assert text.splitlines()[0] == "sat"
    vals = _parse_cex(text)
    x = np.array([[vals[f"X_{i}"] for i in range(3)]], dtype=np.float32)
    assert np.all(x >= -1) and np.all(x <= 1)
    y = run_onnx(str(bench / "unsafe.onnx"), x)
    assert y[0, 0] <= 0.0  # the written counterexample really violates in onnxruntime
    assert abs(y[0, 0] - vals["Y_0"]) < 1e-6


@pytest.mark.parametrize("onnx_name,vnn,needle", [
    ("safe.onnx", "unbalanced.vnnlib", "unbalanced.vnnlib"),
    ("safe.onnx", "undeclared.vnnlib", "X_7"),
    ("safe.onnx", "two_inputs.vnnlib", "input"),
    ("safe.onnx", "lohi.vnnlib", "X_0"),
    ("safe.onnx", "missing.vnnlib", "missing.vnnlib"),
    ("missing.onnx", "pos.vnnlib", "missing.onnx"),
    ("erf.onnx", "pos.vnnlib", "Erf"),
    ("nan.onnx", "pos.vnnlib", "W"),
])
def test_verify_cli_bad_input(bench, tmp_path, onnx_name, vnn, needle):
    out = tmp_path / "r.txt"
    r = _corwa("verify", str(bench / onnx_name), str(bench / vnn), "--timeout", "20",
               "--result-file", str(out), "--no-progress")
    assert r.returncode != 0
    assert needle.lower() in r.stderr.lower(), r.stderr
    assert out.read_text().splitlines()[0] == "error"


def test_empty_and_malformed_instances(tmp_path):
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(InstancesError, match="no instances"):
        read_instances(tmp_path / "empty.csv")
    (tmp_path / "bad.csv").write_text("a.onnx,b.vnnlib,ten\na.onnx,b.vnnlib,ten\n")
    # line 1 reads as a header; line 2 becomes an error instance (an error row in a batch)
    (inst,) = read_instances(tmp_path / "bad.csv")
    assert inst.line == 2 and "bad.csv:2" in inst.error and "'ten' is not a number" in inst.error
    with pytest.raises(InstancesError, match=r"bad.csv:2"):
        read_instances(tmp_path / "bad.csv", malformed="raise")
    r = _corwa("batch", str(tmp_path / "empty.csv"), "--results", str(tmp_path / "r.csv"))
    assert r.returncode != 0 and "no instances" in r.stderr


def test_batch_records_errors_and_goes_on(bench, tmp_path):
    rows = [("safe.onnx", "pos.vnnlib"), ("erf.onnx", "pos.vnnlib"), ("safe.onnx", "unbalanced.vnnlib"),
            ("missing.onnx", "pos.vnnlib"), ("unsafe.onnx", "pos.vnnlib")]
    inst = tmp_path / "instances.csv"
    inst.write_text("".join(f"{a},{b},30\n" for a, b in rows))
    res = tmp_path / "results.csv"
    r = _corwa("batch", str(inst), "--root", str(bench), "--results", str(res), "--workers", "1",
               "--no-progress", "--cex-dir", str(tmp_path / "cex"))
    assert r.returncode == 0, r.stderr
    done = load_done(res)
    assert [done[k]["result"] for k in rows] == ["unsat", "error", "error", "error", "sat"]
    assert "Erf" in done[rows[1]]["message"]
    cex_file = done[rows[4]]["counterexample_file"]
    assert cex_file and Path(cex_file).read_text().startswith("sat\n((X_0 ")
    # a second run does nothing and keeps every row
    r2 = _corwa("batch", str(inst), "--root", str(bench), "--results", str(res), "--workers", "1", "--no-progress")
    assert r2.returncode == 0
    with open(res) as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)


def test_malformed_csv_rows_become_error_rows(bench, tmp_path):
    """Wrong column counts and bad timeouts: one error row each (naming the line), the
    valid rows, even of the same files, are still verified."""
    inst = tmp_path / "instances.csv"
    inst.write_text("safe.onnx,pos.vnnlib\n"             # 2 columns
                    "safe.onnx,pos.vnnlib,30,extra\n"    # 4 columns
                    "unsafe.onnx,pos.vnnlib,-1\n"        # timeout not positive
                    "safe.onnx,pos.vnnlib,30,\n"         # a trailing empty cell is fine
                    "unsafe.onnx,pos.vnnlib,30\n")
    res = tmp_path / "results.csv"
    r = _corwa("batch", str(inst), "--root", str(bench), "--results", str(res), "--workers", "1", "--no-progress")
    assert r.returncode == 0, r.stderr
    with open(res) as fh:
        rows = {(row["onnx"], row["vnnlib"]): row for row in csv.DictReader(fh)}
    assert len(rows) == 5
    errs = {k[1]: v["message"] for k, v in rows.items() if v["result"] == "error"}
    assert set(errs) == {"<line 1: malformed>", "<line 2: malformed>", "<line 3: malformed>"}
    assert "instances.csv:1: expected 3 columns" in errs["<line 1: malformed>"] and "got 2" in errs["<line 1: malformed>"]
    assert "got 4" in errs["<line 2: malformed>"]
    assert "instances.csv:3: timeout must be positive" in errs["<line 3: malformed>"]
    assert rows[("safe.onnx", "pos.vnnlib")]["result"] == "unsat"
    assert rows[("unsafe.onnx", "pos.vnnlib")]["result"] == "sat"
    # resume: nothing is redone
    r2 = _corwa("batch", str(inst), "--root", str(bench), "--results", str(res), "--workers", "1", "--no-progress")
    assert r2.returncode == 0 and len(res.read_text().splitlines()) == 6


def test_logs_get_lines_not_carriage_returns(bench, tmp_path):
    """Progress output to a file (not a terminal): whole lines only; no DeprecationWarning."""
    inst = tmp_path / "instances.csv"
    inst.write_text("safe.onnx,pos.vnnlib,30\nunsafe.onnx,pos.vnnlib,30\n")
    log = tmp_path / "batch.log"
    with open(log, "wb") as fh:
        r = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--root", str(bench),
                            "--results", str(tmp_path / "r.csv"), "--workers", "1"],
                           cwd=REPO, stdout=fh, stderr=subprocess.STDOUT, timeout=300)
    data = log.read_bytes()
    assert r.returncode == 0, data[-2000:]
    assert b"\r" not in data
    assert b"instances: 2/2 inst (100.0%)" in data   # the closing progress line
    assert b"DeprecationWarning" not in data
    v = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "verify", str(bench / "safe.onnx"),
                        str(bench / "pos.vnnlib"), "--timeout", "30"], cwd=REPO, capture_output=True, timeout=300)
    assert v.returncode == 0
    assert b"\r" not in v.stdout + v.stderr and b"DeprecationWarning" not in v.stdout + v.stderr
    assert b"certified volume: 1/1 (100.0%)" in v.stderr


def test_batch_resumes_after_kill(bench, tmp_path):
    """kill -9 mid-job, re-run: every instance exactly once, earlier rows untouched."""
    lo, hi = -np.ones(5), np.ones(5)
    names = []
    for s in range(6):
        # tanh nets with a tiny sampled margin: they run to their (short) timeout
        export_onnx(_shifted(_net(10 + s, 5, 48, torch.nn.Tanh), lo, hi, 1e-4), 5, tmp_path / f"h{s}.onnx")
        names.append(f"h{s}.onnx")
    write_vnnlib(Spec.all_nonnegative(lo, hi, 1), tmp_path / "p5.vnnlib")
    inst = tmp_path / "instances.csv"
    inst.write_text("".join(f"{n},p5.vnnlib,1.5\n" for n in names))
    res = tmp_path / "results.csv"
    cmd = [sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--root", str(tmp_path),
           "--results", str(res), "--workers", "1", "--no-progress"]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        if res.exists() and len(load_done(res)) >= 2:
            break
        time.sleep(0.1)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    first = load_done(res)
    assert 2 <= len(first) < len(names), "the job should have been killed mid-way"
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    with open(res) as fh:
        rows = list(csv.DictReader(fh))
    keys = [(row["onnx"], row["vnnlib"]) for row in rows]
    assert sorted(keys) == sorted((n, "p5.vnnlib") for n in names)  # each exactly once
    for k, row in first.items():  # rows written before the kill are unchanged
        assert dict(row) == next(r_ for r_ in rows if (r_["onnx"], r_["vnnlib"]) == k)


def test_torn_last_line_is_repaired(tmp_path):
    res = tmp_path / "results.csv"
    res.write_text("onnx,vnnlib,result,time_s,boxes,certified_fraction,message,counterexample_file\n"
                   "a.onnx,p.vnnlib,unsat,1.0,3,1.0,,\nb.onnx,p.vnnlib,sa")
    done = load_done(res)
    assert list(done) == [("a.onnx", "p.vnnlib")]
    assert res.read_text().endswith("1.0,,\n")
