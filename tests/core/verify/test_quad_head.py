"""The quadratic head (verify/quad_head.py, CrownBounder.quad_bound, BabConfig.quad_head).

Checked: heads are found where the output is affine in products of two perturbed tensors
(squares, products of different tensors, with linear leaves beside them) and refused,
with the reason, elsewhere; the bound lies below dense float64 samples on random models
and boxes, in float64 and float32; on an exactly quadratic model it equals the box
minimum; a violated box is never certified and verify says sat; in branch-and-bound it
certifies a Lyapunov-type decrease query that plain CROWN cannot within the same budget,
its cost is charged to the budget, and a graph without a head runs the plain search."""
import numpy as np
import pytest
import torch

from corwa_crown.spec import Case, Spec, Term
from corwa_crown.verify.api import VerifyConfig, verify
from corwa_crown.verify.bab import BabConfig
from corwa_crown.verify.lirpa_adapter import CrownBounder

torch.set_num_threads(1)


def _lin(n_in, n_out, g, scale=1.0, bias=0.2):
    lin = torch.nn.Linear(n_in, n_out).double()
    with torch.no_grad():
        lin.weight.copy_(scale * torch.randn(n_out, n_in, generator=g, dtype=torch.float64) / n_in ** 0.5)
        lin.bias.copy_(bias * torch.randn(n_out, generator=g, dtype=torch.float64))
    return lin


class Decrease(torch.nn.Module):
    """(1 - kappa) |L x|^2 - |L step(x)|^2 with step(x) = A x + eps tanh(net(x)): the shape of
    a discrete Lyapunov decrease condition.  (N, n) -> (N, 1)."""

    def __init__(self, n=3, kappa=0.05, eps=0.02, seed=0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.L = _lin(n, n, g, bias=0.0)
        with torch.no_grad():
            self.L.weight.add_(2.0 * torch.eye(n, dtype=torch.float64))   # well conditioned
            q = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))[0]
            Lw = self.L.weight.detach().clone()
        # |L A x| = 0.8 |L x|: A contracts in the metric of V, so the decrease holds where
        # the tanh term (size eps) is small against the margin
        self.register_buffer("A", (0.8 * torch.linalg.solve(Lw, q @ Lw)).detach())
        self.net = torch.nn.Sequential(_lin(n, 8, g), torch.nn.Tanh(), _lin(8, n, g))
        self.kappa, self.eps = kappa, eps

    def step(self, x):
        return x @ self.A.T + self.eps * torch.tanh(self.net(x))

    def forward(self, x):
        y, y1 = self.L(x), self.L(self.step(x))
        return (1 - self.kappa) * (y * y).sum(1, keepdim=True) - (y1 * y1).sum(1, keepdim=True)


class Mixed(torch.nn.Module):
    """Products of different tensors, a square with a negative weight and a linear leaf:
    (N, 2) -> (N, 2)."""

    def __init__(self, seed=1):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.a = torch.nn.Sequential(_lin(2, 6, g), torch.nn.ReLU(), _lin(6, 3, g))
        self.b = torch.nn.Sequential(_lin(2, 6, g), torch.nn.Tanh(), _lin(6, 3, g))
        self.z = torch.nn.Sequential(_lin(2, 4, g), torch.nn.Tanh(), _lin(4, 2, g))

    def forward(self, x):
        a, b, z = self.a(x), self.b(x), self.z(x)
        p = (a * b).sum(1, keepdim=True)
        s = (b * b).sum(1, keepdim=True)
        return torch.cat([p - 0.5 * s + z[:, :1], 2.0 * s - p + 0.3 * z[:, 1:]], dim=1)


class Quadratic(torch.nn.Module):
    """x^T M^T M x + c^T x: every leaf is affine, so the planes are exact."""

    def __init__(self, seed=2):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.M = _lin(3, 3, g)
        self.c = _lin(3, 1, g)

    def forward(self, x):
        y = self.M(x)
        return (y * y).sum(1, keepdim=True) + self.c(x)


class Broadcast(torch.nn.Module):
    def forward(self, x):
        return (x[:, :1] * x).sum(1, keepdim=True)


def _boxes(n, N, width, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(N, n, generator=g, dtype=torch.float64) * 2 - 1
    w = width * (0.25 + torch.rand(N, n, generator=g, dtype=torch.float64))
    return (c - w / 2).to(dtype), (c + w / 2).to(dtype)


def _sampled_min(model, lo, hi, C, k=3000, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = lo.double(), hi.double()
    x = lo.unsqueeze(1) + torch.rand(lo.shape[0], k, lo.shape[1], generator=g,
                                     dtype=torch.float64) * (hi - lo).unsqueeze(1)
    corners = torch.stack([lo, hi], dim=1)
    x = torch.cat([x, corners], dim=1)
    with torch.no_grad():
        y = model(x.reshape(-1, lo.shape[1])) @ C.T
    return y.reshape(lo.shape[0], -1, C.shape[0]).min(1).values


def test_heads_are_found_and_described():
    for model, n, words in [
            (Decrease(), 3, "2 product term(s) (2 square(s)), 0 linear leaf term(s)"),
            (Mixed(), 2, "2 product term(s) (1 square(s)), 1 linear leaf term(s)"),
            # c(x) is affine in the input: the input itself is the linear leaf
            (Quadratic(), 3, "1 product term(s) (1 square(s)), 1 linear leaf term(s)")]:
        head, why = CrownBounder(model, n, dtype=torch.float64).quad_head()
        assert head is not None, why
        assert words in head.describe()


@pytest.mark.parametrize("model, n, word", [
    (torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.ReLU(), torch.nn.Linear(4, 1)).double(), 2,
     "not affine in a product"),
    (Broadcast(), 3, "broadcasts"),
])
def test_no_head_says_why(model, n, word):
    head, why = CrownBounder(model, n, dtype=torch.float64).quad_head()
    assert head is None and word in why
    with pytest.raises(ValueError, match=word):
        CrownBounder(model, n, dtype=torch.float64).quad_bound(torch.zeros(1, n, dtype=torch.float64),
                                                               torch.ones(1, n, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("width", [1.0, 0.1, 0.01])
def test_quad_bound_below_dense_samples(dtype, width):
    for model, n, C in [(Decrease(), 3, torch.eye(1, dtype=torch.float64)),
                        (Mixed(), 2, torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, -2.0]], dtype=torch.float64))]:
        b = CrownBounder(model, n, dtype=dtype)
        lo, hi = _boxes(n, 40, width, seed=int(width * 100), dtype=dtype)
        q = b.quad_bound(lo, hi, C.to(dtype)).lower
        true = _sampled_min(model, lo, hi, C)
        # float32 planes are float32 CROWN (no outward rounding): allow its rounding only there
        slack = 0.0 if dtype == torch.float64 else 1e-4 * (1 + true.abs())
        assert bool(torch.all(q <= true + slack)), float((q - true).max())


def test_quad_bound_is_the_box_minimum_of_a_quadratic():
    from scipy.optimize import minimize
    model = Quadratic()
    b = CrownBounder(model, 3, dtype=torch.float64)
    lo, hi = _boxes(3, 20, 0.8, seed=5)
    q = b.quad_bound(lo, hi).lower[:, 0]
    M = model.M.weight.detach().numpy()
    m0 = model.M.bias.detach().numpy()
    cw = model.c.weight.detach().numpy()[0]
    c0 = float(model.c.bias.detach()[0])
    for i in range(20):
        f = lambda x: float(np.sum((M @ x + m0) ** 2) + cw @ x + c0)  # noqa: E731
        best = min(minimize(f, x0, bounds=list(zip(lo[i].numpy(), hi[i].numpy())), method="L-BFGS-B").fun
                   for x0 in (lo[i].numpy(), hi[i].numpy(), ((lo[i] + hi[i]) / 2).numpy()))
        assert float(q[i]) <= best + 1e-9
        assert float(q[i]) >= best - 1e-6   # convex: the tangent-plane bound is exact at the minimiser


def test_quad_is_much_tighter_than_crown_on_a_decrease_condition():
    model = Decrease()
    b = CrownBounder(model, 3, dtype=torch.float64)
    lo, hi = _boxes(3, 64, 0.2, seed=7)
    keep = (lo.abs().max(1).values > 0.3)   # away from the origin, where the decrease is resolvable
    lo, hi = lo[keep], hi[keep]
    crown = b.bound(lo, hi).lower[:, 0]
    quad = b.quad_bound(lo, hi).lower[:, 0]
    assert float((quad - crown).median()) > 0
    assert int((quad > 0).sum()) > int((crown > 0).sum())


def _decrease_spec(model, n, shift=0.0):
    """Decrease on the shell 0.3 <= |x_0| <= 1 (two cases), violation y <= shift."""
    cases = []
    for s in (1.0, -1.0):
        lo, hi = -np.ones(n), np.ones(n)
        lo[0], hi[0] = (0.3, 1.0) if s > 0 else (-1.0, -0.3)
        cases.append(Case(lo, hi, [Term(np.eye(1), np.array([shift]))]))
    return Spec(n, 1, cases)


def _decrease_min(model, spec):
    g = torch.Generator().manual_seed(3)
    mins = []
    for c in spec.cases:
        lo, hi = torch.as_tensor(c.lower), torch.as_tensor(c.upper)
        x = lo + torch.rand(200000, len(lo), generator=g, dtype=torch.float64) * (hi - lo)
        with torch.no_grad():
            mins.append(float(model(x).min()))
    return min(mins)


def test_bab_quad_proves_what_crown_cannot_within_the_budget():
    model = Decrease(kappa=0.3)
    spec = _decrease_spec(model, 3)
    assert 0 < _decrease_min(model, spec) < 0.05     # a tight margin (measured 0.024)
    # measured: quadratic head 232 boxes, plain CROWN 18,200
    cfg = dict(max_boxes=5000)
    on = verify(model, spec, timeout=300, config=VerifyConfig(bab=BabConfig(**cfg), probe_samples=256))
    off = verify(model, spec, timeout=300,
                 config=VerifyConfig(bab=BabConfig(quad_head=False, **cfg), probe_samples=256))
    assert on.verdict == "unsat", on.message
    assert on.settings["quad_head"]["certified"] > 0 and on.settings["quad_head"]["note"] == ""
    assert on.search_boxes <= 5000
    assert off.verdict == "unknown" and off.stopped_by == "budget" and "quad_head" not in off.settings


def test_violated_query_is_never_certified():
    model = Decrease(kappa=0.3)
    spec = _decrease_spec(model, 3)
    fmin = _decrease_min(model, spec)
    # the violation y <= fmin + 1e-3 exists (the sampled minimiser): sat, never unsat
    bad = _decrease_spec(model, 3, shift=fmin + 1e-3)
    res = verify(model, bad, timeout=300, config=VerifyConfig(bab=BabConfig(max_boxes=20000),
                                                               probe_samples=256))
    assert res.verdict == "sat"
    # a sub-box of width 1e-4 around that minimiser: never certified at any width
    b = CrownBounder(model, 3, dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    c = bad.cases[0]
    lo, hi = torch.as_tensor(c.lower), torch.as_tensor(c.upper)
    x = lo + torch.rand(200000, 3, generator=g, dtype=torch.float64) * (hi - lo)
    with torch.no_grad():
        xm = x[model(x)[:, 0].argmin()]
    for w in (0.5, 1e-2, 1e-4, 1e-6):
        q = b.quad_bound((xm - w).unsqueeze(0), (xm + w).unsqueeze(0)).lower
        with torch.no_grad():
            assert float(q[0, 0]) <= float(model(xm.unsqueeze(0))[0, 0])


def test_bab_quad_budget_is_charged_and_no_head_runs_plain():
    model = Decrease(kappa=0.3)
    spec = _decrease_spec(model, 3)
    res = verify(model, spec, timeout=300, config=VerifyConfig(bab=BabConfig(max_boxes=100),
                                                               probe_samples=256))
    assert res.search_boxes <= 100 and res.verdict == "unknown"
    assert res.settings["quad_head"]["boxes"] > 0
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1)).double()
    x = torch.rand(20000, 2, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        fmin = float(net(x).min())
    plain_spec = Spec(2, 1, [Case(-np.ones(2), np.ones(2), [Term(np.eye(1), np.array([fmin - 0.002]))])])
    on = verify(net, plain_spec, timeout=60, config=VerifyConfig(probe_samples=64))
    off = verify(net, plain_spec, timeout=60, config=VerifyConfig(bab=BabConfig(quad_head=False),
                                                                  probe_samples=64))
    assert on.verdict == off.verdict == "unsat" and on.boxes == off.boxes and off.search_boxes > 1
    assert "not affine in a product" in on.settings["quad_head"]["note"]


def test_command_line_quad_head_option():
    import argparse
    from corwa_crown.commands.verify_cmd import add_verify_options, bab_options
    p = argparse.ArgumentParser()
    add_verify_options(p)
    assert bab_options(p.parse_args([]))["quad_head"] is BabConfig().quad_head is True
    assert bab_options(p.parse_args(["--quad-head", "off"]))["quad_head"] is False


def test_planes_that_miss_a_bias_term_are_refused(monkeypatch):
    """The leaf planes are checked against CROWN's own concretised bounds; a plane shifted
    by a forgotten bias term is refused (no quadratic bound), and the search says so."""
    from corwa_crown.verify import lirpa_ops
    from corwa_crown.verify.lirpa_ops import LirpaUnsupported
    model = Decrease(kappa=0.3)
    orig = lirpa_ops.constant_root_terms
    monkeypatch.setattr(lirpa_ops, "constant_root_terms",
                        lambda *a, **k: orig(*a, **k) + 0.01)
    b = CrownBounder(model, 3, dtype=torch.float64)
    lo, hi = _boxes(3, 4, 0.2, seed=1)
    with pytest.raises(LirpaUnsupported, match="do not match"):
        b.quad_bound(lo, hi)
    res = verify(model, _decrease_spec(model, 3), timeout=300,
                 config=VerifyConfig(bab=BabConfig(max_boxes=2000), probe_samples=256))
    assert "quadratic bound failed" in res.settings["quad_head"]["note"]
    assert res.settings["quad_head"]["boxes"] == 0
