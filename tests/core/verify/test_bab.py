"""Branch-and-bound soundness on small in-memory networks.

Each network is built so the true minimum of the property margin is known up to
dense sampling; the verifier must certify when the minimum is clearly positive
and must find (and confirm) planted violations.
"""
import time

import numpy as np
import pytest
import torch

from corwa_crown.spec import Case, Spec, Term
from corwa_crown.verify.api import VerifyConfig, verify
from corwa_crown.verify.bab import BabConfig

torch.set_num_threads(1)


def _mlp(n_in, width, act, seed, n_out=1, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    layers, d = [], n_in
    for _ in range(2):
        lin = torch.nn.Linear(d, width)
        with torch.no_grad():
            lin.weight.copy_(torch.randn(width, d, generator=g) / d ** 0.5)
            lin.bias.copy_(0.1 * torch.randn(width, generator=g))
        layers += [lin, act()]
        d = width
    out = torch.nn.Linear(d, n_out)
    with torch.no_grad():
        out.weight.copy_(torch.randn(n_out, d, generator=g) / d ** 0.5)
        out.bias.zero_()
    layers.append(out)
    return torch.nn.Sequential(*layers).to(dtype)


def _dense_min(net, lo, hi, n=200_000, seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(lo) + torch.rand(n, len(lo), generator=g, dtype=torch.float64) * torch.as_tensor(hi - lo)
    with torch.no_grad():
        y = net.double()(x)
    net.float()
    return y.min(dim=0).values.numpy(), x[y[:, 0].argmin()].numpy()


@pytest.mark.parametrize("act", [torch.nn.ReLU, torch.nn.Tanh, torch.nn.Sigmoid])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_certify_and_planted_violation(act, seed):
    lo, hi = -np.ones(3), np.ones(3)
    net = _mlp(3, 16, act, seed)
    m, xmin = _dense_min(net, lo, hi)
    spec = Spec.all_nonnegative(lo, hi, 1)
    # Shift so the sampled minimum sits at +0.05: the property holds.
    with torch.no_grad():
        net[-1].bias += float(0.05 - m[0])
    res = verify(net, spec, timeout=60)
    assert res.verdict == "unsat", res.summary()
    assert res.certified_fraction == 1.0
    # Plant a violation: the sampled minimum becomes -0.02 at a known point.
    with torch.no_grad():
        net[-1].bias -= 0.07
    res = verify(net, spec, timeout=60)
    assert res.verdict == "sat", res.summary()
    cex = res.counterexample
    assert cex is not None and cex.checked_by == "torch-float64"
    assert np.all(cex.x >= lo) and np.all(cex.x <= hi)
    with torch.no_grad():
        y = net.double()(torch.as_tensor(cex.x).unsqueeze(0)).numpy()[0]
    assert y[0] <= 0.0 and np.allclose(y, cex.y)


def test_known_sat_never_unsat_across_settings():
    """A violation confined to a tiny region: whatever the settings, never unsat."""
    lo, hi = -np.ones(2), np.ones(2)

    class Bump(torch.nn.Module):
        # 1 - relu-shaped spike of height 1.001 around c: negative only within ~1e-3 of c
        def __init__(self):
            super().__init__()
            self.c = torch.tensor([0.3141, -0.2718])

        def forward(self, x):
            r = (x - self.c).abs().sum(dim=1, keepdim=True)
            return 1.0 - 1.001 * torch.relu(1.0 - 1000.0 * r)

    net = Bump()
    spec = Spec.all_nonnegative(lo, hi, 1)
    for branching in ("smart", "widest", "mixed", "fsb"):
        for method in ("crown", "ibp"):
            cfg = VerifyConfig(bab=BabConfig(branching=branching, method=method), attack_restarts=1,
                               attack_steps=1)
            res = verify(net, spec, timeout=20, config=cfg)
            assert res.verdict != "unsat", (branching, method, res.summary())
            assert res.verdict in ("sat", "timeout", "unknown")
            if res.verdict == "sat":
                x = torch.as_tensor(res.counterexample.x).unsqueeze(0).double()
                assert float(net.double()(x)) <= 0.0
                net.float()


def test_multi_row_terms_and_cases_float64_model():
    """prop-2-like term (output 0 is the maximum) on two input boxes, float64 network."""
    net = _mlp(4, 16, torch.nn.ReLU, 7, n_out=3, dtype=torch.float64)
    with torch.no_grad():
        net[-1].bias.copy_(torch.tensor([-3.0, 0.0, 0.0], dtype=torch.float64))
    A = np.array([[-1.0, 1.0, 0.0], [-1.0, 0.0, 1.0]])  # y1 - y0 <= 0 and y2 - y0 <= 0
    term = Term(A, np.zeros(2))
    cases = [Case(-0.5 * np.ones(4), 0.0 * np.ones(4), [term]),
             Case(0.0 * np.ones(4), 0.5 * np.ones(4), [term])]
    spec = Spec(4, 3, cases)
    res = verify(net, spec, timeout=60)
    # Ground truth by sampling both boxes.
    viol = False
    for c in cases:
        x = torch.as_tensor(c.lower) + torch.rand(100_000, 4, dtype=torch.float64) * torch.as_tensor(c.upper - c.lower)
        with torch.no_grad():
            y = net(x).numpy()
        viol |= bool(c.violated(y).any())
    assert res.verdict in ("sat", "unsat")
    if viol:
        assert res.verdict == "sat"
    if res.verdict == "sat":
        cx = res.counterexample
        assert spec.is_violation(cx.x[None], cx.y[None])[0]


def test_timeout_is_honoured():
    lo, hi = -np.ones(6), np.ones(6)
    net = _mlp(6, 64, torch.nn.Tanh, 3)
    m, _ = _dense_min(net, lo, hi, n=50_000)
    with torch.no_grad():
        net[-1].bias += float(1e-4 - m[0])  # barely positive by sampling: hard
    spec = Spec.all_nonnegative(lo, hi, 1)
    t = time.monotonic()
    res = verify(net, spec, timeout=3.0)
    elapsed = time.monotonic() - t
    assert elapsed < 3.0 + 2.0, elapsed
    if res.verdict == "timeout":
        assert 0.0 <= res.certified_fraction < 1.0


def test_frontier_switches_to_depth_first_and_stays_bounded():
    from corwa_crown.verify.frontier import Frontier, split_boxes
    f = Frontier(max_boxes=10)
    f.push(lo=torch.zeros(8, 2), hi=torch.ones(8, 2), vol=torch.full((8,), 1 / 8, dtype=torch.float64))
    assert not f.depth_first
    b = f.pop(8)
    lo, hi = split_boxes(b["lo"], b["hi"], torch.zeros(8, dtype=torch.long))
    f.push(lo=lo, hi=hi, vol=torch.cat([b["vol"], b["vol"]]) / 2)
    assert f.depth_first and len(f) == 16
    assert abs(f.open_volume() - 1.0) < 1e-12
    newest = f.data["hi"][-1].clone()
    assert torch.equal(f.pop(1)["hi"][0], newest)  # depth-first pops the newest box


def test_certified_fraction_counts_only_certified_volume():
    """Half of the box is safe, half is not: any partial result reports <= 1/2... and the
    violation must be found."""
    class Half(torch.nn.Module):
        def forward(self, x):
            return x[:, :1] * 1.0 + 0.0 * x[:, 1:2]

    spec = Spec.all_nonnegative(np.array([-1.0, -1.0]), np.array([1.0, 1.0]), 1)
    res = verify(Half(), spec, timeout=10)
    assert res.verdict == "sat"
    assert res.certified_fraction <= 0.5 + 1e-12


def test_flat_estimate_splits_the_widest_dimension():
    """With a flat estimate (A = 0, e.g. a constant guard bound) the smart rule must pick the
    widest dimension; an implicit tie-break once kept splitting a narrow one forever."""
    from corwa_crown.verify.bab import CaseSearch
    spec = Spec.all_nonnegative(np.zeros(4), np.array([40.0, 12.0, 3.0, 2.0]), 1)
    net = torch.nn.Linear(4, 1)
    search = CaseSearch(spec.cases[0], net, None, None, None, BabConfig(), deadline=0.0)
    lo = torch.zeros(5, 4)
    hi = torch.tensor([[40.0, 12.0, 3.0, 2.0]] * 5)
    hi[1] = torch.tensor([40.0, 12.0, 0.75, 2.0])
    hi[2] = torch.tensor([1.0, 12.0, 0.75, 2.0])
    dims = search._candidate_dims(lo, hi, torch.full((5, 1), -0.44), torch.zeros(5, 1, 4))
    assert dims[:, 0].tolist() == [0, 0, 1, 0, 0]


def test_float64_model_is_judged_as_given_not_rounded():
    """y = w x + b with w = 1 + 2^-26, b = -(1 + 2^-25) on x = 1: y = -2^-26 <= -2^-27, a
    violation.  Rounded to float32 both weights become +-1 and y = 0 > -2^-27, which once
    came back ``unsat``: the float64 checks must use the float64 weights."""
    net = torch.nn.Linear(1, 1).double()
    with torch.no_grad():
        net.weight.fill_(1.0 + 2.0 ** -26)
        net.bias.fill_(-(1.0 + 2.0 ** -25))
    spec = Spec.all_nonnegative(np.ones(1), np.ones(1), 1, threshold=-(2.0 ** -27))
    res = verify(net, spec, timeout=20)
    assert res.verdict == "sat", res.summary()
    assert res.counterexample.y[0] <= -(2.0 ** -27)
    # and the mirror case: the float64 model satisfies the property, rounding would not
    with torch.no_grad():
        net.weight.fill_(1.0 + 2.0 ** -25)
        net.bias.fill_(-(1.0 + 2.0 ** -26))
    spec = Spec.all_nonnegative(np.ones(1), np.ones(1), 1, threshold=2.0 ** -28)
    res = verify(net, spec, timeout=20)
    assert res.verdict != "sat", res.summary()
