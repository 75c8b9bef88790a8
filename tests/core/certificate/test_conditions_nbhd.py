"""Neighbourhood-input Lyapunov functions V_i(y_i), y_i = (s_i, v_i, v_pred).

The condition modules are compared with a numpy re-derivation of the formulas in
docs/theory.md (section 5.9: every V_i(x_i) reads V_i(y_i), the Lyapunov query
steps the predecessor too); the networks are black boxes evaluated in float64.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from corwa_crown.certificate import CertificateConfig, Margins, build_conditions
from corwa_crown.certificate.levels import init_set_maxima
from corwa_crown.nets import NetsConfig
from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.systems import make
from corwa_crown.train.priors import apply_lyapunov_prior

torch.set_num_threads(1)
T = 0.1


def _nets(seed: int):
    sys = make("platoon")
    torch.manual_seed(seed)
    nets = build_platoon_nets(sys, NetsConfig(V_input="neighbourhood", V_quad_rank=3, V_quad="square"))
    g = torch.Generator().manual_seed(seed + 7)
    with torch.no_grad():
        for p in nets.parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=g) * 0.3)
    return sys, nets


def _step(x, w, u):
    return np.stack([x[:, 0] + T * (w - x[:, 1]), x[:, 1] + T * u], axis=1)


@pytest.mark.parametrize("guard", [True, False])
def test_neighbourhood_modules_match_numpy(guard):
    sys, nets = _nets(3)
    m = Margins(e_V=0.01, e_h=0.02, eps0=0.03, unsafe=0.04, domain=0.05, init_level=0.06, goal=0.07)
    cfg = CertificateConfig(beta=40.0, guard=guard, margins=m)
    conds = build_conditions(sys, nets, cfg)
    nets = nets.double()
    for c in conds:
        c.module.double()
    co = conds[0].module.coeffs.get()
    L, U, d, b, c = co["Lambda"], co["Upsilon"], co["delta"], co["b"], co["c"]
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)
    V = lambda j, y: nets.V[j](t(y)).detach().numpy()[:, 0]
    h = lambda j, y: nets.h[j](t(y)).detach().numpy()[:, 0]
    pi = lambda j, y: nets.pi[j](t(y)).detach().numpy()[:, 0]
    col = np.column_stack

    def guarded(out, gs, on):
        if not (guard and on):
            return out
        gm = np.max(np.stack(gs, 1), axis=1)
        return np.maximum(out, gm[:, None] if out.ndim == 2 else gm)

    gen = torch.Generator().manual_seed(0)
    seen = set()
    for cond in conds:
        z = cond.sample(1500, gen, torch.float64)
        y = cond(z).detach().numpy()
        zn, i, k = z.numpy(), cond.agent, cond.kind
        x = zn[:, 0:2]
        if k in ("lyapunov", "barrier"):
            if i == 0:
                w, wn = zn[:, 2], zn[:, 2] + T * zn[:, 3]
                gs, extra_v, extra_h = [V(0, col([x, w])) - b[0]], 0.0, 0.0
            else:
                xp, wp = zn[:, 2:4], zn[:, 4]
                yp = col([xp, wp])
                w = xp[:, 1]
                wn = _step(xp, wp, pi(i - 1, yp))[:, 1]
                gs = [V(i, col([x, w])) - b[i], V(i - 1, yp) - b[i - 1]]
                extra_v, extra_h = T * L[i, i - 1] * V(i - 1, yp), T * U[i, i - 1] * h(i - 1, yp)
            yi = col([x, w])
            xn = _step(x, w, pi(i, yi))
            if k == "lyapunov":
                ref = (1 + T * L[i, i]) * V(i, yi) + extra_v + T * d[i] - T * m.e_V - V(i, col([xn, wn]))
            else:
                ref = h(i, col([xn, wn])) - (1 + T * U[i, i]) * h(i, yi) - extra_h - T * m.e_h
            ref = guarded(ref, gs, True)
        elif k == "barrier_init":
            ref = h(i, zn) - m.eps0
        elif k == "barrier_unsafe":
            ref = guarded(-h(i, zn) - m.unsafe, [V(i, zn) - b[i]], True)
        elif k == "domain":
            xn = _step(x, zn[:, 2], pi(i, zn))
            ref = col([xn[:, 0], 40.0 - xn[:, 0], xn[:, 1] - 9.0, 21.0 - xn[:, 1]]) - m.domain
            ref = guarded(ref, [V(i, zn) - b[i]], True)
        elif k == "init_level":
            ref = b[i] - V(i, zn) - m.init_level
        elif k == "goal":
            ref = V(i, zn) - c[i] - m.goal
        np.testing.assert_allclose(y, ref.reshape(y.shape), rtol=1e-9, atol=1e-9, err_msg=cond.name)
        seen.add(k)
    assert len(seen) == 7


def test_neighbourhood_layouts():
    sys, nets = _nets(0)
    by = {c.name: c for c in build_conditions(sys, nets, CertificateConfig())}
    assert by["lyapunov_1"].input_names == by["barrier_1"].input_names and by["lyapunov_1"].n_in == 4
    assert by["lyapunov_2"].input_names == by["barrier_2"].input_names and by["lyapunov_2"].n_in == 5
    assert by["init_level_2"].n_in == 3 and by["goal_3"].n_in == 3
    # init level: X_I x W_I; goal: w in the predecessor's goal speed range (leader: its speed range)
    (lo, hi), = by["init_level_2"].boxes
    assert list(lo) == [12.0, 13.0, 13.0] and list(hi) == [28.0, 17.0, 17.0]
    assert {(b[0][2], b[1][2]) for b in by["goal_1"].boxes} == {(13.5, 16.5)}
    assert {(b[0][2], b[1][2]) for b in by["goal_2"].boxes} == {(12.5, 17.5)}


def test_neighbourhood_prior_vanishes_on_shifted_equilibria():
    """The eigen prior on y: V = 0 at (x*, w*), and along the shifted equilibria
    (follower cruising at its predecessor's speed with the nominal law's spacing)
    V grows only through the down-weighted marginal row."""
    sys, nets = _nets(1)
    apply_lyapunov_prior(sys, nets, 1.0, 0.0, marginal_scale=0.0)
    cfg = sys.cfg
    ws = np.linspace(13.5, 16.5, 7)
    s_e = cfg.s_star + cfg.nominal.headway * (ws - cfg.v_star)  # nominal law: u = 0 there
    y = torch.as_tensor(np.column_stack([s_e, ws, ws]), dtype=torch.float32)
    with torch.no_grad():
        u = sys.nominal_local(1, y)
        v = nets.V[1](y).numpy()[:, 0]
        v_off = nets.V[1](y + torch.tensor([[3.0, 0.0, 0.0]])).numpy()[:, 0]
    assert np.allclose(u.numpy(), 0.0, atol=1e-5)
    eps_part = nets.V[1].eps * np.abs(nets.V[1].norm(y).numpy()).sum(axis=1)
    np.testing.assert_allclose(v, eps_part, atol=1e-5)  # only eps |z|_1 remains
    yo = y + torch.tensor([[3.0, 0.0, 0.0]])
    eps_off = nets.V[1].eps * np.abs(nets.V[1].norm(yo).numpy()).sum(axis=1)
    assert np.all(v_off - eps_off > 1e-3)  # the quadratic part sees a spacing error
    m = init_set_maxima(sys, nets, per_dim=5)
    assert m.shape == (3,) and np.all(m > 0)
