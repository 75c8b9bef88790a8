"""Soundness of CrownBounder (auto_LiRPA 0.3 + our patches) on every operator we support.

For each small random model and a few dozen random boxes we compare the bounds with the
minimum over dense samples (20k uniform points per box + all corners + centre): a bound above
the sampled minimum is unsound, since the sampled minimum is >= the true minimum.

Tolerances: float32 bounds are computed without outward rounding, and the notes measured
overshoots up to 1.4e-6 on O(1) values, i.e. ~10 ulps accumulated over a few layers; we allow
TOL32 = 1e-5 * (1 + |value|), which is still 100x smaller than the typical CROWN looseness on
these boxes (1e-3 .. 1e-1), so a wrong relaxation is caught.  float64: TOL64 = 1e-9 * (1+|v|).
"""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from corwa_crown.verify.lirpa_adapter import CrownBounder
from corwa_crown.verify.lirpa_ops import (clip_relaxation, max_relaxation, min_relaxation,
                                          relu_clamp, relu_max, relu_min, softplus_relaxation,
                                          sqrt_relaxation)

N_IN, N_BOX, N_SAMPLES = 3, 24, 20000
TOL = {torch.float32: 1e-5, torch.float64: 1e-9}


class Head(nn.Module):
    """Linear(3, 4) followed by op(h) -> (N, k): the op sees mixed, correlated inputs."""

    def __init__(self, op, seed: int, width: int = 4):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.l = nn.Linear(N_IN, width)
        with torch.no_grad():
            self.l.weight.copy_(torch.randn(width, N_IN, generator=g))
            self.l.bias.copy_(0.5 * torch.randn(width, generator=g))
        self.register_buffer("W", torch.randn(width, 3, generator=g))
        self.register_buffer("c", torch.tensor([0.3, -0.2]))
        self.register_buffer("b", torch.randn(width, generator=g))
        self.register_buffer("row", torch.randn(1, width, generator=g))
        self.op = op

    def forward(self, x):
        return self.op(self, self.l(x))


OPS = {
    "linear": lambda s, h: h,
    "relu": lambda s, h: torch.relu(h),
    "leaky_relu": lambda s, h: F.leaky_relu(h, 0.1),
    "tanh": lambda s, h: torch.tanh(h),
    "sigmoid": lambda s, h: torch.sigmoid(h),
    "softplus": lambda s, h: F.softplus(h),
    "sin": lambda s, h: torch.sin(h),
    "cos": lambda s, h: torch.cos(h),
    "exp": lambda s, h: torch.exp(0.5 * h),
    "abs": lambda s, h: torch.abs(h),
    "cat_slice": lambda s, h: torch.cat([h[:, 2:4], -h[:, 0:1], h[:, 1:3] * 2.0], dim=1),
    "index": lambda s, h: h[:, [3, 0, 0]] + h[:, 1:2],
    "sum_mean": lambda s, h: torch.cat([h.sum(dim=1, keepdim=True),
                                        torch.relu(h).mean(dim=1, keepdim=True)], dim=1),
    "matmul_buffer": lambda s, h: torch.relu(h) @ s.W,
    "buffers_1d_row": lambda s, h: torch.cat([torch.relu(h - s.b), torch.tanh(h * s.row),
                                              s.b - h], dim=1),
    "literal_row": lambda s, h: torch.relu(h + torch.tensor([[0.5, -1.0, 2.0, 0.0]])),
    "mul_div_const": lambda s, h: torch.cat([h[:, :2] * 1.7, h[:, 2:] / -3.0], dim=1),
    "square": lambda s, h: h * h,
    "pow2": lambda s, h: h ** 2 - h[:, :1] ** 2,
    "product": lambda s, h: h[:, :2] * h[:, 2:4],
    "div_positive": lambda s, h: h[:, :2] / (2.0 + torch.sigmoid(h[:, 2:4])),
    "reciprocal_positive": lambda s, h: torch.reciprocal(1.5 + torch.tanh(h)),
    "log_positive": lambda s, h: torch.log(2.0 + torch.tanh(h)) + torch.log(1.5 + torch.sin(h)),
    "atan": lambda s, h: torch.atan(h),
    "sqrt": lambda s, h: torch.sqrt(1 + h * h) - torch.sqrt(2.5 + torch.sin(h)),
    "reciprocal_sqrt": lambda s, h: h * torch.reciprocal(torch.sqrt(1 + h * h)),
    "relu_clamp": lambda s, h: relu_clamp(h, -0.5, 0.7),
    "relu_min_max": lambda s, h: torch.cat([relu_min(h[:, :2], h[:, 2:]),
                                            relu_max(h[:, :2], h[:, 2:])], dim=1),
    "clamp_native": lambda s, h: torch.cat([torch.clamp(h, -0.5, 0.7), h.clamp(min=0.2),
                                            h.clamp(max=-0.1)], dim=1),
    "min_max_native": lambda s, h: torch.cat([torch.minimum(h[:, :2], h[:, 2:]),
                                              torch.maximum(h[:, :2], h[:, 2:]),
                                              torch.maximum(h[:, :2], s.c)], dim=1),
}

ACTS = {"relu": nn.ReLU, "leaky_relu": lambda: nn.LeakyReLU(0.2), "tanh": nn.Tanh,
        "sigmoid": nn.Sigmoid, "softplus": nn.Softplus}


def mlp(act: str, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(N_IN, 8), ACTS[act](), nn.Linear(8, 8), ACTS[act](),
                         nn.Linear(8, 2))


def make_boxes(seed: int, dtype: torch.dtype, scale: float = 1.0):
    """N_BOX boxes: centres in [-2, 2], widths log-uniform in [1e-3, 2], one flat dim;
    everything times ``scale``."""
    g = torch.Generator().manual_seed(seed)
    c = 4 * torch.rand(N_BOX, N_IN, generator=g, dtype=torch.float64) - 2
    w = torch.exp(torch.empty(N_BOX, N_IN, dtype=torch.float64).uniform_(
        math.log(1e-3), math.log(2.0), generator=g))
    w[0, 0] = 0.0  # degenerate dimension
    lo, hi = scale * (c - w / 2), scale * (c + w / 2)
    return lo.to(dtype), hi.to(dtype)


def samples(lo: torch.Tensor, hi: torch.Tensor, seed: int) -> torch.Tensor:
    """(N, S, n) points: centre, all 2^n corners, N_SAMPLES uniform points per box."""
    g = torch.Generator().manual_seed(seed)
    N, n = lo.shape
    bits = torch.arange(2 ** n).unsqueeze(1) >> torch.arange(n) & 1
    corners = lo.unsqueeze(1) + bits.to(lo.dtype).unsqueeze(0) * (hi - lo).unsqueeze(1)
    u = torch.rand(N, N_SAMPLES, n, generator=g, dtype=torch.float64).to(lo.dtype)
    pts = lo.unsqueeze(1) + u * (hi - lo).unsqueeze(1)
    return torch.cat([((lo + hi) / 2).unsqueeze(1), corners, pts], dim=1)


def evaluate(model: nn.Module, xs: torch.Tensor) -> torch.Tensor:
    N, S, n = xs.shape
    with torch.no_grad():
        return model(xs.reshape(N * S, n)).reshape(N, S, -1)


def assert_below(lb: torch.Tensor, true_min: torch.Tensor, dtype, what: str):
    tol = TOL[dtype] * (1 + true_min.abs())
    excess = lb - true_min - tol
    assert torch.all(torch.isfinite(lb) | (lb == -math.inf)), f"{what}: non-finite bound {lb}"
    assert float(excess.max()) <= 0, (
        f"{what}: bound above the sampled minimum by {float((lb - true_min).max()):.3g}")


def check_model(name: str, model: nn.Module, seed: int, dtype: torch.dtype, scale: float = 1.0):
    bounder = CrownBounder(model, N_IN, dtype=dtype)
    lo, hi = make_boxes(seed, dtype, scale)
    xs = samples(lo, hi, seed)
    y = evaluate(bounder.model, xs)                          # (N, S, n_out)
    g = torch.Generator().manual_seed(seed + 1)
    C = torch.randn(3, bounder.n_out, generator=g, dtype=torch.float64).to(dtype)
    cy = y @ C.T                                             # (N, S, 3)
    true_min = cy.min(dim=1).values
    res = {}
    for method in ("ibp", "crown", "crown+ibp"):
        r = bounder.bound(lo, hi, C=C, method=method, need_A=(method != "ibp"))
        assert r.lower.shape == (N_BOX, 3) and r.lower.dtype == dtype
        assert_below(r.lower, true_min, dtype, f"{name} {method} {dtype}")
        if method != "ibp":
            assert r.A.shape == (N_BOX, 3, N_IN) and r.bias.shape == (N_BOX, 3)
            lin = xs @ r.A.transpose(1, 2) + r.bias.unsqueeze(1)  # (N, S, 3)
            assert_below(lin, cy, dtype, f"{name} {method} A x + bias {dtype}")
        res[method] = r.lower
    # crown+ibp really is the elementwise max of the two
    assert torch.allclose(res["crown+ibp"], torch.maximum(res["crown"], res["ibp"]))
    ibp_lo, ibp_hi = bounder.ibp_bounds(lo, hi)
    assert_below(ibp_lo, y.min(dim=1).values, dtype, f"{name} ibp_bounds lower {dtype}")
    assert_below(-ibp_hi, -y.max(dim=1).values, dtype, f"{name} ibp_bounds upper {dtype}")
    return res


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("name", sorted(OPS))
def test_operator_sound(name, dtype):
    torch.set_num_threads(1)
    seed = sorted(OPS).index(name)
    check_model(name, Head(OPS[name], seed), seed, dtype)


@pytest.mark.parametrize("name", ["sin", "cos", "tanh", "sigmoid", "softplus", "abs",
                                  "clamp_native", "min_max_native", "sqrt"])
def test_operator_sound_on_wide_boxes(name):
    # widths up to ~10 in input space (~30 after the Linear): several sin periods, saturation
    torch.set_num_threads(1)
    seed = 50 + sorted(OPS).index(name)
    check_model(name, Head(OPS[name], seed), seed, torch.float64, scale=5.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("act", sorted(ACTS))
def test_mlp_sound(act, dtype):
    torch.set_num_threads(1)
    seed = 100 + sorted(ACTS).index(act)
    res = check_model(f"mlp-{act}", mlp(act, seed), seed, dtype)
    # CROWN should beat IBP on most rows of a plain MLP, else something is off.
    assert float((res["crown"] >= res["ibp"]).double().mean()) > 0.5


@pytest.mark.parametrize("act", ["relu", "tanh"])
def test_alpha_crown_sound_and_not_looser(act):
    torch.set_num_threads(1)
    seed = 200
    model = mlp(act, seed)
    b = CrownBounder(model, N_IN)
    lo, hi = make_boxes(seed, torch.float32)
    lo, hi = lo[:8], hi[:8]
    xs = samples(lo, hi, seed)
    true_min = evaluate(b.model, xs).min(dim=1).values
    r_a = b.bound(lo, hi, method="alpha-crown", need_A=True)
    r_c = b.bound(lo, hi, method="crown")
    assert_below(r_a.lower, true_min, torch.float32, f"alpha-crown {act}")
    assert torch.all(r_a.lower >= r_c.lower - 1e-5)
    lin = xs @ r_a.A.transpose(1, 2) + r_a.bias.unsqueeze(1)
    assert_below(lin, evaluate(b.model, xs), torch.float32, f"alpha-crown A {act}")


def test_product_crown_plus_ibp_beats_crown_somewhere():
    # The notes: CROWN is looser than IBP on products of perturbed tensors.
    res = check_model("product", Head(OPS["product"], 7), 7, torch.float32)
    assert bool(torch.any(res["crown+ibp"] > res["crown"] + 1e-6))


def test_batch_independence_and_C_shapes():
    torch.set_num_threads(1)
    b = CrownBounder(mlp("tanh", 5), N_IN)
    lo, hi = make_boxes(5, torch.float32)
    C2 = torch.tensor([[1.0, -1.0], [0.5, 2.0]])
    full = b.bound(lo, hi, C=C2, need_A=True)
    full3 = b.bound(lo, hi, C=C2.expand(N_BOX, 2, 2), need_A=True)
    assert torch.allclose(full.lower, full3.lower) and torch.allclose(full.A, full3.A)
    for i in (0, 7, N_BOX - 1):
        one = b.bound(lo[i:i + 1], hi[i:i + 1], C=C2, need_A=True)
        assert torch.allclose(one.lower[0], full.lower[i], atol=1e-6)
        assert torch.allclose(one.A[0], full.A[i], atol=1e-6)
    ident = b.bound(lo, hi, C=None)
    eye = b.bound(lo, hi, C=torch.eye(2))
    assert torch.allclose(ident.lower, eye.lower, atol=1e-6)


def test_float64_tracks_float32():
    model = mlp("sigmoid", 9)
    lo, hi = make_boxes(9, torch.float64)
    b32, b64 = CrownBounder(model, N_IN), CrownBounder(model, N_IN, dtype=torch.float64)
    l32 = b32.bound(lo.float(), hi.float()).lower
    l64 = b64.bound(lo, hi).lower
    assert l64.dtype == torch.float64
    assert torch.allclose(l32.double(), l64, atol=1e-4)


def test_sqrt_in_denominator_is_refused_not_misevaluated():
    # auto_LiRPA 0.3 evaluates x / sqrt(.) as a layer-norm pattern: a wrong forward value.
    from corwa_crown.verify.lirpa_adapter import LirpaUnsupported
    with pytest.raises(LirpaUnsupported, match="sqrt"):
        CrownBounder(Head(lambda s, h: h / torch.sqrt(1 + h * h), 0), N_IN)
    # the suggested rewrite x * reciprocal(sqrt(.)) is the "reciprocal_sqrt" operator test


def test_nan_lower_bound_becomes_minus_inf():
    # inf - inf is NaN at every point; a NaN bound must not survive (NaN < 0 is False, i.e.
    # it would read as "proven"): -inf, and A = 0 with bias -inf.
    class NaNNet(nn.Module):
        def forward(self, x):
            return x * float("inf") - x * float("inf")

    b = CrownBounder(NaNNet(), 1)
    lo, hi = torch.tensor([[-1.0], [0.5]]), torch.tensor([[1.0], [2.0]])
    for method in ("ibp", "crown", "crown+ibp"):
        r = b.bound(lo, hi, method=method, need_A=method != "ibp")
        assert bool(torch.all(r.lower == -math.inf)), (method, r.lower)
        if r.A is not None:
            assert bool(torch.all(r.A == 0)) and bool(torch.all(r.bias == -math.inf))
    lb, ub = b.ibp_bounds(lo, hi)
    assert bool(torch.all(lb == -math.inf)) and bool(torch.all(ub == math.inf))


@pytest.mark.parametrize("op", ["log", "sqrt", "reciprocal"])
def test_undefined_points_are_refused(op):
    # the box reaches where the model is NaN/inf: refuse rather than bound a clamped version
    from corwa_crown.verify.lirpa_adapter import LirpaUnsupported
    f = {"log": torch.log, "sqrt": torch.sqrt, "reciprocal": torch.reciprocal}[op]

    class Net(nn.Module):
        def forward(self, x):
            return f(x[:, :1] + 0.0)

    b = CrownBounder(Net(), 1)
    for method in ("ibp", "crown"):
        with pytest.raises(LirpaUnsupported):
            b.bound(torch.tensor([[-0.5]]), torch.tensor([[1.0]]), method=method)
    ok = b.bound(torch.tensor([[0.5]]), torch.tensor([[2.0]]), method="crown").lower
    assert float(ok) <= float(f(torch.tensor([0.5, 2.0])).min()) + 1e-6


def test_bad_inputs_raise_clear_errors():
    b = CrownBounder(mlp("relu", 1), N_IN)
    lo, hi = make_boxes(1, torch.float32)
    with pytest.raises(ValueError, match="lo, hi"):
        b.bound(lo[:, :2], hi[:, :2])
    with pytest.raises(ValueError, match="lo > hi"):
        b.bound(hi, lo)
    bad = lo.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="box 3 has a non-finite"):
        b.bound(bad, hi)
    empty = b.bound(lo[:0], hi[:0], C=torch.ones(2, 2), need_A=True)
    assert empty.lower.shape == (0, 2) and empty.A.shape == (0, 2, N_IN)
    with pytest.raises(ValueError, match="C must be"):
        b.bound(lo, hi, C=torch.ones(2, 5))
    with pytest.raises(ValueError, match="method"):
        b.bound(lo, hi, method="beta-crown")
    with pytest.raises(ValueError, match="need_A"):
        b.bound(lo, hi, method="ibp", need_A=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_relaxation_formulas_on_dense_samples(dtype):
    """The plain-torch relaxations in lirpa_ops, on intervals from tiny to wide."""
    g = torch.Generator().manual_seed(3)
    n, k = 4000, 64

    def rnd(*shape):
        return torch.rand(*shape, generator=g, dtype=torch.float64).to(dtype)

    l = 6 * rnd(n) - 3
    u = l + 4 * rnd(n) ** 3   # many narrow intervals
    u[:50] = l[:50]           # degenerate
    t = rnd(n, k)
    t[:, 0], t[:, 1] = 0, 1   # include both ends
    y = l[:, None] + t * (u - l)[:, None]
    tol = TOL[dtype] * 10

    def check(kl, bl, ku, bu, f, yy):
        assert float((kl[:, None] * yy + bl[:, None] - f).max()) <= tol * (1 + float(f.abs().max()))
        assert float((f - ku[:, None] * yy - bu[:, None]).max()) <= tol * (1 + float(f.abs().max()))

    check(*softplus_relaxation(l, u), F.softplus(y), y)
    lp, up = l.abs(), l.abs() + (u - l)
    check(*sqrt_relaxation(lp, up), torch.sqrt(lp[:, None] + t * (up - lp)[:, None]),
          lp[:, None] + t * (up - lp)[:, None])
    for a, b in [(-1.0, 1.0), (None, 0.3), (0.5, None), (0.0, 0.0)]:
        check(*clip_relaxation(l, u, a, b), torch.clamp(y, min=a, max=b), y)
    yl = 6 * rnd(n) - 3
    yu = yl + 3 * rnd(n) ** 2
    s2 = rnd(n, k)
    yy = yl[:, None] + s2 * (yu - yl)[:, None]
    for fn, rel in ((torch.maximum, max_relaxation), (torch.minimum, min_relaxation)):
        lx, ly, lb, ux, uy, ub = rel(l, u, yl, yu)
        f = fn(y, yy)
        low = lx[:, None] * y + ly[:, None] * yy + lb[:, None]
        upp = ux[:, None] * y + uy[:, None] * yy + ub[:, None]
        assert float((low - f).max()) <= tol * 10 and float((f - upp).max()) <= tol * 10
