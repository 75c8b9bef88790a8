"""certificate.barrier_split: the barrier query with the successor's concave headway kink
split into two outputs (BarrierInvariance.enable_split).

The rewrite must be the same claim: min over the two outputs equals the one-output
barrier query at every point (dense sampling in float64 and float32, inside the query's
boxes and outside them), the prior's kink_form reproduces the prior, the verifier still
proves the designed barrier queries and never certifies a deliberately violated one
(whose counterexample also violates the one-output query)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.certificate import build_conditions
from corwa_crown.certificate.conditions import Margins
from corwa_crown.certificate.query import query_config, verify_query
from corwa_crown.certify import build_certificate_nets, load_certify_config
from corwa_crown.scenarios.platoon.nets import HeadwayPrior
from corwa_crown.systems import make
from corwa_crown.train.priors import apply_modal_prior
from corwa_crown.verify.api import VerifyConfig

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def designed():
    cfg = load_certify_config(ROOT / "configs" / "train_platoon.yaml")
    system = make(cfg.system_name, config=cfg.system)
    torch.manual_seed(0)
    nets = build_certificate_nets(system, cfg)
    apply_modal_prior(system, nets, cfg.prior.modal_slack, cfg.prior.modal_delta_floor, cfg.prior.phi_scale)
    return cfg, system, nets


def _pair(designed, certificate=None, **kw):
    cfg, system, nets = designed
    cert = certificate or cfg.certificate
    plain = {c.name: c for c in build_conditions(system, nets, dataclasses.replace(cert, barrier_split=False, **kw))}
    split = {c.name: c for c in build_conditions(system, nets, dataclasses.replace(cert, barrier_split=True, **kw))}
    return plain, split


def _points(c, n, g, dtype, widen=0.0):
    """n samples of the query's boxes, widened by ``widen`` x their width (outside points too)."""
    pts = []
    for lo, hi in c.boxes:
        lo, hi = np.asarray(lo), np.asarray(hi)
        w = hi - lo
        lo_t = torch.as_tensor(lo - widen * w, dtype=torch.float64)
        hi_t = torch.as_tensor(hi + widen * w, dtype=torch.float64)
        pts.append(lo_t + torch.rand(n, len(lo), generator=g, dtype=torch.float64) * (hi_t - lo_t))
    return torch.cat(pts).to(dtype)


def test_headway_prior_kink_form_is_the_prior():
    p = HeadwayPrior(5.0, tau=1.3, margin=0.5, unit=10.0).double()
    g = torch.Generator().manual_seed(0)
    y = torch.rand(50_000, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 12.0, 12.0]) \
        + torch.tensor([0.0, 9.0, 9.0], dtype=torch.float64)
    base, t = p.kink_form(y)
    np.testing.assert_allclose((base - p.kink_coeff() * torch.relu(t)).numpy(), p(y).numpy(), rtol=0, atol=1e-14)
    assert p.kink_coeff() == pytest.approx(0.13)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
@pytest.mark.parametrize("coords", ["modal", "state"])
def test_split_barrier_min_equals_the_one_output_query(designed, dtype, tol, coords):
    """Modal (no guard) and state coordinates (guard max(out, g) on both outputs)."""
    plain, split = _pair(designed, coordinates=coords, guard=True)
    g = torch.Generator().manual_seed(7)
    names = [n for n, c in split.items() if c.kind == "barrier"]
    assert len(names) == 3
    worst = 0.0
    for name in names:
        a, b = plain[name], split[name]
        assert (a.n_out, b.n_out) == (1, 2)
        assert len(a.boxes) == len(b.boxes) and a.input_names == b.input_names
        assert all(np.array_equal(p[0], q[0]) and np.array_equal(p[1], q[1]) for p, q in zip(a.boxes, b.boxes))
        ma, mb = a.module.to(dtype), b.module.to(dtype)
        for widen in (0.0, 0.5):   # the identity holds everywhere, not only on the boxes
            z = _points(b, 4000, g, dtype, widen)
            with torch.no_grad():
                ya, yb = ma(z), mb(z)
            assert ya.shape == (z.shape[0], 1) and yb.shape == (z.shape[0], 2)
            d = float((yb.min(dim=1).values - ya[:, 0]).abs().max())
            worst = max(worst, d)
            # both outputs are really used (otherwise the split would be vacuous)
            arg = yb.argmin(dim=1)
            assert bool((arg == 0).any()) and bool((arg == 1).any())
        ma.float(), mb.float()
    assert worst <= tol, worst


def test_split_query_asks_for_flipped_slopes_and_config_keeps_the_rest(designed):
    plain, split = _pair(designed)
    b = split["barrier_2"]
    assert b.module.bab_hints == {"flip_slopes": True}
    assert getattr(plain["barrier_2"].module, "bab_hints", None) is None
    base = VerifyConfig(threads=1, probe_samples=123)
    cfg = query_config(b, base)
    assert cfg.bab.flip_slopes and cfg.probe_samples == 123 and cfg.threads == 1
    assert not base.bab.flip_slopes                      # the caller's config is not changed
    assert query_config(plain["barrier_2"], base) is base
    assert query_config(b, None).bab.flip_slopes
    # other kinds are untouched by the option
    for name, c in split.items():
        if c.kind != "barrier":
            assert c.n_out == plain[name].n_out


def test_split_needs_a_prior_with_a_kink_form(designed):
    cfg, system, nets = designed
    saved = nets.h[0].prior
    try:
        nets.h[0].prior = torch.nn.Identity()
        with pytest.raises(ValueError, match="kink_form"):
            build_conditions(system, nets, dataclasses.replace(cfg.certificate, barrier_split=True))
    finally:
        nets.h[0].prior = saved


def test_verifier_proves_split_barrier_and_never_certifies_a_violated_one(designed):
    cfg, system, nets = designed
    plain, split = _pair(designed)
    vc = VerifyConfig(threads=1)
    rec, _ = verify_query(split["barrier_1"], 120.0, vc)
    assert rec.verdict == "unsat", rec.message
    # the same query with e_h chosen so that its sampled minimum is -2e-3: a thin violation
    c = plain["barrier_1"]
    g = torch.Generator().manual_seed(3)
    z = _points(c, 50_000, g, torch.float64)
    with torch.no_grad():
        m = float(c.module.double()(z).min())
    c.module.float()
    assert m > 0
    e_h = (m + 2e-3) / system.dt
    bad_cert = dataclasses.replace(cfg.certificate, margins=dataclasses.replace(cfg.certificate.margins, e_h=e_h))
    bad_plain, bad_split = _pair(designed, certificate=bad_cert)
    rec, res = verify_query(bad_split["barrier_1"], 120.0, vc)
    assert rec.verdict == "sat", (rec.verdict, rec.message)
    x = torch.as_tensor(rec.counterexample["x"], dtype=torch.float64).reshape(1, -1)
    with torch.no_grad():
        assert float(bad_plain["barrier_1"].module.double()(x).min()) <= 0.0
