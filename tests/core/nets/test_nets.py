"""Certificate networks: positivity / boundedness / Metzler structure by construction."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from corwa_crown.certificate.checks import check_coupling
from corwa_crown.nets import (BoundedPolicy, fit_nominal_policy, CouplingMatrix, LyapunovNet, MLP, NonnegVector,
                              chain_edges, coupling_edges, imitate)
from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.systems import make

torch.set_num_threads(1)


def _scramble(module: torch.nn.Module, seed: int, scale: float = 2.0) -> None:
    """Random (large) trainable parameters, to test properties 'by construction'."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            if p.requires_grad:
                p.copy_(torch.randn(p.shape, generator=g) * scale)


@pytest.mark.parametrize("act", ["tanh", "relu"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lyapunov_positive_definite(act, seed):
    x_star = [20.0, 15.0]
    V = LyapunovNet(x_star, [20.0, 6.0], hidden=(16, 16), features=8, act=act, eps=0.05).double()
    _scramble(V, seed)
    assert float(V(torch.tensor([x_star], dtype=torch.float64)).detach()) == 0.0
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((5000, 2), generator=g, dtype=torch.float64) * torch.tensor([15.0, 5.0]) + torch.tensor(x_star)
    near = torch.tensor(x_star, dtype=torch.float64) + torch.randn((1000, 2), generator=g, dtype=torch.float64) * 1e-4
    for pts in (x, near):
        v = V(pts)[:, 0]
        z = (pts - torch.tensor(x_star)) / torch.tensor([20.0, 6.0])
        lower = 0.05 * z.abs().sum(1)  # the eps |z|_1 floor of the construction
        assert bool((v > 0).all())
        assert bool((v >= lower - 1e-12).all())
    far = torch.tensor([[1e4, 1e4]], dtype=torch.float64)
    assert float(V(far).detach()) > 100.0  # radially unbounded
    with pytest.raises(ValueError):
        LyapunovNet(x_star, [1.0, 1.0], eps=0.0)


@pytest.mark.parametrize("bound", ["clamp", "tanh"])
def test_policy_bounded_on_samples_and_huge_inputs(bound):
    pi = BoundedPolicy(3, [-5.0], [5.0], hidden=(16, 16), bound=bound, net_scale=1.0).double()
    _scramble(pi, 3, scale=5.0)
    g = torch.Generator().manual_seed(0)
    y = torch.randn((4000, 3), generator=g, dtype=torch.float64) * 20
    huge = torch.cat([y * 1e6, torch.full((4, 3), 1e30, dtype=torch.float64), -torch.full((4, 3), 1e30, dtype=torch.float64)])
    for inp in (y, huge):
        with torch.no_grad():
            u = pi(inp)
        assert u.shape == (inp.shape[0], 1)
        assert bool(torch.isfinite(u).all()) and float(u.min()) >= -5.0 and float(u.max()) <= 5.0
    if bound == "clamp":  # clamp is the exact clip of the raw output
        with torch.no_grad():
            r = pi.raw(y)
            np.testing.assert_allclose(pi(y).numpy(), r.clamp(-5, 5).numpy(), atol=1e-12)
        assert float((r.abs() < 5).float().mean()) > 0.05 and float((r.abs() > 5).float().mean()) > 0.05


def test_policy_starts_as_clipped_prior():
    sys = make("platoon")
    nets = build_platoon_nets(sys)
    y = torch.tensor([[20.0, 15.0, 15.0], [10.0, 20.0, 14.0], [35.0, 10.0, 16.0]])
    u = nets.pi[1](y)[:, 0]
    expect = torch.clamp(0.3 * (y[:, 0] - 20.0) + 1.5 * (y[:, 2] - y[:, 1]), -5, 5)
    np.testing.assert_allclose(u.detach().numpy(), expect.numpy(), atol=1e-5)


@pytest.mark.parametrize("seed", range(5))
def test_coupling_properties_by_construction(seed):
    q, dt = 6, 0.1
    edges = chain_edges(q) + [(5, 2)]  # chain plus one extra lower-triangular edge
    M = CouplingMatrix(q, edges, dt, diag_hi=-0.01)
    _scramble(M, seed, scale=6.0)
    A = M.numpy()
    rep = check_coupling(A, dt, edges, require_hurwitz=True)
    assert rep["metzler"] and rep["order_preserving"] and rep["pattern_ok"] and rep["hurwitz"], rep
    assert rep["lower_triangular"] and rep["diag_max"] < 0 and rep["rho_discrete"] < 1.0
    assert rep["ok"]
    assert np.all(np.diag(A) >= -1.0 / dt) and np.all(np.diag(A) <= -0.01)
    # upsilon-style matrix: diagonal may reach 0, Hurwitz not required
    U = CouplingMatrix(q, edges, dt, diag_hi=0.0, diag_init=-0.5)
    _scramble(U, seed + 10, scale=6.0)
    assert check_coupling(U.numpy(), dt, edges, require_hurwitz=False)["ok"]


def test_checks_detect_violations():
    dt = 0.1
    assert not check_coupling(np.array([[-1.0, -0.1], [0.2, -1.0]]), dt)["metzler"]
    assert not check_coupling(np.array([[-11.0, 0.0], [0.2, -1.0]]), dt)["order_preserving"]
    r = check_coupling(np.array([[-1.0, 2.0], [2.0, -1.0]]), dt)  # Metzler, eigenvalues 1 and -3
    assert r["metzler"] and not r["hurwitz"] and r["spectral_abscissa"] > 0 and not r["ok"]
    assert not check_coupling(np.array([[-1.0, 0.5], [0.0, -1.0]]), dt, edges=[(1, 0)])["pattern_ok"]


def test_coupling_gradients_and_nonneg_vector():
    M = CouplingMatrix(3, chain_edges(3), 0.1)
    M.matrix().sum().backward()
    assert M.diag_param.grad is not None and M.off_param.grad is not None
    d = NonnegVector(3, 0.2)
    _scramble(d, 0, scale=20.0)
    assert bool((d() >= 0).all()) and d().shape == (3,)
    np.testing.assert_allclose(NonnegVector(2, 0.2)().detach().numpy(), [0.2, 0.2], rtol=1e-5)
    with pytest.raises(ValueError):
        CouplingMatrix(3, [(0, 0)], 0.1)


def test_platoon_nets_shapes_and_graph():
    sys = make("platoon")
    nets = build_platoon_nets(sys)
    assert coupling_edges(sys) == [(1, 0), (2, 1)]
    B = 7
    x = torch.stack([sys.operating_box(i).sample(B) for i in range(3)], 1)
    v0 = torch.full((B,), 15.0)
    assert nets.act(sys, x, v0).shape == (B, 3, 1)
    V, h = nets.values(sys, x, v0)
    assert V.shape == (B, 3) and h.shape == (B, 3)
    assert nets.h[0](torch.randn(4, 3)).shape == (4, 1)
    trainable = [n for n, p in nets.named_parameters() if p.requires_grad]
    frozen = [n for n, p in nets.named_parameters() if not p.requires_grad]
    assert trainable and all(("centre" in n or "inv_scale" in n or "u_lo" in n or "u_hi" in n) for n in frozen)


def test_imitation_policy_learns_linear_law():
    sys = make("platoon")
    box = torch.tensor(np.stack([np.r_[sys.initial_box(0).lo, 13.5], np.r_[sys.initial_box(0).hi, 16.5]]),
                       dtype=torch.float32)
    pi = BoundedPolicy(3, [-5.0], [5.0], prior=None, hidden=(32, 32), bound="clamp",
                       centre=box.mean(0).numpy(), scale=(0.5 * (box[1] - box[0])).numpy(), net_scale=1.0)
    g = torch.Generator().manual_seed(0)

    def sampler(n):
        return box[0] + torch.rand((n, 3), generator=g) * (box[1] - box[0])

    def target(y):
        return torch.clamp(sys.nominal_law(y), -5.0, 5.0)

    y0 = sampler(1000)
    mse0 = float(((pi(y0) - target(y0)) ** 2).mean().detach())
    mse = imitate(pi, target, sampler, steps=600, batch=128, lr=1e-2)
    assert mse < 0.02 and mse < 0.05 * mse0, (mse, mse0)


def test_mlp_bias_free_is_zero_at_zero():
    m = MLP(3, 4, (8, 8), act="tanh", bias=False)
    _scramble(m, 0)
    assert float(m(torch.zeros(1, 3)).abs().max().detach()) == 0.0


def test_fit_nominal_policy_tracks_platoon_in_closed_loop():
    sys = make("platoon")
    pols = []
    for i in range(3):
        pol, mse = fit_nominal_policy(sys, i, hidden=(32, 32), steps=600, seed=i)
        assert mse < 0.05, (i, mse)
        pols.append(pol)
    g = torch.Generator().manual_seed(0)
    x = torch.stack([sys.initial_box(i).sample(64, g) for i in range(3)], 1)
    v0 = torch.full((64,), 15.0)
    with torch.no_grad():
        for _ in range(600):
            ws = sys.observations(x, v0[:, None])
            u = torch.stack([pols[i](torch.cat([x[:, i], ws[i]], 1)) for i in range(3)], 1)
            x = sys.step(x, v0, u)
            assert not bool(sys.is_unsafe(x).any())
    assert float((x[..., 0] - 20).abs().max()) < 1.5 and float((x[..., 1] - 15).abs().max()) < 0.5


def test_anchored_policy_is_exact_at_the_equilibrium():
    """pi_anchor: pi(y*) equals the clipped prior at y* for any weights (here random, large)."""
    import torch
    from corwa_crown.nets.factory import NetsConfig
    from corwa_crown.scenarios.platoon.nets import build_platoon_nets
    from corwa_crown.systems import make
    system = make("platoon")
    torch.manual_seed(3)
    free = build_platoon_nets(system, NetsConfig(pi_net_scale=1.0))
    nets = build_platoon_nets(system, NetsConfig(pi_net_scale=1.0, pi_anchor=True))
    for pol in list(nets.pi) + list(free.pi):
        with torch.no_grad():
            for p in pol.net.parameters():
                p.add_(torch.randn_like(p))
    y_star = torch.tensor([[system.cfg.s_star, system.cfg.v_star, system.cfg.v_star]])
    for i in range(system.q):
        target = system.nominal_local(i, y_star)
        assert torch.equal(nets.pi[i](y_star), target)
        assert not torch.equal(free.pi[i](y_star), target)  # the anchor is what makes it exact
