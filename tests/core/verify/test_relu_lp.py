"""The LP finisher (verify/relu_lp.py, BabConfig.lp_depth) and CrownBounder.relu_chain.

Checked: the chain read from the graph is the model (and non-chains are refused with the
reason); the weak-duality bound is below the LP optimum for any multipliers; LP bounds
lie below dense float64 samples of the case objective on random ReLU nets with several
terms, and are nearly exact where no ReLU is unstable; a violated box is never
certified; in branch-and-bound the LP certifies what CROWN cannot at the same depth,
its cost is charged to the budget, and a model that is no ReLU chain runs the plain
search and says why."""
import numpy as np
import pytest
import torch

from corwa_crown.spec import Case, Spec, Term
from corwa_crown.verify.api import VerifyConfig, verify
from corwa_crown.verify.bab import BabConfig
from corwa_crown.verify.lirpa_adapter import CrownBounder
from corwa_crown.verify.objective import CaseRows
from corwa_crown.verify.relu_lp import ReluChainLP, safe_dual_bound

torch.set_num_threads(1)


def _relu_net(n_in, width, depth, n_out, seed):
    g = torch.Generator().manual_seed(seed)
    layers, d = [], n_in
    for _ in range(depth):
        lin = torch.nn.Linear(d, width).double()
        with torch.no_grad():
            lin.weight.copy_(torch.randn(width, d, generator=g, dtype=torch.float64) / d ** 0.5)
            lin.bias.copy_(0.2 * torch.randn(width, generator=g, dtype=torch.float64))
        layers += [lin, torch.nn.ReLU()]
        d = width
    out = torch.nn.Linear(d, n_out).double()
    with torch.no_grad():
        out.weight.copy_(torch.randn(n_out, d, generator=g, dtype=torch.float64) / d ** 0.5)
        out.bias.copy_(0.1 * torch.randn(n_out, generator=g, dtype=torch.float64))
    layers.append(out)
    return torch.nn.Sequential(*layers).eval()


class Normalised(torch.nn.Module):
    """(x - mean) / std, then a ReLU net: the affine steps must fold into the first layer."""

    def __init__(self, net, n):
        super().__init__()
        self.net = net
        self.mean = torch.linspace(-0.3, 0.4, n, dtype=torch.float64)
        self.std = torch.linspace(0.5, 2.0, n, dtype=torch.float64)

    def forward(self, x):
        return self.net((x - self.mean) / self.std)


class DividedBy(torch.nn.Module):
    """2 / (a x + 5): a Div node whose denominator is the input (not affine)."""

    def __init__(self):
        super().__init__()
        self.a = torch.nn.Linear(2, 2).double()
        self.two = torch.tensor([2.0, 2.0], dtype=torch.float64)

    def forward(self, x):
        return torch.div(self.two, self.a(x) + 5.0)


class Skip(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.a = torch.nn.Linear(2, 2).double()

    def forward(self, x):
        return torch.relu(self.a(x)) + x


def _chain_forward(layers, x):
    h = x
    for k, (W, b) in enumerate(layers):
        h = h @ W.T + b
        if k < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


def test_relu_chain_is_the_model():
    net = Normalised(_relu_net(3, 12, 3, 2, seed=1), 3)
    chain, why = CrownBounder(net, 3, dtype=torch.float64).relu_chain()
    assert chain is not None, why
    assert [W.shape for W, _ in chain] == [(12, 3), (12, 12), (12, 12), (2, 12)]
    x = np.random.default_rng(0).uniform(-3, 3, (500, 3))
    with torch.no_grad():
        want = net(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(_chain_forward(chain, x), want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("model,n,word", [
    (torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.Tanh(), torch.nn.Linear(4, 1)), 2, "Tanh"),
    (Skip(), 2, "chain step"),
    (DividedBy(), 2, "not affine"),
])
def test_relu_chain_refuses_other_graphs(model, n, word):
    chain, why = CrownBounder(model.double(), n, dtype=torch.float64).relu_chain()
    assert chain is None and word in why


def test_dual_bound_is_below_the_optimum_for_any_multipliers():
    # min x0 + x1  s.t.  x0 >= 1, x1 >= 2 - x0 (i.e. -x0 <= -1, -x0 - x1 <= -2), box [-5, 5]^2
    c = np.array([1.0, 1.0])
    A = np.array([[-1.0, 0.0], [-1.0, -1.0]])
    b = np.array([-1.0, -2.0])
    lb, ub = np.full(2, -5.0), np.full(2, 5.0)
    none = np.zeros((0, 2))
    assert safe_dual_bound(c, A, b, none, np.zeros(0), lb, ub, np.array([0.0, 1.0]), np.zeros(0)) \
        == pytest.approx(2.0, abs=1e-9)
    rng = np.random.default_rng(0)
    for _ in range(200):
        lam = rng.uniform(0, 3, 2)
        assert safe_dual_bound(c, A, b, none, np.zeros(0), lb, ub, lam, np.zeros(0)) <= 2.0


def _lp_for(net, n, C, d, tor, n_terms):
    chain, why = CrownBounder(net, n, dtype=torch.float64).relu_chain()
    assert chain is not None, why
    return ReluChainLP(chain, C, d, tor, n_terms)


def _objective(net, x, C, d, tor, n_terms):
    with torch.no_grad():
        y = net(torch.as_tensor(x)).numpy()
    m = y @ C.T - d
    return np.min(np.stack([m[:, tor == t].max(axis=1) for t in range(n_terms)], axis=1), axis=1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lp_bound_below_dense_samples(seed):
    n, n_out = 3, 3
    net = _relu_net(n, 16, 3, n_out, seed=seed)
    rng = np.random.default_rng(seed)
    C = rng.normal(size=(4, n_out))
    d = rng.normal(scale=0.1, size=4)
    tor = np.array([0, 0, 1, 1])
    lp = _lp_for(net, n, C, d, tor, 2)
    gaps = []
    for w in [0.01, 0.05, 0.2, 0.5, 1.0]:
        for _ in range(4):
            c = rng.uniform(-1, 1, n)
            lo, hi = c - w, c + w
            x = lo + rng.random((20000, n)) * (hi - lo)
            corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(n, -1).T
            f = _objective(net, np.concatenate([x, corners]), C, d, tor, 2)
            res = lp.bound(lo, hi)
            assert res.value <= f.min() + 1e-12, (w, res.value, f.min())
            # per term too
            gaps.append(f.min() - res.value)
    assert np.isfinite(gaps).all()


def test_lp_bound_is_exact_without_unstable_relus():
    """Where every ReLU is stable the net is affine on the box, y = G x + g, and the LP must
    return min over the box of max_j y_j, computed here by a separate 3-variable LP."""
    from scipy.optimize import linprog
    n = 3
    net = _relu_net(n, 16, 3, 2, seed=5)
    C, d, tor = np.array([[1.0, 0.0], [0.0, 1.0]]), np.zeros(2), np.array([0, 0])
    lp = _lp_for(net, n, C, d, tor, 1)
    rng = np.random.default_rng(1)
    seen = 0
    for _ in range(40):
        c = rng.uniform(-1, 1, n)
        lo, hi = c - 1e-3, c + 1e-3
        res = lp.bound(lo, hi)
        if res.unstable:
            continue
        seen += 1
        xc = torch.as_tensor(c)
        G = torch.autograd.functional.jacobian(lambda v: net(v.unsqueeze(0))[0], xc).numpy()
        with torch.no_grad():
            g = net(xc.unsqueeze(0))[0].numpy() - G @ c
        ref = linprog(np.r_[np.zeros(n), 1.0], A_ub=np.c_[G, -np.ones(2)], b_ub=-g,
                      bounds=[*zip(lo, hi), (None, None)], method="highs")
        assert res.value <= ref.fun + 1e-9
        assert ref.fun - res.value <= 1e-8
    assert seen >= 20


def _two_rows_net(shift):
    """y = (x0 - 0.3 + 0.1 - shift, -x0 + 0.3 + 0.1 - shift) through ReLUs that stay active
    on [-1, 1]^2: max(y) >= 0.1 - shift everywhere, least at x0 = 0.3 (not a bisection
    point); each row's own bound on a box around x0 = 0.3 wider than 0.2 is < 0."""
    l1 = torch.nn.Linear(2, 2).double()
    l2 = torch.nn.Linear(2, 2).double()
    with torch.no_grad():
        l1.weight.copy_(torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64))
        l1.bias.copy_(torch.tensor([2.0 - 0.3, 2.0 + 0.3], dtype=torch.float64))
        l2.weight.copy_(torch.eye(2, dtype=torch.float64))
        l2.bias.fill_(-1.9 - shift)
    return torch.nn.Sequential(l1, torch.nn.ReLU(), l2).eval()


def _two_rows_spec():
    # violation: y0 <= 0 and y1 <= 0
    return Spec(2, 2, [Case(-np.ones(2), np.ones(2), [Term(np.eye(2), np.zeros(2))])])


def test_violated_box_is_never_certified():
    net = _two_rows_net(shift=0.101)      # both rows -0.001 at x0 = 0.3
    case = _two_rows_spec().cases[0]
    r = CaseRows.from_case(case)
    lp = _lp_for(net, 2, r.C, r.d, r.term_of_row, r.n_terms)
    for w in [1.0, 0.1, 1e-3, 1e-6]:
        assert lp.bound(np.array([0.3 - w, -0.5]), np.array([0.3 + w, 0.5])).value <= -0.001 + 1e-12
    res = verify(net, _two_rows_spec(), timeout=60,
                 config=VerifyConfig(bab=BabConfig(lp_depth=0, max_boxes=5000), probe_samples=64))
    assert res.verdict == "sat"


def test_bab_lp_certifies_what_crown_cannot_at_the_root():
    net = _two_rows_net(shift=0.0)
    cfg = VerifyConfig(bab=BabConfig(lp_depth=0, lp_cost=20, max_boxes=5000), probe_samples=64)
    res = verify(net, _two_rows_spec(), timeout=60, config=cfg)
    assert res.verdict == "unsat"
    assert res.settings["lp_finisher"]["certified"] == 1
    assert res.search_boxes == 1 + 20          # the root box and one LP
    plain = verify(net, _two_rows_spec(), timeout=60,
                   config=VerifyConfig(bab=BabConfig(lp_depth=None, max_boxes=5000), probe_samples=64))
    assert plain.verdict == "unsat" and "lp_finisher" not in plain.settings
    assert plain.search_boxes > 4
    # deeper threshold: CROWN splits first, then the LP takes the boxes at that depth
    deep = verify(net, _two_rows_spec(), timeout=60,
                  config=VerifyConfig(bab=BabConfig(lp_depth=2, max_boxes=5000), probe_samples=64))
    assert deep.verdict == "unsat" and deep.settings["lp_finisher"]["certified"] >= 1


def test_bab_lp_respects_the_budget():
    net = _two_rows_net(shift=0.0)
    # room for the root box but not for an LP (cost 50) and a split: no LP is run
    res = verify(net, _two_rows_spec(), timeout=60,
                 config=VerifyConfig(bab=BabConfig(lp_depth=0, lp_cost=50, max_boxes=40),
                                     probe_samples=64))
    assert res.settings["lp_finisher"]["boxes"] == 0
    assert res.search_boxes <= 40


def test_bab_without_a_chain_says_why_and_runs_plain():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1)).double()
    x = torch.rand(20000, 2, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        fmin = float(net(x).min())
    # violation: y0 <= fmin - 0.002 (none: the search must split, then certify)
    spec = Spec(2, 1, [Case(-np.ones(2), np.ones(2), [Term(np.eye(1), np.array([fmin - 0.002]))])])
    with_lp = verify(net, spec, timeout=60, config=VerifyConfig(bab=BabConfig(lp_depth=0), probe_samples=64))
    plain = verify(net, spec, timeout=60, config=VerifyConfig(bab=BabConfig(lp_depth=None), probe_samples=64))
    assert plain.search_boxes > 1
    assert with_lp.verdict == plain.verdict == "unsat" and with_lp.boxes == plain.boxes
    note = with_lp.settings["lp_finisher"]["note"]
    assert "not a ReLU chain" in note and "Tanh" in note


# --- ACAS Xu (the shared VNN-COMP benchmark) ------------------------------------------------
import os  # noqa: E402
from pathlib import Path  # noqa: E402

_REPO = Path(__file__).resolve().parents[3]
_CAND = [Path(os.environ["CORWA_SHARED"]) / "benchmarks" / "acasxu"] if os.environ.get("CORWA_SHARED") else []
_CAND += [_REPO.parent / "shared" / "benchmarks" / "acasxu", _REPO / "shared" / "benchmarks" / "acasxu"]
_ACAS = next((c for c in _CAND if (c / "expected.csv").is_file()), None)
_needs_acas = pytest.mark.skipif(_ACAS is None, reason=f"ACAS Xu benchmark not found in {[str(c) for c in _CAND]}")


def _acas(net="3_3"):
    from corwa_crown.spec.onnx_load import load_onnx
    from corwa_crown.spec.vnnlib import read_vnnlib
    path = _ACAS / "onnx" / f"ACASXU_run2a_{net}_batch_2000.onnx"
    model = load_onnx(str(path), check=False, dtype=torch.float64)
    spec = read_vnnlib(str(_ACAS / "vnnlib" / "prop_2.vnnlib"), n_in=5, n_out=5)
    return path, model, spec


@_needs_acas
def test_acas_chain_matches_onnxruntime():
    from corwa_crown.spec.ort import run_onnx
    path, model, spec = _acas()
    chain, why = CrownBounder(model, 5, dtype=torch.float64).relu_chain()
    assert chain is not None, why
    case = spec.cases[0]
    x = case.lower + np.random.default_rng(0).random((256, 5)) * (case.upper - case.lower)
    y = run_onnx(str(path), x.astype(np.float32))
    np.testing.assert_allclose(_chain_forward(chain, x.astype(np.float32).astype(np.float64)), y,
                               rtol=1e-4, atol=1e-4)


@_needs_acas
def test_acas_lp_bounds_below_dense_samples():
    """Boxes on the strip around X_1 = 0 where prop_2's margin is small (the boxes the LP
    finisher gets), float64 samples of the case objective against the LP bound."""
    path, model, spec = _acas()
    case = spec.cases[0]
    r = CaseRows.from_case(case)
    lp = _lp_for(model, 5, r.C, r.d, r.term_of_row, r.n_terms)
    rng = np.random.default_rng(3)
    w = (case.upper - case.lower) / np.array([16, 512, 64, 4, 4])
    proven = 0
    for _ in range(30):
        c = case.lower + w / 2 + rng.random(5) * (case.upper - case.lower - w)
        c[1] = rng.uniform(-0.01, 0.01)
        lo, hi = c - w / 2, c + w / 2
        res = lp.bound(lo, hi)
        x = lo + rng.random((4000, 5)) * (hi - lo)
        f = _objective(model, x, r.C, r.d, r.term_of_row, r.n_terms)
        assert res.value <= f.min() + 1e-12
        proven += res.value > 0
    assert proven >= 1     # the strip is where the LP is meant to help


@pytest.mark.slow
@_needs_acas
def test_acas_3_3_prop_2_is_proven_with_the_lp_finisher():
    path, _, spec = _acas()
    res = verify(str(path), spec, timeout=900,
                 config=VerifyConfig(bab=BabConfig(max_boxes=600_000), probe_samples=16384, threads=1))
    assert res.verdict == "unsat"
    assert res.settings["lp_finisher"]["certified"] > 0


def test_command_line_defaults_are_the_config_defaults():
    import argparse
    from corwa_crown.commands.verify_cmd import add_verify_options, bab_options
    p = argparse.ArgumentParser()
    add_verify_options(p)
    opts = bab_options(p.parse_args([]))
    assert (opts["lp_depth"], opts["lp_cost"]) == (BabConfig().lp_depth, BabConfig().lp_cost)
    assert bab_options(p.parse_args(["--lp-depth", "off"]))["lp_depth"] is None
    with pytest.raises(SystemExit):
        p.parse_args(["--lp-depth", "-1"])


def test_an_lp_that_raises_certifies_nothing_and_is_reported(monkeypatch):
    def broken(self, lo, hi):
        raise ValueError("no LP today")
    monkeypatch.setattr(ReluChainLP, "bound", broken)
    net = _two_rows_net(shift=0.0)
    res = verify(net, _two_rows_spec(), timeout=60,
                 config=VerifyConfig(bab=BabConfig(lp_depth=0, max_boxes=5000), probe_samples=64))
    assert res.verdict == "unsat"                       # CROWN splitting still proves it
    lp = res.settings["lp_finisher"]
    assert lp["certified"] == 0 and lp["boxes"] > 0 and "no LP today" in lp["note"]


def _milp_min(layers, pre, lo, hi, R, rb):
    """Exact min over [lo, hi] of max_j (R_j h_last + rb_j) for the ReLU chain (big-M MILP on the
    given pre-activation bounds, HiGHS through scipy): an independent reference for the LP."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    n0 = len(lo)
    sizes = [W.shape[0] for W, _ in layers[:-1]]
    nv = n0 + 3 * sum(sizes) + 1          # x | per layer: z, a, delta | t
    off, cols = n0, []
    for n in sizes:
        cols.append((np.arange(off, off + n), np.arange(off + n, off + 2 * n),
                     np.arange(off + 2 * n, off + 3 * n)))
        off += 3 * n
    t = nv - 1
    A, lb_r, ub_r = [], [], []
    vlb, vub = np.zeros(nv), np.zeros(nv)
    vlb[:n0], vub[:n0] = lo, hi
    integ = np.zeros(nv)
    prev = np.arange(n0)
    for (W, b), (l, u), (z, a, dl) in zip(layers[:-1], pre, cols):
        n = W.shape[0]
        vlb[z], vub[z] = l, u
        vlb[a], vub[a] = 0.0, np.maximum(u, 0.0)
        vlb[dl], vub[dl] = 0.0, 1.0
        integ[dl] = 1
        for i in range(n):
            row = np.zeros(nv); row[z[i]] = 1.0; row[prev] = -W[i]
            A.append(row); lb_r.append(b[i]); ub_r.append(b[i])          # z = W a_prev + b
            row = np.zeros(nv); row[a[i]] = 1.0; row[z[i]] = -1.0
            A.append(row); lb_r.append(0.0); ub_r.append(np.inf)         # a >= z
            row = np.zeros(nv); row[a[i]] = 1.0; row[z[i]] = -1.0; row[dl[i]] = -l[i]
            A.append(row); lb_r.append(-np.inf); ub_r.append(-l[i])      # a <= z - l (1 - d)
            row = np.zeros(nv); row[a[i]] = 1.0; row[dl[i]] = -max(u[i], 0.0)
            A.append(row); lb_r.append(-np.inf); ub_r.append(0.0)        # a <= u d
        prev = a
    for j in range(R.shape[0]):
        row = np.zeros(nv); row[t] = 1.0; row[prev] = -R[j]
        A.append(row); lb_r.append(rb[j]); ub_r.append(np.inf)           # t >= row j
    vlb[t], vub[t] = -1e3, 1e3
    c = np.zeros(nv); c[t] = 1.0
    res = milp(c, constraints=LinearConstraint(np.array(A), lb_r, ub_r), integrality=integ,
               bounds=Bounds(vlb, vub))
    assert res.status == 0, res.message
    return res.fun


@_needs_acas
def test_acas_lp_bounds_below_exact_milp_minima():
    """On small strip boxes, the LP bound is <= the exact minimum (MILP), and close to it."""
    _, model, spec = _acas()
    case = spec.cases[0]
    r = CaseRows.from_case(case)
    lp = _lp_for(model, 5, r.C, r.d, r.term_of_row, r.n_terms)
    layers = list(zip(lp.W, lp.b))
    rng = np.random.default_rng(7)
    w = (case.upper - case.lower) / np.array([8, 256, 32, 2, 2])
    gaps = []
    for _ in range(4):      # 16-31 unstable ReLUs each; the LP lies 0.003-0.065 below the minima
        c = case.lower + w / 2 + rng.random(5) * (case.upper - case.lower - w)
        c[1] = rng.uniform(-0.003, 0.003)
        lo, hi = c - w / 2, c + w / 2
        res = lp.bound(lo, hi)
        exact = _milp_min(layers, lp.preactivation_bounds(lo, hi), lo, hi, lp.rowW, lp.rowb)
        assert res.value <= exact + 1e-9, (res.value, exact)
        gaps.append(exact - res.value)
    assert min(gaps) < 0.05        # the LP is a useful bound there, not just a sound one
