"""Selective alpha-CROWN in branch-and-bound: soundness and bookkeeping.

The alpha path is checked three ways: every bound it returns (float32 and float64,
ReLU and tanh) lies below the minimum over 10^5 samples of the box; a property
violated in a tiny region is never certified; and a search whose float32 stage
needs alpha-CROWN confirms those boxes in float64 with alpha-CROWN too.
"""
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
from test_bab import _mlp  # noqa: E402  (the same seeded 2-hidden-layer nets)

torch.set_num_threads(1)


def _sampled_min(net64, C64, lo, hi, n=100_000, seed=5):
    """min over n uniform samples (plus the corners' centre) of C f(x) per box: (N, m)."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for b in range(lo.shape[0]):
        x = lo[b] + torch.rand(n, lo.shape[1], generator=g, dtype=torch.float64) * (hi[b] - lo[b])
        with torch.no_grad():
            out.append((net64(x) @ C64.T).min(dim=0).values)
    return torch.stack(out)


class RecordingBounder:
    """Passes bound() through and keeps every alpha-crown call (boxes and result)."""

    def __init__(self, inner):
        self.inner = inner
        self.has_optimizable = getattr(inner, "has_optimizable", True)
        self.alpha_calls = []
        self.crown_boxes = 0

    def bound(self, lo, hi, C=None, method="crown", need_A=False, **kw):
        res = self.inner.bound(lo, hi, C=C, method=method, need_A=need_A, **kw)
        if method == "alpha-crown":
            self.alpha_calls.append((lo.clone(), hi.clone(), res.lower.clone()))
        else:
            self.crown_boxes += lo.shape[0]
        return res


@pytest.mark.parametrize("act", [torch.nn.ReLU, torch.nn.Tanh])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_alpha_bounds_below_dense_samples(act, dtype):
    n = 3
    net = _mlp(n, 24, act, seed=11)
    net64 = _mlp(n, 24, act, seed=11, dtype=torch.float64)
    # two outputs combined through C so that the spec matrix path is exercised too
    net = torch.nn.Sequential(net, torch.nn.Linear(1, 2))
    net64 = torch.nn.Sequential(net64, torch.nn.Linear(1, 2).double())
    with torch.no_grad():
        net[1].weight.copy_(torch.tensor([[1.0], [-1.0]]))
        net[1].bias.copy_(torch.tensor([0.0, 0.3]))
        net64[1].weight.copy_(torch.tensor([[1.0], [-1.0]], dtype=torch.float64))
        net64[1].bias.copy_(torch.tensor([0.0, 0.3], dtype=torch.float64))
    C = torch.tensor([[1.0, 0.0], [0.5, -1.0]])
    b = CrownBounder(net if dtype == torch.float32 else net64, n, dtype=dtype)
    g = torch.Generator().manual_seed(3)
    c = -1 + 2 * torch.rand(6, n, generator=g, dtype=torch.float64)
    w = torch.tensor([0.05, 0.2, 0.5, 1.0, 0.3, 0.8], dtype=torch.float64).unsqueeze(1)
    lo, hi = c - w, c + w
    crown = b.bound(lo.to(dtype), hi.to(dtype), C=C, method="crown").lower.double()
    alpha = b.bound(lo.to(dtype), hi.to(dtype), C=C, method="alpha-crown", alpha_iters=20).lower.double()
    true_min = _sampled_min(net64, C.double(), lo, hi)
    # float32 has no outward rounding (bounds may exceed the truth by ~1e-6, see the notes)
    tol = 1e-5 if dtype == torch.float32 else 1e-9
    assert bool((alpha <= true_min + tol).all()), (alpha - true_min).max()
    assert bool((alpha >= crown - tol).all())  # keeps the best iterate, starting from CROWN
    # and it does tighten something (otherwise this test would check nothing new)
    assert float((alpha - crown).max()) > 1e-4


def _case_search(net, spec, cfg):
    net = net.float().eval()
    b32 = RecordingBounder(CrownBounder(net, spec.n_in, dtype=torch.float32))
    ref = copy_double(net)
    b64 = RecordingBounder(CrownBounder(ref, spec.n_in, dtype=torch.float64))
    s = CaseSearch(spec.cases[0], net, b32, b64, Confirmer(ref), cfg, deadline=None)
    return s, b32, b64, ref


def copy_double(net):
    import copy
    return copy.deepcopy(net).double().eval()


def _tight_relu_net(seed=2, n=3, width=32):
    """A ReLU net shifted so its sampled minimum is +0.01: certifiable, but not at the root."""
    net = _mlp(n, width, torch.nn.ReLU, seed)
    lo, hi = -np.ones(n), np.ones(n)
    g = torch.Generator().manual_seed(0)
    x = torch.as_tensor(lo) + torch.rand(200_000, n, generator=g, dtype=torch.float64) * 2
    with torch.no_grad():
        m = float(net.double()(x).min())
        net.float()
        net[-1].bias += 0.01 - m
    return net, Spec.all_nonnegative(lo, hi, 1)


def test_alpha_in_bab_is_sound_and_float64_recheck_uses_alpha():
    net, spec = _tight_relu_net()
    cfg = BabConfig(alpha_depth=1, alpha_iters=10)
    s, b32, b64, ref = _case_search(net, spec, cfg)
    out = s.run()
    assert out.verdict == "unsat", out.message
    assert b32.alpha_calls, "the float32 search never used alpha-CROWN"
    # the float64 re-check ran alpha-CROWN and some certificate depends on it
    assert b64.alpha_calls, "no float64 alpha-CROWN re-check"
    assert out.alpha_certified > 0
    # every alpha bound of both stages lies below sampled values of its boxes
    for rec, tol in ((b32, 1e-5), (b64, 1e-9)):
        for lo, hi, lb in rec.alpha_calls[:3]:
            k = min(8, lo.shape[0])
            m = _sampled_min(ref, torch.ones(1, 1, dtype=torch.float64), lo[:k].double(),
                             hi[:k].double(), n=20_000)
            # the bounder's rows are C f (C = identity here): lower - d with d = 0
            assert bool((lb[:k].double() <= m + tol).all())


def test_alpha_reduces_splits_on_the_same_instance():
    """Same instance with and without alpha: with alpha the float32 search must bound
    fewer boxes with CROWN (it splits less), or alpha is not doing anything."""
    net, spec = _tight_relu_net()
    plain, p32, *_ = _case_search(net, spec, BabConfig())
    p = plain.run()
    al, a32, *_ = _case_search(net, spec, BabConfig(alpha_depth=1, alpha_iters=10))
    a = al.run()
    assert p.verdict == a.verdict == "unsat"
    assert a32.crown_boxes < p32.crown_boxes, (a32.crown_boxes, p32.crown_boxes)


def test_alpha_budget_is_never_exceeded():
    net, spec = _tight_relu_net()
    for budget in (7, 40, 150):
        s, *_ = _case_search(net, spec, BabConfig(alpha_depth=0, alpha_iters=10, max_boxes=budget))
        out = s.run()
        assert out.search_boxes <= budget, (budget, out.search_boxes)
        if out.verdict != "unsat":
            assert out.stopped_by == "budget"


def test_alpha_off_is_the_plain_search():
    net, spec = _tight_relu_net()
    a, *_ = _case_search(net, spec, BabConfig())
    b, *_ = _case_search(net, spec, BabConfig(alpha_depth=None, alpha_iters=3, alpha_gap=1.0))
    oa, ob = a.run(), b.run()
    assert (oa.verdict, oa.boxes, oa.search_boxes) == (ob.verdict, ob.boxes, ob.search_boxes)
    assert oa.alpha_boxes == ob.alpha_boxes == 0


def test_alpha_never_certifies_a_known_sat_instance():
    """A ReLU net whose sampled minimum is -1e-3 (a thin violation) and a bump that is
    negative only within ~1e-3 of a point: with alpha on every box, never unsat."""
    net, spec = _tight_relu_net()
    with torch.no_grad():
        net[-1].bias -= 0.011  # sampled minimum now -1e-3
    for depth in (0, 2):
        cfg = VerifyConfig(bab=BabConfig(alpha_depth=depth, alpha_iters=10, max_boxes=4000),
                           attack_restarts=1, attack_steps=1, probe_samples=64)
        res = verify(net, spec, timeout=20, config=cfg)
        assert res.verdict != "unsat", res.summary()
        assert res.certified_fraction < 1.0

    class Bump(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.c = torch.tensor([0.3141, -0.2718])

        def forward(self, x):
            r = (x - self.c).abs().sum(dim=1, keepdim=True)
            return 1.0 - 1.001 * torch.relu(1.0 - 1000.0 * r)

    spec2 = Spec.all_nonnegative(-np.ones(2), np.ones(2), 1)
    cfg = VerifyConfig(bab=BabConfig(alpha_depth=0, alpha_iters=5, max_boxes=3000),
                       attack_restarts=1, attack_steps=1, probe_samples=64)
    res = verify(Bump(), spec2, timeout=20, config=cfg)
    assert res.verdict != "unsat", res.summary()
    if res.verdict == "sat":
        x = torch.as_tensor(res.counterexample.x).unsqueeze(0).double()
        assert float(Bump().double()(x)) <= 0.0


def test_alpha_config_is_checked():
    with pytest.raises(ValueError):
        BabConfig(alpha_depth=-1)
    with pytest.raises(ValueError):
        BabConfig(alpha_iters=0)
    with pytest.raises(ValueError):
        BabConfig(alpha_gap=-0.1)


def test_alpha_on_a_platoon_condition_network_falls_back_and_stays_sound():
    """0.3's alpha-CROWN raises KeyError mid-optimisation on these graphs with IBP
    reference bounds; the bounder retries without them.  The bounds must stay below
    samples and CROWN must still work after the failed attempt."""
    from pathlib import Path
    from corwa_crown.spec.onnx_load import load_onnx
    from corwa_crown.spec.vnnlib import read_vnnlib
    root = Path(__file__).resolve().parents[3] / "vnnlib" / "corwa_platoon"
    case = read_vnnlib(root / "vnnlib" / "relu_cert_lyapunov_3_b9.vnnlib").cases[0]
    for dt in (torch.float32, torch.float64):
        m = load_onnx(str(root / "onnx" / "relu_cert_lyapunov_3.onnx"), check=False, dtype=dt)
        b = CrownBounder(m, m.n_in, dtype=dt)
        lo0 = torch.as_tensor(case.lower, dtype=torch.float64)
        hi0 = torch.as_tensor(case.upper, dtype=torch.float64)
        g = torch.Generator().manual_seed(1)
        c = lo0 + (hi0 - lo0) * torch.rand(4, lo0.shape[0], generator=g, dtype=torch.float64)
        w = 0.1 * (hi0 - lo0)
        lo, hi = torch.maximum(c - w, lo0), torch.minimum(c + w, hi0)
        crown = b.bound(lo.to(dt), hi.to(dt), method="crown").lower.double()
        alpha = b.bound(lo.to(dt), hi.to(dt), method="alpha-crown", alpha_iters=5).lower.double()
        again = b.bound(lo.to(dt), hi.to(dt), method="crown").lower.double()
        assert torch.equal(crown, again)
        ref = load_onnx(str(root / "onnx" / "relu_cert_lyapunov_3.onnx"), check=False, dtype=torch.float64)
        true_min = _sampled_min(ref, torch.eye(crown.shape[1], dtype=torch.float64), lo, hi, n=20_000)
        tol = 1e-5 if dt == torch.float32 else 1e-9
        assert bool((alpha <= true_min + tol).all())
        assert bool((alpha >= crown - tol).all())


@pytest.mark.parametrize("error", [IndexError, KeyError, RuntimeError])
def test_alpha_failure_inside_auto_lirpa_is_alpha_unavailable(monkeypatch, error):
    """Where 0.3's alpha-CROWN breaks (IndexError in _update_optimizable_activations on the
    learned platoon demo's barrier_3 graph; KeyError / RuntimeError elsewhere), the bounder
    raises AlphaUnavailable, which the search turns into plain CROWN, and CROWN still works."""
    from corwa_crown.verify.lirpa_adapter import AlphaUnavailable
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(2, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))
    b = CrownBounder(net, 2)
    lo, hi = torch.zeros(3, 2), torch.full((3, 2), 0.5)
    before = b.bound(lo, hi).lower
    orig = b.lirpa.compute_bounds

    def broken(*a, **k):
        if k.get("method") == "alpha-CROWN":
            raise error("index 1 is out of bounds for dimension 0 with size 1")
        return orig(*a, **k)

    monkeypatch.setattr(b.lirpa, "compute_bounds", broken)
    with pytest.raises(AlphaUnavailable):
        b.bound(lo, hi, method="alpha-crown")
    assert torch.equal(b.bound(lo, hi).lower, before)
