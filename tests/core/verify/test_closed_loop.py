"""The 6-D closed-loop Lyapunov example (tools/examples/closed_loop_6d): the exported graphs
contain the closed-loop operators and load; torch, onnxruntime and our converter agree;
CROWN and quadratic-head bounds lie below dense samples; the known-sat variants, and the
ablations of the learned Lyapunov network (LQR V, psi zeroed), are refuted with
counterexamples onnxruntime reproduces; unsat queries are certified within a box budget,
the plain graph only with the quadratic head.
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[3]
EXAMPLE = REPO / "tools" / "examples" / "closed_loop_6d"
sys.path.insert(0, str(EXAMPLE))
import build as cl_build  # noqa: E402
from quadrotor import GRAM_SLACK, ClosedLoopCondition, Controller, Plant, gram_gap, lqr, v_value  # noqa: E402

from corwa_crown.spec.onnx_load import load_onnx  # noqa: E402
from corwa_crown.spec.ort import run_onnx  # noqa: E402
from corwa_crown.spec.vnnlib import read_vnnlib  # noqa: E402

ONNX_FILES = ("closed_loop.onnx", "closed_loop_difference.onnx", "closed_loop_plain.onnx",
              "closed_loop_sat.onnx", "closed_loop_net.onnx", "closed_loop_net_lqr.onnx",
              "closed_loop_net_nopsi.onnx")
FORM_FILES = {"reference": "closed_loop.onnx", "difference": "closed_loop_difference.onnx",
              "plain": "closed_loop_plain.onnx"}


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("closed_loop_6d")
    assert cl_build.main(["--out", str(d)]) == 0
    return d


def _torch_condition(d: Path, form: str, gain: float = 1.0) -> ClosedLoopCondition:
    saved = torch.load(d / "nets.pt")
    net = Controller()
    net.load_state_dict(saved["controller"])
    plant = Plant()
    _, p = lqr(plant)
    return ClosedLoopCondition(plant, net, p, cl_build.KAPPA, controller_gain=gain, form=form).eval()


def _uniform(lo, hi, n, seed) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return lo + (hi - lo) * rng.uniform(size=(n, len(lo)))


def test_graphs_contain_the_operators_and_load(example):
    import onnx

    for f in ONNX_FILES:
        ops = {n.op_type for n in onnx.load(str(example / f)).graph.node}
        assert set(cl_build.REQUIRED_OPS) <= ops, (f, sorted(ops))
        m = load_onnx(example / f)  # compares with onnxruntime itself (float32 and float64)
        assert (m.n_in, m.n_out) == (6, 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_onnxruntime_and_converter_agree(example, dtype):
    box = np.asarray(cl_build.TRAIN_BOX)
    x = _uniform(-box, box, 2000, seed=1)
    for form, f in FORM_FILES.items():
        ref = run_onnx(example / f, x)[:, 0]
        conv = load_onnx(example / f, dtype=dtype)
        tor = _torch_condition(example, form).to(dtype)
        with torch.no_grad():
            xt = torch.as_tensor(x, dtype=dtype)
            yc = conv(xt)[:, 0].double().numpy()
            yt = tor(xt)[:, 0].double().numpy()
        scale = 1.0 + np.abs(ref).max()
        tol = 2e-5 if dtype == torch.float32 else 1e-5  # ort runs the float32 file
        assert np.abs(yc - ref).max() <= tol * scale, form
        assert np.abs(yt - ref).max() <= tol * scale, form
        if dtype == torch.float64:
            # the file holds scalar constants (m g, dt, kappa) in float32, the module in float64
            assert np.abs(yc - yt).max() <= 1e-6 * scale, form


def test_the_three_forms_are_one_function(example):
    """The forms differ only in how the condition is written (quadrotor.py), up to the
    float32 rounding of their designed weights; and reference <= plain exactly for the
    stored weights (gram_gap <= 0), so a proof of the reference file covers the plain one."""
    box = np.asarray(cl_build.TRAIN_BOX)
    x = torch.as_tensor(_uniform(-box, box, 5000, seed=2))
    with torch.no_grad():
        ys = {form: _torch_condition(example, form).double()(x)[:, 0] for form in FORM_FILES}
    _, p = lqr(Plant())
    v = torch.as_tensor(v_value(p, x.numpy()))
    scale = 1 + float(ys["plain"].abs().max())
    # the reference form gives up GRAM_SLACK x V(s) on purpose (quadrotor.py)
    assert bool(torch.all((ys["reference"] - ys["plain"]).abs() <= (GRAM_SLACK + 1e-6) * v + 1e-6))
    assert bool(torch.all((ys["difference"] - ys["plain"]).abs() <= 1e-6 * (1 + v)))
    assert bool(torch.all(ys["reference"] <= ys["plain"] + 1e-12 * scale))
    assert gram_gap(_torch_condition(example, "reference"), _torch_condition(example, "plain")) <= 0


def _sub_boxes(seed: int = 3):
    """Sub-boxes of the verified region: a few widths, centres on and off the shell."""
    rng = np.random.default_rng(seed)
    roa = np.asarray(cl_build.TRAIN_BOX) * cl_build.ROA_SCALE
    out = [(-roa, roa)]
    for w in (0.5, 0.2, 0.05):
        for _ in range(2):
            c = rng.uniform(-1, 1, 6) * roa * (1 - w)
            out.append((c - w * roa, c + w * roa))
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("form", ["reference", "plain"])
def test_crown_bounds_lie_below_samples(example, dtype, form):
    from corwa_crown.verify.lirpa_adapter import CrownBounder

    m64 = load_onnx(example / FORM_FILES[form], check=False, dtype=torch.float64)
    bounder = CrownBounder(load_onnx(example / FORM_FILES[form], check=False, dtype=dtype), 6,
                           dtype=dtype)
    boxes = _sub_boxes()
    lo = torch.as_tensor(np.stack([b[0] for b in boxes]), dtype=dtype)
    hi = torch.as_tensor(np.stack([b[1] for b in boxes]), dtype=dtype)
    for method in ("crown", "ibp"):
        lb = bounder.bound(lo, hi, method=method).lower[:, 0].double()
        for k, (blo, bhi) in enumerate(boxes):
            x = _uniform(blo, bhi, 100_000, seed=10 + k)
            corners = np.where(np.random.default_rng(k).integers(0, 2, (64, 6)) > 0, bhi, blo)
            with torch.no_grad():
                y = m64(torch.as_tensor(np.concatenate([x, corners])))[:, 0]
            ymin = float(y.min())
            # no outward rounding in auto_LiRPA: float32 bounds may exceed by rounding only
            slack = (1e-5 if dtype == torch.float32 else 1e-10) * (1 + abs(ymin))
            assert float(lb[k]) <= ymin + slack, (method, k, float(lb[k]), ymin)


def _cases(spec, keep):
    return dataclasses.replace(spec, cases=[spec.cases[k] for k in keep])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["closed_loop_plain.onnx", "closed_loop_net.onnx"])
def test_quad_head_bounds_lie_below_samples(example, dtype, name):
    from corwa_crown.verify.lirpa_adapter import CrownBounder

    m64 = load_onnx(example / name, check=False, dtype=torch.float64)
    bounder = CrownBounder(load_onnx(example / name, check=False, dtype=dtype), 6, dtype=dtype)
    head, why = bounder.quad_head()
    assert head is not None, why
    boxes = _sub_boxes()
    lo = torch.as_tensor(np.stack([b[0] for b in boxes]), dtype=dtype)
    hi = torch.as_tensor(np.stack([b[1] for b in boxes]), dtype=dtype)
    lb = bounder.quad_bound(lo, hi).lower[:, 0]
    for k, (blo, bhi) in enumerate(boxes):
        x = _uniform(blo, bhi, 100_000, seed=20 + k)
        with torch.no_grad():
            ymin = float(m64(torch.as_tensor(x))[:, 0].min())
        slack = (1e-5 if dtype == torch.float32 else 0.0) * (1 + abs(ymin))
        assert float(lb[k]) <= ymin + slack, (k, float(lb[k]), ymin)


@pytest.mark.parametrize("onnx_name,query", [("closed_loop_sat.onnx", "weak.vnnlib"),
                                             ("closed_loop.onnx", "beyond.vnnlib"),
                                             ("closed_loop_net_lqr.onnx", "roa_net.vnnlib"),
                                             ("closed_loop_net_nopsi.onnx", "roa_net.vnnlib")])
def test_known_sat_variants_are_refuted_not_certified(example, onnx_name, query):
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    spec = read_vnnlib(example / query)
    r = Verifier(VerifyConfig(bab=BabConfig(max_boxes=20_000), threads=1)).verify(
        example / onnx_name, spec, timeout=120)
    assert r.verdict == "sat" and r.counterexamples, r.summary()
    for cex in r.counterexamples:
        x = np.asarray(cex.x, dtype=np.float64).reshape(1, 6)
        y = run_onnx(example / onnx_name, x)[0, 0]
        assert y <= 1e-6, y
        assert any(np.all(x[0] >= c.lower - 1e-9) and np.all(x[0] <= c.upper + 1e-9)
                   for c in spec.cases)


def test_unsat_query_certified_within_budget(example):
    """Four of the twelve shell boxes of roa_small: vz or omega outside the inner box and
    the coordinates before them inside (cases 8-11).  Measured: 1,434 search boxes; plain
    CROWN on the plain form of the same condition certified 3.9 % of them within this
    budget (test_plain_graph_needs_the_quadratic_head)."""
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    spec = _cases(read_vnnlib(example / "roa_small.vnnlib"), range(8, 12))
    r = Verifier(VerifyConfig(bab=BabConfig(branching="widest", max_boxes=30_000), threads=1)).verify(
        example / "closed_loop.onnx", spec, timeout=600)
    assert r.verdict == "unsat", r.summary()


def test_plain_graph_needs_the_quadratic_head(example):
    """The same four shell boxes on the plain graph (V(s), V(s') squared separately).
    Measured: 432 search boxes with the quadratic head; plain CROWN 25 % certified after
    200,000."""
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    spec = _cases(read_vnnlib(example / "roa_small.vnnlib"), range(8, 12))
    for quad, budget, want in ((True, 5_000, "unsat"), (False, 5_000, "unknown")):
        r = Verifier(VerifyConfig(bab=BabConfig(branching="widest", max_boxes=budget, quad_head=quad),
                                  probe_samples=4096, threads=1)).verify(
            example / "closed_loop_plain.onnx", spec, timeout=600)
        assert r.verdict == want, (quad, r.summary())


def test_learned_lyapunov_network_query_certified(example):
    """Four of the twelve shell boxes of roa_net (cases 8-11) for the learned V at
    kappa_net: measured 4,280 search boxes.  The LQR V and the learned V with psi zeroed
    are refuted on the same boxes (test_known_sat_variants_are_refuted_not_certified)."""
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    spec = _cases(read_vnnlib(example / "roa_net.vnnlib"), range(8, 12))
    r = Verifier(VerifyConfig(bab=BabConfig(max_boxes=40_000), probe_samples=4096, threads=1)).verify(
        example / "closed_loop_net.onnx", spec, timeout=600)
    assert r.verdict == "unsat", r.summary()
    assert r.settings["quad_head"]["certified"] > 0


@pytest.mark.slow
def test_full_roa_query_certified_within_budget(example):
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    """The acceptance query: about 152k search boxes with mixed splits (README of the example)."""
    cfg = BabConfig(branching="mixed", batch_size=8192, max_boxes=250_000)
    r = Verifier(VerifyConfig(bab=cfg, threads=1)).verify(
        example / "closed_loop.onnx", read_vnnlib(example / "roa.vnnlib"), timeout=3600)
    assert r.verdict == "unsat", r.summary()


@pytest.mark.slow
def test_full_roa_net_query_certified_within_budget(example):
    """The learned Lyapunov network on the whole roa_net query: measured 131,134 search
    boxes (default search options)."""
    from corwa_crown.verify.api import Verifier, VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    r = Verifier(VerifyConfig(bab=BabConfig(max_boxes=200_000), threads=1)).verify(
        example / "closed_loop_net.onnx", read_vnnlib(example / "roa_net.vnnlib"), timeout=3600)
    assert r.verdict == "unsat", r.summary()
