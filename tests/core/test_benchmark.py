"""Benchmark generation: splits, standard-op ONNX rewrite, folders, shipped benchmark, crosscheck."""
from __future__ import annotations

import csv
import filecmp
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from corwa_crown.benchmark import (BenchmarkConfig, export_condition, generate, memory_sources,
                                                     read_expected_csv)
from corwa_crown.spec.onnx_export import export_onnx
from corwa_crown.spec.onnx_standard import (RELU_OPS, STANDARD_OPS, is_piecewise_linear, op_types,
                                            standardize_file)
from corwa_crown.spec.ort import run_onnx
from corwa_crown.spec.splits import centred_hole, grid_split, hole_split, widest_dims_counts

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "vnnlib" / "corwa_platoon"
SHIPPED_SEED = 0  # the README's command line; test_shipped_readme_states_seed checks it
# the shipped folder is built from the two learned, certified certificates it carries
# (configs/train_platoon_learned.yaml with tanh and with ReLU nets) and their round-0 nets
SHIPPED_ARGS = ["--cert", "vnnlib/corwa_platoon/certificates/tanh", "--cert", "vnnlib/corwa_platoon/certificates/relu",
                "--timeout", "120"]


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _csv_rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def _csv_dicts(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _marabou_importable() -> bool:
    try:
        from corwa_crown.verify.crosscheck import import_marabou
        import_marabou()
        return True
    except Exception:
        return False


# -- splits ------------------------------------------------------------------------------
def _in_any(x, boxes, tol=0.0):
    return np.any([np.all((x >= lo - tol) & (x <= hi + tol), axis=1) for lo, hi in boxes], axis=0)


def test_grid_split_tiles_the_box():
    lo, hi = np.array([0.0, 9.0, 13.5]), np.array([40.0, 21.0, 16.5])
    boxes = grid_split(lo, hi, [3, 2, 1])
    assert len(boxes) == 6
    vol = sum(np.prod(b - a) for a, b in boxes)
    assert vol == pytest.approx(np.prod(hi - lo), rel=1e-12)
    x = lo + (hi - lo) * np.random.default_rng(0).random((5000, 3))
    assert np.all(_in_any(x, boxes))
    # the outer faces are the original bounds bit for bit
    assert min(a[0] for a, _ in boxes) == lo[0] and max(b[0] for _, b in boxes) == hi[0]


def test_widest_dims_counts_and_errors():
    assert widest_dims_counts([0, 0, 0], [1, 5, 3], 4, n_dims=2) == [1, 4, 4]
    assert widest_dims_counts([0, 0], [1, 1], 3, n_dims=1) == [3, 1]  # tie: lowest index
    with pytest.raises(ValueError):
        grid_split([0, 0], [1, 1], [0, 1])
    with pytest.raises(ValueError):
        grid_split([1, 0], [0, 1], [1, 1])


def test_hole_split_covers_box_minus_hole():
    lo, hi = np.array([0.0, 9.0, -1.0]), np.array([40.0, 21.0, 1.0])
    hlo, hhi = centred_hole(lo, hi, [20.0, 15.0, 0.0], 0.1)
    boxes = hole_split(lo, hi, hlo, hhi)
    assert len(boxes) == 6
    vol = sum(np.prod(b - a) for a, b in boxes)
    assert vol == pytest.approx(np.prod(hi - lo) - np.prod(hhi - hlo), rel=1e-12)
    x = lo + (hi - lo) * np.random.default_rng(1).random((20000, 3))
    in_hole = np.all((x > hlo) & (x < hhi), axis=1)
    covered = _in_any(x, boxes)
    assert np.all(covered | in_hole) and not np.any(covered & in_hole)
    with pytest.raises(ValueError):
        hole_split(lo, hi, lo - 1, hhi)


# -- standard operators -------------------------------------------------------------------
class _Awkward(torch.nn.Module):
    """Uses every op the rewrite must remove: abs, sum, neg, slicing, x - c, c - x, x * vec."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 3)
        self.scale = torch.nn.Parameter(torch.tensor([0.5, -2.0, 3.0]), requires_grad=False)

    def forward(self, x):
        a = self.lin(x[:, 0:2]) * self.scale - 1.5
        b = (2.0 - x[:, 2:3]) + a.abs().sum(dim=1, keepdim=True)
        return torch.cat([-b, torch.relu(a[:, 1:2] - x[:, 1:2])], dim=1)


def test_standardize_removes_nonstandard_ops_exactly(tmp_path):
    torch.manual_seed(0)
    m = _Awkward()
    export_onnx(m, 3, tmp_path / "raw.onnx")
    raw_ops = set(op_types(tmp_path / "raw.onnx"))
    assert {"Abs", "ReduceSum", "Neg", "Slice", "Sub"} <= raw_ops  # the test exercises them
    standardize_file(tmp_path / "raw.onnx", tmp_path / "std.onnx")
    ops = set(op_types(tmp_path / "std.onnx"))
    assert ops <= set(RELU_OPS) and "Sub" not in ops and "Slice" not in ops
    assert is_piecewise_linear(tmp_path / "std.onnx")
    x = np.random.default_rng(0).uniform(-5, 5, (500, 3))
    with torch.no_grad():
        ref = m(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    got = run_onnx(str(tmp_path / "std.onnx"), x)
    assert np.max(np.abs(got - ref) / np.maximum(1, np.abs(ref))) <= 1e-5


def test_square_is_not_piecewise_linear(tmp_path):
    class Sq(torch.nn.Module):
        def forward(self, x):
            return x[:, 0:1] * x[:, 0:1] + x[:, 1:2]

    export_onnx(Sq(), 2, tmp_path / "raw.onnx")
    standardize_file(tmp_path / "raw.onnx", tmp_path / "std.onnx")
    assert set(op_types(tmp_path / "std.onnx")) <= set(STANDARD_OPS)
    assert not is_piecewise_linear(tmp_path / "std.onnx")


@pytest.mark.parametrize("flavour", ["relu", "tanh"])
def test_condition_export_ops_equality_and_bytes(tmp_path, flavour):
    from corwa_crown.certificate import build_conditions

    src = [s for s in memory_sources(3, "platoon") if s.label.startswith(flavour)][0]
    conds = {c.name: c for c in build_conditions(src.system, src.nets, src.certificate)}
    for name in ("barrier_2", "lyapunov_2", "domain_1"):
        c = conds[name]
        p1, p2 = tmp_path / f"{name}_a.onnx", tmp_path / f"{name}_b.onnx"
        fl = export_condition(c.module, c.n_in, p1, c.boxes)
        export_condition(c.module, c.n_in, p2, c.boxes)
        assert fl == flavour
        assert p1.read_bytes() == p2.read_bytes(), "export is not byte-stable"
        ops = set(op_types(p1))
        assert ops <= set(RELU_OPS if flavour == "relu" else STANDARD_OPS), ops
        import onnx
        onnx.checker.check_model(onnx.load(str(p1)), full_check=True)
        g = onnx.load(str(p1)).graph
        assert [i.name for i in g.input] == ["X"] and [o.name for o in g.output] == ["Y"]
        # onnxruntime vs torch on random points of a box twice the query box
        lo, hi = c.boxes[0]
        mid, half = 0.5 * (lo + hi), (hi - lo)
        x = mid + half * np.random.default_rng(5).uniform(-1, 1, (400, c.n_in))
        with torch.no_grad():
            ref = c.module(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
        got = run_onnx(str(p1), x)
        assert np.max(np.abs(got - ref) / np.maximum(1, np.abs(ref))) <= 1e-5


# -- folders ------------------------------------------------------------------------------
def test_generate_is_deterministic_and_well_formed(tmp_path):
    cfg = BenchmarkConfig(seed=7, kinds=["init_level", "goal"], verify=False)
    a = generate(tmp_path / "a", memory_sources(7, "platoon"), cfg)
    generate(tmp_path / "b", memory_sources(7, "platoon"), cfg)
    cmp = filecmp.dircmp(tmp_path / "a", tmp_path / "b")
    assert not cmp.diff_files and not cmp.left_only and not cmp.right_only
    for sub in ("onnx", "vnnlib"):
        files = sorted(os.listdir(tmp_path / "a" / sub))
        _, mism, errs = filecmp.cmpfiles(tmp_path / "a" / sub, tmp_path / "b" / sub, files, shallow=False)
        assert not mism and not errs
    rows = _csv_rows(tmp_path / "a" / "instances.csv")
    assert len(rows) == len(a) == 2 * 3 * (1 + 4)  # 2 flavours x 3 agents x (init_level + 4 goal boxes)
    for onnx_rel, vnn_rel, t in rows:
        assert (tmp_path / "a" / onnx_rel).is_file() and (tmp_path / "a" / vnn_rel).is_file()
        assert float(t) == 60.0
    assert not (tmp_path / "a" / "expected.csv").exists()
    # another seed gives other networks
    generate(tmp_path / "c", memory_sources(8, "platoon"), cfg)
    f = "onnx/relu_r0_init_level_1.onnx"
    assert (tmp_path / "a" / f).read_bytes() != (tmp_path / "c" / f).read_bytes()


def test_generate_with_split_and_verify(tmp_path):
    cfg = BenchmarkConfig(seed=0, kinds=["barrier_init"], agents=[0], split=2, timeout=30)
    insts = generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]), cfg)
    assert len(insts) == 4 and all("_p" in i.vnnlib for i in insts)
    exp = read_expected_csv(tmp_path / "expected.csv")
    assert len(exp) == 4
    for i in insts:
        r = exp[(i.onnx, i.vnnlib)]
        assert r["result"] in ("sat", "unsat", "unknown", "timeout") and float(r["time_s"]) > 0


def test_generate_with_hole(tmp_path):
    cfg = BenchmarkConfig(seed=0, kinds=["lyapunov"], agents=[0], hole=0.2, verify=False)
    insts = generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]), cfg)
    assert len(insts) == 6  # 2n boxes around the hole, n = 3 inputs
    from corwa_crown.spec.vnnlib import read_vnnlib
    cases = [read_vnnlib(tmp_path / i.vnnlib).cases[0] for i in insts]
    vols = [float(np.prod(c.upper - c.lower)) for c in cases]
    full = np.array([40.0, 12.0, 3.0])  # the lyapunov_1 box widths (s_1, v_1, v_0)
    assert sum(vols) == pytest.approx(np.prod(full) * (1 - 0.2 ** 3), rel=1e-9)


def _fake_certificate(d: Path, act: str = "relu") -> None:
    """A certificate directory as corwa_crown.certify writes it (nets untrained)."""
    from corwa_crown.certify import CertifyConfig, build_certificate_nets, certify_config_to_mapping
    from corwa_crown.systems.registry import make

    cfg = CertifyConfig(system_name="platoon")
    cfg.nets.act = act
    mapping = certify_config_to_mapping(cfg)
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(yaml.safe_dump({k: mapping[k] for k in ("system", "nets", "certificate")}))
    (d / "train.yaml").write_text(yaml.safe_dump({k: mapping[k] for k in ("train", "prior", "export")}))
    system = make(cfg.system_name, config=cfg.system)
    torch.manual_seed(123)
    nets = build_certificate_nets(system, cfg)
    torch.save(nets.state_dict(), d / "nets.pt")
    (d / "report.json").write_text(json.dumps({"ok": False, "all_unsat": False, "queries": []}))


def _corwa(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "corwa_crown.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_export_command_from_certificate_directory(tmp_path):
    _fake_certificate(tmp_path / "cert")
    r = _corwa("export", str(tmp_path / "cert"), "--out", str(tmp_path / "out"), "--kinds", "barrier_init",
               "--timeout", "30")
    assert r.returncode == 0, r.stderr
    rows = _csv_rows(tmp_path / "out" / "instances.csv")
    assert len(rows) == 6  # certified nets + round-0 nets, 3 agents each
    assert any(o.startswith("onnx/relu_cert_") for o, _, _ in rows) and any("relu_r0_" in o for o, _, _ in rows)
    exp = read_expected_csv(tmp_path / "out" / "expected.csv")
    assert set(exp) == {(o, v) for o, v, _ in rows}
    readme = (tmp_path / "out" / "README.md").read_text()
    assert "unsat" in readme and "violation" in readme and "opset 17" in readme


def test_export_command_errors(tmp_path):
    r = _corwa("export", str(tmp_path / "missing"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "missing" in r.stderr
    r = _corwa("export", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--memory" in r.stderr


def test_crosscheck_without_expected_or_marabou(tmp_path, monkeypatch):
    from corwa_crown.commands import REGISTRY
    from corwa_crown.verify import crosscheck as cc

    generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]), BenchmarkConfig(kinds=["init_level"], agents=[0],
                                                                            verify=False))
    run = REGISTRY["crosscheck"][2]
    ns = type("A", (), {"dir": str(tmp_path), "tool": "marabou", "timeout": 5.0, "limit": None, "json": None})
    if _marabou_importable():
        assert run(ns) == 2  # no expected.csv

    def missing():
        raise cc.MarabouUnavailable("maraboupy is not importable (test)")
    monkeypatch.setattr(cc, "import_marabou", missing)
    assert run(ns) == 2


@pytest.mark.skipif(not _marabou_importable(), reason="maraboupy is not importable (pip install maraboupy==2.0.0)")
def test_crosscheck_reports_a_disagreement(tmp_path):
    generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]),
             BenchmarkConfig(kinds=["barrier_init"], agents=[0], timeout=30))
    exp = _csv_dicts(tmp_path / "expected.csv")
    assert exp[0]["result"] == "unsat"
    r = _corwa("crosscheck", str(tmp_path), "--with", "marabou", "--timeout", "20")
    assert r.returncode == 0, r.stdout + r.stderr
    assert '"agree": 1' in r.stdout
    exp[0]["result"] = "sat"  # a deliberately wrong expectation must be reported, not dropped
    with open(tmp_path / "expected.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(exp[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(exp)
    r = _corwa("crosscheck", str(tmp_path), "--with", "marabou", "--timeout", "20")
    assert r.returncode == 1 and "DISAGREE" in r.stderr and '"disagree": 1' in r.stdout


# -- the shipped benchmark ---------------------------------------------------------------------
def test_shipped_readme_states_seed():
    text = (SHIPPED / "README.md").read_text()
    assert f"python -m corwa_crown.benchmark {SHIPPED_SEED} OUT {' '.join(SHIPPED_ARGS)}" in text


def test_shipped_benchmark_regenerates_byte_identically(tmp_path):
    out = tmp_path / "regen"
    r = subprocess.run([sys.executable, "-m", "corwa_crown.benchmark", str(SHIPPED_SEED), str(out),
                        *SHIPPED_ARGS, "--no-verify"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for rel in ("instances.csv", "abcrown.yaml"):
        assert (out / rel).read_bytes() == (SHIPPED / rel).read_bytes()
    # README: identical except the generation line that mentions --no-verify
    got = (out / "README.md").read_text().replace(" --no-verify", "")
    assert got == (SHIPPED / "README.md").read_text()
    for sub in ("onnx", "vnnlib"):
        a, b = sorted(os.listdir(out / sub)), sorted(os.listdir(SHIPPED / sub))
        assert a == b
        _, mism, errs = filecmp.cmpfiles(out / sub, SHIPPED / sub, a, shallow=False)
        assert not mism and not errs, mism[:5]


def test_shipped_benchmark_contents():
    rows = _csv_rows(SHIPPED / "instances.csv")
    assert 30 <= len(rows) <= 500
    exp = read_expected_csv(SHIPPED / "expected.csv")
    assert set(exp) == {(o, v) for o, v, _ in rows}
    verdicts = [r["result"] for r in exp.values()]
    assert "sat" in verdicts and "unsat" in verdicts
    assert all(v in ("sat", "unsat") for v in verdicts), "every shipped instance is solved"
    for o, v, t in rows:
        assert float(exp[(o, v)]["time_s"]) < float(t)
    relu = [o for o in {o for o, _, _ in rows} if is_piecewise_linear(SHIPPED / o)]
    assert relu and len(relu) < len({o for o, _, _ in rows})  # both flavours
    # the learned certificates are proven from their exported files box by box, and
    # their round-0 nets (the prior CEGIS starts from) have refuted boxes
    for flavour in ("tanh", "relu"):
        rep = json.loads((SHIPPED / "certificates" / flavour / "report.json").read_text())
        assert rep["all_unsat"] and rep["ok"]
        cert = [r["result"] for (o, _), r in exp.items() if o.startswith(f"onnx/{flavour}_cert_")]
        assert len(cert) >= 21 and set(cert) == {"unsat"}, flavour
        assert "sat" in {r["result"] for (o, _), r in exp.items() if o.startswith(f"onnx/{flavour}_r0_")}, flavour
    size = sum(f.stat().st_size for f in SHIPPED.rglob("*") if f.is_file())
    assert size < 5e6


@pytest.mark.slow
def test_shipped_benchmark_verdicts_reproduce():
    from corwa_crown.spec.vnnlib import read_vnnlib
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.batch import read_instances

    ver = Verifier(VerifyConfig(threads=1))
    exp = read_expected_csv(SHIPPED / "expected.csv")
    bad = []
    for inst in read_instances(SHIPPED / "instances.csv"):
        r = ver.verify(SHIPPED / inst.onnx, read_vnnlib(SHIPPED / inst.vnnlib), timeout=inst.timeout)
        if r.verdict != exp[(inst.onnx, inst.vnnlib)]["result"]:
            bad.append((inst.vnnlib, r.verdict, exp[(inst.onnx, inst.vnnlib)]["result"]))
    assert not bad


@pytest.mark.slow
@pytest.mark.skipif(not _marabou_importable(), reason="maraboupy is not importable (pip install maraboupy==2.0.0)")
def test_shipped_benchmark_agrees_with_marabou():
    from corwa_crown.verify.crosscheck import crosscheck, summary

    s = summary(crosscheck(SHIPPED, timeout=30))
    assert s["disagree"] == 0, s["disagreements"]
    assert s["agree"] >= 1


# α-β-CROWN configs: tests/test_abcrown_config.py


def test_exclude_leaves_out_named_conditions_and_says_so(tmp_path):
    cfg = BenchmarkConfig(kinds=["init_level"], agents=[0, 1], verify=False, exclude=["relu_r0:init_level_2"])
    insts = generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]), cfg)
    names = {i.condition for i in insts}
    assert names == {"init_level_1"}
    assert not (tmp_path / "onnx" / "relu_r0_init_level_2.onnx").exists()
    assert "left out: `relu_r0:init_level_2`" in (tmp_path / "README.md").read_text()


class _ConstBranch(torch.nn.Module):
    """An anchored net: f(x) - f(x*), where f(x*) is a constant subgraph."""

    def __init__(self) -> None:
        super().__init__()
        self.l1, self.l2 = torch.nn.Linear(2, 4), torch.nn.Linear(4, 1)
        self.register_buffer("anchor", torch.tensor([[0.3, -0.7]]))

    def f(self, x):
        return self.l2(torch.relu(self.l1(x)))

    def forward(self, x):
        return self.f(x) - self.f(self.anchor)


def test_standardize_folds_constant_subgraphs(tmp_path):
    import onnx
    torch.manual_seed(1)
    m = _ConstBranch()
    export_onnx(m, 2, tmp_path / "raw.onnx")
    standardize_file(tmp_path / "raw.onnx", tmp_path / "std.onnx")
    g = onnx.load(str(tmp_path / "std.onnx")).graph
    consts = {t.name for t in g.initializer}
    # no node computes from constants only (Marabou needs weights as initializers)
    assert all(not all(x in consts for x in n.input if x) for n in g.node if n.op_type != "Constant")
    x = np.random.default_rng(1).uniform(-2, 2, (300, 2))
    with torch.no_grad():
        ref = m(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    assert np.max(np.abs(run_onnx(str(tmp_path / "std.onnx"), x) - ref)) < 1e-5


def test_exclude_of_unknown_condition_is_an_error(tmp_path):
    cfg = BenchmarkConfig(kinds=["init_level"], agents=[0], verify=False, exclude=["relu_r0:no_such_query"])
    with pytest.raises(ValueError, match="no_such_query"):
        generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]), cfg)
