"""Continuous-time robot plant under sampled-data control, the sound bound eta that
carries the robot queries over to it, and the paper's Theorem 3 constants (issue #6)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.margins import Constant, combine_theorem3, sampled_data_bound, theorem3_formula
from corwa_crown.scenarios.robots.queries import build_queries, prior_twist
from corwa_crown.scenarios.robots.theorem3 import (lyapunov_gradient_bound, mlp_lipschitz_bound,
                                                   robot_theorem3_margins)
from corwa_crown.nets.lyapunov import LyapunovNet
from corwa_crown.nets.mlp import MLP
from corwa_crown.scenarios.robots.policy import team_policies
from corwa_crown.scenarios.robots.metrics import simulate
from corwa_crown.systems.base import Box
from corwa_crown.scenarios.robots.system import RobotTeamConfig, RobotTeamSystem
from corwa_crown.scenarios.robots.policy import twist_clamp
from corwa_crown.scenarios.robots.system import wheels_for_twist
from corwa_crown.scenarios.robots.continuous import SampledRobotTeam, period_mean_deviation
from corwa_crown.scenarios.robots.nominal import policies_controller

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def system():
    return RobotTeamSystem()


def _random_team(system, B, g, spread=1.5):
    """Joint states with robots close together (neighbours present, drift active)."""
    x = torch.zeros((B, system.q, 3), dtype=torch.float64)
    x[..., :2] = torch.tensor([10.0, 0.0], dtype=torch.float64) + spread * (2 * torch.rand((B, system.q, 2), generator=g,
                                                                                          dtype=torch.float64) - 1)
    x[..., 2] = math.pi * (2 * torch.rand((B, system.q), generator=g, dtype=torch.float64) - 1)
    return x


def _policy_twists(system, cfg, B, g, extreme=False):
    """World twists in the policy's envelope: the octagon |v_x|, |v_y| <= v_box,
    |v_x| + |v_y| <= v_sum (twist_clamp of a uniform draw from the box), |omega| <= omega_max;
    extreme: a random vertex of the octagon and omega = +-omega_max."""
    u = 2 * torch.rand((B, system.q, 3), generator=g, dtype=torch.float64) - 1
    if extreme:
        u = torch.sign(u)
        a, b = cfg.v_box, cfg.v_sum - cfg.v_box
        swap = torch.rand((B, system.q, 1), generator=g, dtype=torch.float64) < 0.5
        mag = torch.where(swap, torch.tensor([b, a], dtype=torch.float64), torch.tensor([a, b], dtype=torch.float64))
        return torch.cat([u[..., :2] * mag, u[..., 2:] * cfg.omega_max], -1)
    v = twist_clamp((u[..., :2] * cfg.v_box).reshape(-1, 2), cfg.v_box, cfg.v_sum).reshape(B, system.q, 2)
    return torch.cat([v, u[..., 2:] * cfg.omega_max], -1)


def test_continuous_plant_integrates_accurately_and_reduces_to_euler_without_rotation_or_drift():
    fine = SampledRobotTeam(substeps=80)
    coarse = SampledRobotTeam()
    g = torch.Generator().manual_seed(0)
    x = _random_team(coarse, 64, g)
    u = wheels_for_twist(coarse, x, _policy_twists(coarse, RobotCertConfig(), 64, g))
    d = (coarse.step(x, None, u) - fine.step(x, None, u)).abs().max()
    assert float(d) < 1e-10
    # omega = 0 and no interaction: the twist is constant over the period, so the flow is Euler
    quiet = RobotTeamConfig(interaction_gain=0.0)
    tw = _policy_twists(coarse, RobotCertConfig(), 64, g)
    tw[..., 2] = 0.0
    u0 = wheels_for_twist(coarse, x, tw)
    torch.testing.assert_close(SampledRobotTeam(quiet).step(x, None, u0), RobotTeamSystem(quiet).step(x, None, u0),
                               rtol=0, atol=1e-12)
    # with rotation it is not Euler: the sampled-data deviation is real
    assert float((coarse.step(x, None, u) - RobotTeamSystem().step(x, None, u)).abs().max()) > 1e-5


@pytest.mark.parametrize("extreme", [False, True])
def test_eta_bounds_the_period_mean_deviation_on_dense_samples(system, extreme):
    cfg = RobotCertConfig()
    sd = sampled_data_bound(system, cfg)
    vbar = math.hypot(cfg.v_box, cfg.v_sum - cfg.v_box)   # the octagon's largest ||v|| (a vertex)
    assert sd.kind == "bound" and sd.eta == pytest.approx(0.5 * system.dt * cfg.omega_max * vbar)
    cont = SampledRobotTeam()
    g = torch.Generator().manual_seed(1 + int(extreme))
    K, k = system.n_slots, system.cfg.interaction_gain
    x = _random_team(cont, 20000, g)
    tw = _policy_twists(cont, cfg, 20000, g, extreme)
    x1 = cont.step(x, None, wheels_for_twist(cont, x, tw))
    dev = period_mean_deviation(cont, x, tw).abs()
    torch.testing.assert_close(dev, ((x1[..., :2] - x[..., :2]) / system.dt - tw[..., :2]).abs())
    # the queries' drift input: D_K widened by eta, per axis
    assert float(dev.max()) <= K * k + sd.eta + 1e-12
    # the rotation part alone (no interaction): within eta, and eta is nearly attained
    quiet = SampledRobotTeam(RobotTeamConfig(interaction_gain=0.0))
    xq = quiet.step(x, None, wheels_for_twist(quiet, x, tw))
    rot = ((xq[..., :2] - x[..., :2]) / system.dt - tw[..., :2]).norm(dim=-1)
    assert float(rot.max()) <= sd.eta + 1e-12
    if extreme:
        assert float(rot.max()) > 0.98 * sd.eta
    # one period's reach
    assert float((x1[..., :2] - x[..., :2]).norm(dim=-1).max()) <= sd.step_reach + 1e-12


def test_sampled_plant_model_widens_drift_inputs_and_grows_the_unsafe_set(system):
    cert_s = RobotCertificate(system, RobotCertConfig(plant_model="sampled"))
    cert_e = RobotCertificate(system, RobotCertConfig(plant_model="euler"))
    sd = sampled_data_bound(system, cert_s.cfg)
    qs = {q.name: q for q in build_queries(cert_s, agnostic_barrier=True)}
    qe = {q.name: q for q in build_queries(cert_e, agnostic_barrier=True)}
    assert qs.keys() == qe.keys()
    b_s, b_e = qs["barrier_decrease"].boxes[0], qe["barrier_decrease"].boxes[0]
    np.testing.assert_allclose(np.asarray(b_s[1])[4:] - np.asarray(b_e[1])[4:], sd.eta, atol=1e-12)
    np.testing.assert_allclose(np.asarray(b_s[1])[:4], np.asarray(b_e[1])[:4])
    for name in qs:
        if name.startswith("lyap_leader"):
            np.testing.assert_allclose(np.asarray(qs[name].boxes[0][1])[2:] - np.asarray(qe[name].boxes[0][1])[2:],
                                       sd.eta, atol=1e-12)
        if name.startswith("lyap_follower"):   # w = d - v_0: the follower's and the leader's eta
            np.testing.assert_allclose(np.asarray(qs[name].boxes[0][1])[2:] - np.asarray(qe[name].boxes[0][1])[2:],
                                       2 * sd.eta, atol=1e-12)
    us, ue = qs["barrier_unsafe"].boxes, qe["barrier_unsafe"].boxes
    assert len(us) == len(ue)
    for (lo_s, hi_s), (lo_e, hi_e) in zip(us, ue):
        assert np.all(np.asarray(lo_s) <= np.asarray(lo_e)) and np.all(np.asarray(hi_s) >= np.asarray(hi_e))
    # a point just outside the grown set is at L-inf distance >= reach from every unsafe point
    pts = cert_s.geom.X.sample(20000, torch.Generator().manual_seed(3), torch.float64).numpy()
    grown = np.zeros(len(pts), bool)
    for lo, hi in us:
        grown |= np.all((pts >= lo) & (pts <= hi), axis=1)
    assert np.all(cert_s.geom.linf_to_unsafe(pts[~grown]) >= sd.step_reach - 1e-9)
    # inside the boxes, the module's guard drops exactly the points off the grown discs and strips
    m = qs["barrier_unsafe"].module
    assert m.grow == pytest.approx(sd.step_reach)
    with torch.no_grad():
        h = cert_s.h(torch.tensor(pts, dtype=torch.float32)).double().numpy()[:, 0]
        out = m(torch.tensor(pts, dtype=torch.float32)).double().numpy()[:, 0]
    off = out > -h - cert_s.cfg.unsafe_margin + 1e-6     # the guard term decides
    assert off.sum() > 1000 and np.all(cert_s.geom.distance_to_unsafe(pts[grown & off]) >= sd.step_reach - 1e-4)
    with pytest.raises(ValueError, match="plant_model"):
        RobotCertConfig(plant_model="rk4")


def test_certified_policy_on_the_continuous_plant_keeps_h_nonnegative(system):
    """The barrier verdicts are policy-agnostic: any encoder (here an untrained one) on the
    continuous plant keeps every robot's h >= 0 at every sample from the nominal start."""
    cont = SampledRobotTeam()
    cert = RobotCertificate(cont, RobotCertConfig(), encoder="deepsets", seed=3)
    pols = team_policies(cont, cert.core, cert.cfg)
    x0 = cont.initial_states(6, torch.Generator().manual_seed(0))
    r = simulate(cont, policies_controller(cont, pols), x0=x0, n_steps=500)
    pos = torch.as_tensor(r.states[..., :2]).reshape(-1, 2)
    with torch.no_grad():
        h = cert.h(pos.float()).double()
    assert float(h.min()) >= 0.0
    # and between samples: h >= 0 means L-inf distance >= h_margin > one period's reach
    assert cert.cfg.h_margin > sampled_data_bound(cont, cert.cfg).step_reach


# -- Theorem 3 ---------------------------------------------------------------------------------
def test_theorem3_formula_and_soundness_flag():
    assert theorem3_formula(0.1, 2.0, 3.0, 0.5, 4.0, 0.2) == pytest.approx(0.5 * 0.1 * (0.5 * 2.0 + 4.0) * 3.0 + 0.1)
    b = lambda v: Constant(v, "bound", "test")  # noqa: E731
    consts = {k: b(1.0) for k in ("M_x", "L_x", "L_V", "L_Vdot", "L_h", "L_hdot", "eps_hat")}
    m = combine_theorem3(0.05, consts)
    assert m.sound and m.e_V == pytest.approx(0.5 * 0.05 * 2.0 + 1.0) and m.e_h == m.e_V
    consts["eps_hat"] = Constant(0.3, "estimate", "grid")
    m = combine_theorem3(0.05, consts)
    assert not m.sound and "eps_hat" in m.note
    with pytest.raises(ValueError, match="missing"):
        combine_theorem3(0.05, {"M_x": b(1.0)})
    with pytest.raises(ValueError, match="kind"):
        Constant(1.0, "guess", "")


@pytest.mark.parametrize("quad,phi", [("square", "square"), ("abs", "abs")])
def test_gradient_and_lipschitz_bounds_hold_on_dense_samples(quad, phi):
    torch.manual_seed(0)
    V = LyapunovNet([0.3, -0.2], [2.0, 0.5], hidden=(16, 16), features=4, eps=0.05, quad=quad, phi=phi).double()
    box = Box(np.array([-1.0, -2.0]), np.array([2.0, 1.0]))
    x = box.sample(20000, torch.Generator().manual_seed(1), torch.float64).requires_grad_(True)
    (gr,) = torch.autograd.grad(V(x).sum(), x)
    assert float(gr.norm(dim=1).max()) <= lyapunov_gradient_bound(V, box)
    mlp = MLP(3, 2, (16, 16), centre=[1.0, 0.0, 0.0], scale=[2.0, 1.0, 0.5]).double()
    a = torch.randn(5000, 3, dtype=torch.float64)
    b = a + 1e-3 * torch.randn(5000, 3, dtype=torch.float64)
    with torch.no_grad():
        ratio = (mlp(a) - mlp(b)).norm(dim=1) / (a - b).norm(dim=1)
    assert float(ratio.max()) <= mlp_lipschitz_bound(mlp)


def test_L_x_bounds_the_plant_jacobian_with_held_wheels(system):
    cfg = RobotCertConfig()
    cert = RobotCertificate(system, cfg)
    m = robot_theorem3_margins(cert, Constant(0.0, "bound", "exact model"), n=500)
    L_x = m.constants["L_x"].value
    g = torch.Generator().manual_seed(4)
    x = _random_team(system, 200, g, spread=0.6)
    u = wheels_for_twist(system, x, _policy_twists(system, cfg, 200, g))
    cont = SampledRobotTeam()
    nbh = cont.neighbourhood(x)
    mask = nbh.slot_mask(x.dtype)
    worst = 0.0
    for b in range(40):   # xdot_i's Jacobian in the whole joint state bounds its Jacobian in xbar_i
        J = torch.autograd.functional.jacobian(
            lambda y: cont.rhs(y.reshape(1, system.q, 3), u[b:b + 1], _slice(nbh, b), mask[b:b + 1])[0, 1, :2],
            x[b].reshape(-1))
        worst = max(worst, float(torch.linalg.matrix_norm(J, ord=2)))
    assert 0.0 < worst <= L_x
    kinds = {k: c.kind for k, c in m.constants.items()}
    assert kinds["M_x"] == kinds["L_x"] == kinds["L_V"] == kinds["L_h"] == "bound"
    assert kinds["L_Vdot"] == kinds["L_hdot"] == "estimate" and not m.sound
    # the finite-difference "constants" grow as the radius shrinks: no Lipschitz constant exists
    coarse = robot_theorem3_margins(cert, Constant(0.0, "bound", "exact model"), n=2000, radii=(1e-1,))
    fine = robot_theorem3_margins(cert, Constant(0.0, "bound", "exact model"), n=2000, radii=(1e-3,))
    for k in ("L_Vdot", "L_hdot"):
        assert fine.constants[k].value > 3.0 * coarse.constants[k].value, k


def _slice(nbh, b):
    return dataclasses.replace(nbh, index=nbh.index[b:b + 1], valid=nbh.valid[b:b + 1], dist=nbh.dist[b:b + 1])


# -- assembled coupling matrices --------------------------------------------------------------
def test_assembled_coupling_matrices_and_their_checks(system):
    from corwa_crown.scenarios.robots.certificate import coupling_matrices, coupling_report
    from corwa_crown.scenarios.robots.demo import sixteen_robot_config
    cfg = RobotCertConfig()
    rep = coupling_report(system, cfg)
    assert rep["ok"] and rep["Lambda"]["hurwitz"] and rep["Upsilon"]["metzler"] and rep["Upsilon"]["order_preserving"]
    big = RobotTeamSystem(sixteen_robot_config(system.cfg))
    assert coupling_report(big, cfg)["potential_edges"] == 16 * 15 and coupling_report(big, cfg)["ok"]
    # a Lyapunov coupling too strong for the dense graph: row sum -a_V + 3 lam_c > 0
    strong = dataclasses.replace(cfg, lam_c=0.1)
    Lam, _ = coupling_matrices(system, strong)
    assert Lam[0, 1] == pytest.approx(0.1) and Lam[0, 0] == pytest.approx(-cfg.a_V)
    bad = coupling_report(system, strong)
    assert not bad["ok"] and not bad["Lambda"]["hurwitz"] and bad["Lambda"]["spectral_abscissa"] > 0
    # the same coupling is fine for 4 robots on a chain graph (fewer potential edges)
    chain = RobotTeamSystem(dataclasses.replace(system.cfg, communicable=[[1], [0, 2], [1, 3], [2]]))
    assert coupling_report(chain, strong)["Lambda"]["hurwitz"]
    # T a_h > 1 breaks order preservation of the barrier comparison system
    assert not coupling_report(system, dataclasses.replace(cfg, a_h=25.0))["Upsilon"]["order_preserving"]


# -- the leader's reach queries -----------------------------------------------------------------
def test_leader_reach_queries_prove_and_refute_and_hold_in_simulation(system):
    from corwa_crown.scenarios.robots.cegis import verify_queries
    cert = RobotCertificate(system, RobotCertConfig())
    c = cert.cfg
    qs = {q.name: q for q in build_queries(cert, kinds=["lyap_reach", "lyap_reach_level"])}
    assert set(qs) == {f"lyap_reach_n{k}" for k in range(system.n_slots + 1)} | {"lyap_reach_level"}
    q = qs[f"lyap_reach_n{system.n_slots}"]
    assert q.module.reduced and q.n_in == 4
    # a box budget decides (the timeout is a safety cap): the verdict does not depend on load
    res = verify_queries([q, qs["lyap_reach_level"]], timeout=900.0, cache={}, max_boxes=60000)
    assert [r.verdict for r in res] == ["unsat", "unsat"], [(r.name, r.verdict, r.message) for r in res]
    for qq in (q, qs["lyap_reach_level"]):
        z = qq.sample(50000, torch.Generator().manual_seed(5)).double()
        with torch.no_grad():
            assert float(qq.module.double()(z).min()) > 0.0, qq.name
        qq.module.float()
    # the chain of statements: {V <= b} inside E_L, and target + E_L inside the arrival box P_L
    tgt = np.asarray(system.cfg.target)
    assert np.all(tgt - c.e_box >= np.array([c.arrival[0], c.arrival[2]]))
    assert np.all(tgt + c.e_box <= np.array([c.arrival[1], c.arrival[3]]))
    # a rate the policy cannot deliver near {V = b} is refuted, with a counterexample
    fast = RobotCertificate(system, dataclasses.replace(RobotCertConfig(), reach_rate=1.0))
    qf = build_queries(fast, kinds=["lyap_reach"])[0]
    rf = verify_queries([qf], timeout=900.0, cache={}, max_boxes=60000)[0]
    assert rf.verdict == "sat"
    with torch.no_grad():
        assert float(qf.module(torch.tensor([rf.counterexample["x"]])).min()) <= 0.0
    # closed loop of the reduced leader step with the worst-case-sized random drift: from
    # V <= reach_level, V never increases while V > b and reaches b within the proven step count
    g = torch.Generator().manual_seed(6)
    e = (2 * torch.rand(400, 2, generator=g) - 1) * c.reach_box
    with torch.no_grad():
        e = e[cert.V(e)[:, 0] <= c.reach_level]
        dmax = q.boxes[0][1][2]
        n_max = int(math.ceil((c.reach_level - c.b) / (system.dt * c.reach_rate)))
        done = torch.zeros(e.shape[0], dtype=torch.bool)
        for _ in range(n_max):
            z = torch.cat([e, (2 * torch.rand(e.shape, generator=g) - 1) * dmax], 1)
            assert bool((q.module(z)[:, 0] > 0).all())
            d = z[:, 2:4]
            vel = prior_twist(cert.core, e, c.leader_scale, c.v_box, cert.K)
            e = e + system.dt * (vel + d)
            done |= cert.V(e)[:, 0] <= c.b
        assert bool(done.all())
