"""BabConfig.flip_slopes / CrownBounder method "crown-flip": a second CROWN pass with every
ReLU's lower slope the other one of {0, 1} than auto_LiRPA's adaptive choice.

Checked: the flipped bound lies below dense samples (float32 and float64) and differs from
CROWN's somewhere; the adaptive choice is restored after the call; in branch-and-bound the
flag off is exactly the plain search, the budget is never exceeded, float64 re-checks use
the flipped pass too, and a thinly violated property is never certified."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.spec import Spec
from corwa_crown.verify.api import VerifyConfig, verify
from corwa_crown.verify.bab import BabConfig, CaseSearch
from corwa_crown.verify.confirm import Confirmer
from corwa_crown.verify.lirpa_adapter import CrownBounder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bab import _mlp  # noqa: E402
from test_bab_alpha import _sampled_min, _tight_relu_net, copy_double  # noqa: E402

torch.set_num_threads(1)


class Kinks(torch.nn.Module):
    """Two rows sharing one convex kink, each binding on the other side of it:
    row 0 = relu(a) - 0.05 b + c, row 1 = relu(a) - a - 0.05 b + c (a = x0 + x1, b = x2,
    c = 0.2 - shift; the minimum over [-1, 1]^3 is 0.15 - shift).
    Row 0 wants lower slope 0, row 1 slope 1; the adaptive choice serves only one."""

    def __init__(self, shift=0.0):
        super().__init__()
        self.shift = float(shift)

    def forward(self, x):
        a = x[:, 0:1] + x[:, 1:2]
        r = torch.relu(a)
        b = x[:, 2:3]
        return torch.cat([r - b * 0.05, r - a - b * 0.05], dim=1) + (0.2 - self.shift)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-9)])
@pytest.mark.parametrize("which", ["relu_mlp", "kinks"])
def test_flipped_bounds_below_dense_samples(dtype, tol, which):
    n = 3
    if which == "relu_mlp":
        net = _mlp(n, 24, torch.nn.ReLU, seed=11, dtype=dtype)
        m = 1
    else:
        net = Kinks().to(dtype)
        m = 2
    C = torch.eye(m)
    b = CrownBounder(net, n, dtype=dtype)
    g = torch.Generator().manual_seed(3)
    c = -1 + 2 * torch.rand(8, n, generator=g, dtype=torch.float64)
    w = torch.tensor([0.05, 0.2, 0.5, 1.0, 0.3, 0.8, 1.5, 0.1], dtype=torch.float64).unsqueeze(1)
    lo, hi = c - w, c + w
    crown = b.bound(lo.to(dtype), hi.to(dtype), C=C, method="crown").lower.double()
    flip = b.bound(lo.to(dtype), hi.to(dtype), C=C, method="crown-flip").lower.double()
    again = b.bound(lo.to(dtype), hi.to(dtype), C=C, method="crown").lower.double()
    true_min = _sampled_min(copy_double(net), C.double(), lo, hi)
    assert bool((flip <= true_min + tol).all()), (flip - true_min).max()
    assert bool((crown <= true_min + tol).all())
    assert float((flip - crown).abs().max()) > 1e-4          # it is a different bound
    assert torch.equal(again, crown)                        # the adaptive slopes are back
    if which == "kinks":
        # each row is tightest with one of the two passes: the max beats both
        best = torch.maximum(crown, flip)
        assert bool((best > crown + 1e-4).any()) and bool((best > flip + 1e-4).any())


class Recording:
    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.has_optimizable = getattr(inner, "has_optimizable", True)

    def bound(self, lo, hi, C=None, method="crown", need_A=False, **kw):
        self.calls.append((method, lo.shape[0]))
        return self.inner.bound(lo, hi, C=C, method=method, need_A=need_A, **kw)


def _search(net, spec, cfg, case=0):
    net = net.float().eval()
    ref = copy_double(net)
    b32 = Recording(CrownBounder(net, spec.n_in, dtype=torch.float32))
    b64 = Recording(CrownBounder(ref, spec.n_in, dtype=torch.float64))
    s = CaseSearch(spec.cases[case], net, b32, b64, Confirmer(ref), cfg, deadline=None)
    return s, b32, b64


def _kinks_spec():
    return Spec.all_nonnegative(-np.ones(3), np.ones(3), 2)


def test_flip_off_is_the_plain_search():
    net, spec = _tight_relu_net()
    a, a32, _ = _search(net, spec, BabConfig())
    b, b32, _ = _search(net, spec, BabConfig(flip_slopes=False))
    oa, ob = a.run(), b.run()
    assert (oa.verdict, oa.boxes, oa.search_boxes) == (ob.verdict, ob.boxes, ob.search_boxes)
    assert all(m != "crown-flip" for m, _ in a32.calls + b32.calls)


def test_flip_pays_on_shared_kinks_and_counts_its_boxes():
    spec = _kinks_spec()
    p, p32, _ = _search(Kinks(), spec, BabConfig())
    f, f32, f64 = _search(Kinks(), spec, BabConfig(flip_slopes=True))
    op, of = p.run(), f.run()
    assert op.verdict == of.verdict == "unsat"
    flips = sum(k for m, k in f32.calls if m == "crown-flip")
    assert flips > 0 and f.flip_boxes >= flips
    # every bound is counted: plain CROWN calls (float32 and float64) plus flipped ones
    assert of.boxes == sum(k for _, k in f32.calls) + sum(k for _, k in f64.calls)
    assert of.boxes < op.boxes, (of.boxes, op.boxes)
    # the float64 re-check needed the flipped pass too (plain float64 CROWN fails those boxes)
    assert any(m == "crown-flip" for m, _ in f64.calls)


def test_flip_budget_is_never_exceeded():
    spec = _kinks_spec()
    for budget in (3, 10, 40):
        s, *_ = _search(Kinks(shift=0.15), spec, BabConfig(flip_slopes=True, max_boxes=budget))
        out = s.run()
        assert out.search_boxes <= budget, (budget, out.search_boxes)
        if out.verdict != "unsat":
            assert out.stopped_by == "budget"


def test_flip_never_certifies_a_known_sat_instance():
    # the tight ReLU net lowered 1e-3 below 0, and Kinks shifted so that both rows reach
    # -1e-3 (row 0 at a <= 0, b = 1; row 1 at a >= 0, b = 1)
    net, spec = _tight_relu_net()
    with torch.no_grad():
        net[-1].bias -= 0.011   # sampled minimum now -1e-3
    cfg = VerifyConfig(bab=BabConfig(flip_slopes=True, max_boxes=4000), attack_restarts=1, attack_steps=1,
                       probe_samples=64)
    res = verify(net, spec, timeout=30, config=cfg)
    assert res.verdict != "unsat", res.summary()
    assert res.certified_fraction < 1.0
    k = Kinks(shift=0.15 + 1e-3)
    with torch.no_grad():
        x = torch.tensor([[-0.5, -0.5, 1.0]], dtype=torch.float64)
        assert float(k.double()(x).min()) < 0
    res = verify(k.float(), _kinks_spec(), timeout=30, config=cfg)
    assert res.verdict == "sat", res.summary()
    x = torch.as_tensor(res.counterexample.x, dtype=torch.float64).reshape(1, -1)
    with torch.no_grad():
        assert float(k.double()(x).min()) <= 0.0
