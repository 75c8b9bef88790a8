"""Condition modules compute exactly the formulas of docs/theory.md.

Reference: the networks V_i, h_i, pi_i are evaluated as black boxes (float64),
while the platoon dynamics, the neighbour wiring, couplings, guards and margins
are re-derived here in numpy from the formulas, independent of the modules.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from corwa_crown.certificate import (KINDS, check_all, check_domains, CertificateConfig, Margins,
                                     build_conditions, check_levels, condition_spec, goal_levels, steps_to_goal)
from corwa_crown.scenarios.platoon.setup import load_platoon_setup
from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.systems import Box, make

torch.set_num_threads(1)
T = 0.1


def _setup(seed: int, guard: bool, margins: Margins | None = None):
    sys = make("platoon")
    torch.manual_seed(seed)
    nets = build_platoon_nets(sys)
    g = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():  # move away from the initial values so every term matters
        for name, p in nets.named_parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=g) * 0.3)
    # beta large enough that a good share of sampled points lies inside D, so the
    # guarded formulas are exercised where the guard is inactive
    cfg = CertificateConfig(beta=40.0, guard=guard, margins=margins or Margins(
        e_V=0.01, e_h=0.02, eps0=0.03, unsafe=0.04, domain=0.05, init_level=0.06, goal=0.07))
    conds = build_conditions(sys, nets, cfg)
    nets = nets.double()
    for c in conds:
        c.module.double()
    return sys, nets, cfg, conds


IN_D: list = []  # share of reference points inside D, per guarded evaluation


def _reference(cond, z, nets, L, U, delta, b, c, m: Margins, guard: bool):
    i, kind = cond.agent, cond.kind
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)
    V = lambda j, x: nets.V[j](t(x)).detach().numpy()[:, 0]
    h = lambda j, y: nets.h[j](t(y)).detach().numpy()[:, 0]
    pi = lambda j, y: nets.pi[j](t(y)).detach().numpy()[:, 0]

    def step(x, w, u):  # s+ = s + T (v_pred - v), v+ = v + T u
        return np.stack([x[:, 0] + T * (w - x[:, 1]), x[:, 1] + T * u], axis=1)

    def guarded(out, gs):
        gmax = np.max(np.stack(gs, 1), axis=1)
        IN_D.append(float(np.mean(gmax <= 0)))
        if not guard:
            return out
        return np.maximum(out, gmax[:, None] if out.ndim == 2 else gmax)

    x = z[:, 0:2]
    if kind == "lyapunov":
        if i == 0:
            w = z[:, 2]
            extra, gs = 0.0, [V(0, x) - b[0]]
        else:
            xp = z[:, 2:4]
            w = xp[:, 1]
            extra = T * L[i, i - 1] * V(i - 1, xp)
            gs = [V(i, x) - b[i], V(i - 1, xp) - b[i - 1]]
        xn = step(x, w, pi(i, np.column_stack([x, w])))
        out = (1 + T * L[i, i]) * V(i, x) + extra + T * delta[i] - T * m.e_V - V(i, xn)
        return guarded(out, gs)
    if kind == "barrier":
        if i == 0:
            v0, a0 = z[:, 2], z[:, 3]
            w, wn = v0, v0 + T * a0
            extra, gs = 0.0, [V(0, x) - b[0]]
        else:
            xp, wp = z[:, 2:4], z[:, 4]
            w = xp[:, 1]
            yp = np.column_stack([xp, wp])
            wn = step(xp, wp, pi(i - 1, yp))[:, 1]
            extra = T * U[i, i - 1] * h(i - 1, yp)
            gs = [V(i, x) - b[i], V(i - 1, xp) - b[i - 1]]
        y = np.column_stack([x, w])
        xn = step(x, w, pi(i, y))
        out = h(i, np.column_stack([xn, wn])) - (1 + T * U[i, i]) * h(i, y) - extra - T * m.e_h
        return guarded(out, gs)
    if kind == "barrier_init":
        return h(i, z) - m.eps0
    if kind == "barrier_unsafe":
        return guarded(-h(i, z) - m.unsafe, [V(i, x) - b[i]])
    if kind == "domain":
        xn = step(x, z[:, 2], pi(i, z))
        lo, hi = np.array([0.0, 9.0]), np.array([40.0, 21.0])
        out = np.column_stack([xn[:, 0] - lo[0], hi[0] - xn[:, 0], xn[:, 1] - lo[1], hi[1] - xn[:, 1]]) - m.domain
        return guarded(out, [V(i, x) - b[i]])
    if kind == "init_level":
        return b[i] - V(i, x) - m.init_level
    if kind == "goal":
        return V(i, x) - c[i] - m.goal
    raise AssertionError(kind)


@pytest.mark.parametrize("guard", [True, False])
@pytest.mark.parametrize("seed", [0, 1])
def test_modules_match_numpy_formulas(guard, seed):
    sys, nets, cfg, conds = _setup(seed, guard)
    # the frozen constants were read from the float32 nets; they must equal the
    # nets' values, and the formulas below use exactly those constants
    fixed = conds[0].module.coeffs.get()
    L, U, d = fixed["Lambda"], fixed["Upsilon"], fixed["delta"]
    np.testing.assert_allclose(L, nets.Lambda.numpy(), atol=1e-6)
    np.testing.assert_allclose(U, nets.Upsilon.numpy(), atol=1e-6)
    np.testing.assert_allclose(d, nets.delta.numpy(), atol=1e-6)
    c = np.linalg.solve(-L, d)
    b = cfg.beta * c
    assert {k.kind for k in conds} == set(KINDS) and len(conds) == 3 * len(KINDS)
    g = torch.Generator().manual_seed(seed)
    n_guard_active = 0
    for cond in conds:
        z = cond.sample(2000, g, torch.float64)
        y = cond(z).detach().numpy()
        ref = _reference(cond, z.numpy(), nets, L, U, d, b, c, cfg.margins, guard and cond.module.guard)
        ref = ref.reshape(y.shape)
        np.testing.assert_allclose(y, ref, rtol=1e-9, atol=1e-9, err_msg=cond.name)
        n_guard_active += int(cond.module.guard)
        if cond.kind in ("lyapunov", "barrier", "domain"):
            assert IN_D[-1] > 0.004, (cond.name, IN_D[-1])  # >= 8 of 2000 points
    assert n_guard_active == (12 if guard else 0)


def test_guard_only_relaxes_outside_domain():
    """Guarded output = max(out, g): >= out everywhere, > 0 outside D, same sign inside D."""
    sys, nets, cfg, conds = _setup(0, guard=True)
    _, _, _, raw = _setup(0, guard=False)
    b = conds[0].module.coeffs.get()["b"]
    g = torch.Generator().manual_seed(5)
    for cg, cr in zip(conds, raw):
        if cg.kind != "lyapunov" or cg.agent != 1:
            continue
        z = cg.sample(2000, g, torch.float64)
        yg, yr = cg(z).detach(), cr(z).detach()
        in_D = (nets.V[1](z[:, 0:2])[:, 0] <= b[1]) & (nets.V[0](z[:, 2:4])[:, 0] <= b[0])
        assert bool(torch.all(yg >= yr - 1e-12))
        assert int(in_D.sum()) > 20
        # inside D (g <= 0) the guard never changes the verdict, and where out >= g
        # it changes nothing (max(out, g) = g + relu(out - g): equal up to rounding)
        np.testing.assert_array_equal((yg[in_D] > 0).numpy(), (yr[in_D] > 0).numpy())
        gval = torch.maximum(nets.V[1](z[:, 0:2]) - b[1], nets.V[0](z[:, 2:4]) - b[0]).detach()
        keep = in_D & (yr[:, 0] >= gval[:, 0])
        assert int(keep.sum()) > 10
        np.testing.assert_allclose(yg[keep].numpy(), yr[keep].numpy(), rtol=0, atol=1e-12)
        assert bool(torch.all(yg[~in_D] > 0))          # outside D the condition is vacuous


def test_live_coefficients_match_frozen_and_carry_gradients():
    sys = make("platoon")
    torch.manual_seed(0)
    nets = build_platoon_nets(sys)
    cfg = CertificateConfig()
    frozen = build_conditions(sys, nets, cfg)
    live = build_conditions(sys, nets, cfg, live=True)
    g = torch.Generator().manual_seed(0)
    total = 0.0
    for f, lv in zip(frozen, live):
        z = f.sample(200, g)
        np.testing.assert_allclose(f(z).detach().numpy(), lv(z).detach().numpy(), rtol=1e-5, atol=1e-5)
        total = total + lv.violation(z).mean() + (-lv(z)).relu().mean()
    total.backward()
    assert nets.Lambda.diag_param.grad is not None and float(nets.Lambda.diag_param.grad.abs().sum()) > 0
    assert nets.delta.param.grad is not None and float(nets.delta.param.grad.abs().sum()) > 0
    # frozen modules hold no reference to the coupling parameters
    names = {n for n, _ in frozen[0].module.named_parameters()}
    assert not any("Lambda" in n or "delta" in n for n in names)


def test_layouts_inputs_and_boxes():
    sys = make("platoon")
    conds = build_conditions(sys, build_platoon_nets(sys))
    by = {c.name: c for c in conds}
    assert by["lyapunov_1"].input_names == ["s_1", "v_1", "v_0"]
    assert by["lyapunov_3"].input_names == ["s_3", "v_3", "s_2", "v_2"]
    assert by["barrier_1"].input_names == ["s_1", "v_1", "v_0", "a_0"]
    assert by["barrier_2"].input_names == ["s_2", "v_2", "s_1", "v_1", "v_0"]
    assert by["domain_2"].input_names == ["s_2", "v_2", "v_1"] and by["domain_2"].n_out == 4
    assert all(2 <= c.n_in <= 6 for c in conds)
    np.testing.assert_allclose(by["barrier_1"].boxes[0][0], [0.0, 9.0, 13.5, -1.0])
    np.testing.assert_allclose(by["barrier_1"].boxes[0][1], [40.0, 21.0, 16.5, 1.0])
    np.testing.assert_allclose(by["barrier_unsafe_2"].boxes[0][1], [5.0, 21.0, 21.0])
    np.testing.assert_allclose(by["barrier_init_1"].boxes[0][0], [12.0, 13.0, 13.5])
    assert len(by["goal_1"].boxes) == 4 and by["goal_1"].n_in == 2
    for c in conds:
        y = c(c.sample(5))
        assert y.shape == (5, c.n_out)


def test_condition_spec_matches_condition():
    sys = make("platoon")
    conds = build_conditions(sys, build_platoon_nets(sys))
    g = torch.Generator().manual_seed(0)
    for c in conds:
        spec = condition_spec(c)
        assert spec.n_in == c.n_in and spec.n_out == c.n_out and len(spec.cases) == len(c.boxes)
        for case, (lo, hi) in zip(spec.cases, c.boxes):
            np.testing.assert_array_equal(case.lower, lo)
            np.testing.assert_array_equal(case.upper, hi)
        z = c.sample(300, g, torch.float64)
        y = c.module.double()(z).detach()
        viol = spec.is_violation(z.numpy(), y.numpy())
        np.testing.assert_array_equal(viol, ~c.holds(y).numpy())
        c.module.float()


def test_levels_and_steps_to_goal():
    L = np.array([[-2.0, 0.0, 0.0], [0.5, -1.0, 0.0], [0.0, 0.3, -0.5]])
    d = np.array([0.1, 0.2, 0.05])
    c = goal_levels(L, d)
    np.testing.assert_allclose(L @ c + d, 0.0, atol=1e-12)
    assert np.all(c >= 0)
    assert check_levels(L, d, 2.0 * c)["ok"] and check_levels(L, d, 2.0 * c)["b_ge_c"]
    assert not check_levels(L, d, 0.5 * c)["ok"]
    k1 = steps_to_goal(L, d, 4.0 * c, 0.1, 0.01)
    k2 = steps_to_goal(L, d, 4.0 * c, 0.1, 0.001)
    assert k1 is not None and k2 is not None and 0 < k1 < k2
    # brute-force the comparison system from its worst start b
    P = np.eye(3) + 0.1 * L
    z = 4.0 * c
    for _ in range(k1):
        z = P @ z + 0.1 * d
    assert np.all(z <= c + 0.01 + 1e-12)


def test_config_file_builds_conditions(tmp_path):
    import pathlib
    root = pathlib.Path(__file__).resolve().parents[3]
    setup = load_platoon_setup(root / "configs" / "platoon.yaml")
    assert setup.certificate.beta == 4.0 and setup.certificate.margins.eps0 == 0.01
    assert setup.nets.hidden == [16, 16]
    bad = tmp_path / "p.yaml"
    bad.write_text("certificate:\n  beta: 0.5\n")
    with pytest.raises(ValueError, match="beta"):
        load_platoon_setup(bad)
    bad.write_text("certificate:\n  kinds: [lyapunov, nonsense]\n")
    with pytest.raises(ValueError, match="nonsense"):
        load_platoon_setup(bad)


def test_explicit_levels_are_used_and_side_conditions():
    sys = make("platoon")
    torch.manual_seed(0)
    nets = build_platoon_nets(sys)
    b = np.array([3.0, 2.0, 1.0])
    c_hat = np.array([0.5, 0.6, 0.7])
    conds = {x.name: x for x in build_conditions(sys, nets, CertificateConfig(margins=Margins(eps0=0.0)),
                                                 b=b, c=c_hat)}
    z = conds["init_level_2"].sample(50)
    np.testing.assert_allclose((conds["init_level_2"](z) + nets.V[1](z)).detach().numpy(), 2.0, atol=1e-5)
    z = conds["goal_3"].sample(50)
    np.testing.assert_allclose((nets.V[2](z) - conds["goal_3"](z)).detach().numpy(), 0.7, atol=1e-5)
    with pytest.raises(ValueError, match="live"):
        build_conditions(sys, nets, live=True, b=b)
    L, U, d = nets.Lambda.numpy(), nets.Upsilon.numpy(), nets.delta.numpy()
    rep = check_all(L, U, d, 4.0 * goal_levels(L, d), sys.dt, edges=[(1, 0), (2, 1)])
    assert rep["ok"], rep
    bad = check_all(L, U, d, 4.0 * goal_levels(L, d), sys.dt, c_hat=0.5 * goal_levels(L, d))
    assert not bad["ok"] and not bad["levels"]["c_hat_ge_c"]
    dom = check_domains(sys)
    assert dom["ok"], dom


def test_check_domains_detects_bad_observation_box():
    sys = make("platoon")

    class Shrunk(type(sys)):
        def observation_box(self, i):
            return Box(np.array([14.0]), np.array([16.0])) if i == 1 else super().observation_box(i)

    bad = Shrunk(sys.cfg)
    rep = check_domains(bad)
    assert not rep["ok"] and not rep["observation_ok"] and "agent 2" in rep["failures"][0]
