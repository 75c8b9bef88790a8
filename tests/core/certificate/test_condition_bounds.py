"""The condition modules under the project's verifier: CROWN bounds stay below
dense-sampling minima (float32 and float64), and verify() gives the verdicts the
construction forces.  Guards against ops that auto_LiRPA 0.3 mishandles (buffers
in arithmetic, casts of constants) creeping back into nets/ or certificate/."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from corwa_crown.certificate import CertificateConfig, build_conditions, condition_spec
from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.systems import make

torch.set_num_threads(1)


def _conditions(seed: int = 0, zero_h_net: bool = False, **kw):
    sys = make("platoon")
    torch.manual_seed(seed)
    nets = build_platoon_nets(sys)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in nets.parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=g) * 0.2)
        if zero_h_net:  # h = headway prior exactly
            for h in nets.h:
                h.net.body[-1].weight.zero_()
                h.net.body[-1].bias.zero_()
    return sys, nets, build_conditions(sys, nets, CertificateConfig(beta=8.0), **kw)


def _sub_boxes(lo, hi, n, g):
    lo, hi = torch.as_tensor(lo), torch.as_tensor(hi)
    a = lo + torch.rand((n, lo.numel()), generator=g, dtype=torch.float64) * (hi - lo)
    b = lo + torch.rand((n, lo.numel()), generator=g, dtype=torch.float64) * (hi - lo)
    blo, bhi = torch.minimum(a, b), torch.maximum(a, b)
    # one sub-box is the whole box
    blo[0], bhi[0] = lo, hi
    return blo, bhi


def _check_bounds(conds, dtype, tol):
    from corwa_crown.verify.lirpa_adapter import CrownBounder

    g = torch.Generator().manual_seed(0)
    for cond in conds:
        bounder = CrownBounder(cond.module, cond.n_in, dtype=dtype)
        mod = cond.module.to(torch.float64)
        lo, hi = cond.boxes[0]
        blo, bhi = _sub_boxes(lo, hi, 6, g)
        res = bounder.bound(blo.to(dtype), bhi.to(dtype), method="crown")
        for k in range(blo.shape[0]):
            u = torch.rand((3000, cond.n_in), generator=g, dtype=torch.float64)
            pts = blo[k] + u * (bhi[k] - blo[k])
            with torch.no_grad():
                mn = mod(pts).min(0).values
            lb = res.lower[k].to(torch.float64)
            assert bool(torch.all(lb <= mn + tol * (1 + mn.abs()))), (cond.name, k, lb, mn)
        mod.float()


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-4), (torch.float64, 1e-9)])
def test_crown_bounds_sound_on_the_composite_conditions(dtype, tol):
    """The conditions with dynamics, policies and guards inside (the others are
    single nets minus constants)."""
    _, _, conds = _conditions(1)
    pick = {"lyapunov_1", "lyapunov_2", "barrier_1", "barrier_2", "domain_2"}
    _check_bounds([c for c in conds if c.name in pick], dtype, tol)


@pytest.mark.slow
@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-4), (torch.float64, 1e-9)])
def test_crown_bounds_sound_on_all_conditions(dtype, tol):
    _, _, conds = _conditions(2)
    _check_bounds(conds, dtype, tol)


def test_verify_verdicts_forced_by_construction():
    from corwa_crown.verify.api import verify

    sys, nets, conds = _conditions(0, zero_h_net=True)
    by = {c.name: c for c in conds}
    # h = headway prior: >= (12 - 5.5 - 1 * (17 - 13)) / 10 = 0.25 > eps0 on the initial set,
    # <= (5 - 5.5) / 10 < 0 on the unsafe strip: both must be certified
    for name in ("barrier_init_1", "barrier_unsafe_2"):
        r = verify(by[name].module, condition_spec(by[name]), timeout=30)
        assert r.verdict == "unsat", (name, r.summary())
    # a level b far below V on most of the initial set: must be falsified
    _, _, tiny = _conditions(0, b=np.full(3, 1e-6))
    c = {x.name: x for x in tiny}["init_level_1"]
    r = verify(c.module, condition_spec(c), timeout=30)
    assert r.verdict == "sat", r.summary()
    x = torch.as_tensor(r.counterexamples[0].x, dtype=torch.float64)[None]
    with torch.no_grad():
        y = c.module.double()(x)
    assert not bool(c.holds(y)[0])
