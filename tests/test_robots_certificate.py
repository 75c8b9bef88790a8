"""Robot-team certificate (issue #6): query modules vs their formulas, the plant identity
behind them, verdicts vs dense sampling, and known-violated queries never unsat."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from corwa_crown import verify
from corwa_crown.certificate.robots_queries import (RobotCertConfig, RobotCertificate, RobotGeometry,
                                                    build_queries, direct_formula, initial_positions_safe,
                                                    push_numpy)
from corwa_crown.systems.robots import RobotTeamSystem
from corwa_crown.systems.robots_nominal import policies_controller
from corwa_crown.train.robots_cegis import RobotCegisConfig, run_robots_cegis, verify_queries

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def system():
    return RobotTeamSystem()


@pytest.mark.parametrize("encoder", ["mlp", "deepsets", "gnn"])
@pytest.mark.parametrize("agnostic", [False, True])
def test_every_query_module_matches_its_formula(system, encoder, agnostic):
    cert = RobotCertificate(system, RobotCertConfig(), encoder=encoder, seed=1, h_net_scale=0.3)
    g = torch.Generator().manual_seed(0)
    for q in build_queries(cert, agnostic_barrier=agnostic):
        z = q.sample(400, g).double()
        with torch.no_grad():
            a = q.module(z.float()).double()
            b = direct_formula(q, z)
        assert a.shape == (400, 1)
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=2e-5, err_msg=q.name)


def test_query_inventory(system):
    cert = RobotCertificate(system, RobotCertConfig())
    names = [q.name for q in build_queries(cert)]
    K = system.n_slots
    for k in range(K + 1):
        assert {f"barrier_n{k}", f"lyap_leader_n{k}", f"lyap_follower_n{k}"} <= set(names)
    assert {"barrier_unsafe", "barrier_safe", "lyap_level", "lyap_goal"} <= set(names)
    q = next(q for q in build_queries(cert) if q.name == "lyap_follower_n2")
    assert len(q.boxes) == 16 and q.n_in == 12   # 4 ring boxes per present slot


def test_policy_plant_identity_and_no_saturation(system):
    """g(theta) pi(y) equals the world twist (s v, omega): the certified relation
    p+ = p + T (s v + f) is the plant itself (no clip, no wheel saturation)."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=2)
    pols = cert.policies()
    x = system.initial_states(64, torch.Generator().manual_seed(3))
    x[..., 2] = torch.rand(x.shape[:2], generator=torch.Generator().manual_seed(4), dtype=x.dtype) * 6 - 3
    x[:, :, :2] += torch.randn(x.shape[0], x.shape[1], 2, dtype=x.dtype) * 3.0
    ws = system.observations(x)
    with torch.no_grad():
        u = torch.stack([pols[i](torch.cat([x[:, i], ws[i]], 1)) for i in range(system.q)], 1)
        tw = torch.stack([pols[i].twist(torch.cat([x[:, i], ws[i]], 1)) for i in range(system.q)], 1)
    assert float(u.abs().max()) < system.cfg.u_max
    assert float(tw[..., :2].norm(dim=-1).max()) < system.cfg.v_max
    xn = system.step(x, None, u)
    f = torch.stack([system.drift(i, x[:, i], ws[i]) for i in range(system.q)], 1)
    err = xn[..., :2] - (x[..., :2] + system.dt * (tw[..., :2] + f[..., :2]))
    assert float(err.abs().max()) < 1e-12
    c = cert.cfg
    assert float(tw[:, 0, :2].abs().max()) <= c.leader_scale * c.v_box + 1e-9
    assert float(tw[:, 1:, :2].abs().max()) <= c.v_box + 1e-9
    # the interaction drift lies in the box the queries use
    K = system.n_slots
    assert float(f[..., :2].abs().max()) <= K * system.cfg.interaction_gain


def test_geometry_pushes_and_safe_set(system):
    cfg = RobotCertConfig()
    geom = RobotGeometry.from_system(system, cfg)
    geom.check_pushes_separate(cfg.push_band)
    cert = RobotCertificate(system, cfg)
    assert initial_positions_safe(system, cert)
    rng = np.random.default_rng(0)
    # safe boxes keep the margin from every square and the walls
    for b in geom.safe_boxes(cfg.safe_margin):
        pts = rng.uniform(b.lo, b.hi, size=(500, 2))
        assert geom.linf_to_unsafe(pts).min() >= cfg.safe_margin - 1e-9
    # pushes never reduce the L-inf distance of the square (or wall) they act for
    p = rng.uniform(geom.X.lo, geom.X.hi, size=(20000, 2))
    v = push_numpy(geom, cfg, p)
    d0 = geom.linf_to_unsafe(p)
    d1 = geom.linf_to_unsafe(p + 1e-4 * v / np.maximum(np.abs(v).max(axis=1, keepdims=True), 1e-12))
    near = (d0 > 0) & (d0 < cfg.push_band - 0.05) & (np.abs(v).max(axis=1) > 0)
    assert near.sum() > 100
    assert np.all(d1[near] >= d0[near] - 1e-9)
    with pytest.raises(ValueError):
        geom.check_pushes_separate(2.0)


def _dense_ok(q, n=100_000, seed=0):
    z = q.sample(n, torch.Generator().manual_seed(seed))
    for lo, hi in q.boxes:  # corners of every box too
        corners = torch.tensor(np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)])).reshape(len(lo), -1).T,
                               dtype=torch.float32)
        z = torch.cat([z, corners])
    with torch.no_grad():
        return float(q.module(z).min())


def test_unsat_verdicts_survive_dense_sampling(system):
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=0)
    qs = build_queries(cert, kinds=["barrier_unsafe", "barrier_safe", "lyap_level", "lyap_goal"])
    res = verify_queries(qs, timeout=15.0)
    n_unsat = 0
    for q, r in zip(qs, res):
        assert r.verdict != "error", r.message
        if r.verdict == "unsat":
            n_unsat += 1
            assert _dense_ok(q) > 0.0, q.name
        if r.verdict == "sat":
            with torch.no_grad():
                assert float(q.module(torch.tensor([r.counterexample], dtype=torch.float32)).min()) <= 1e-6
    assert n_unsat >= 2   # barrier_unsafe / barrier_safe hold for the fixed h prior


def test_known_violated_queries_are_never_unsat(system):
    # barrier negative on the initial/safe set: eps0 above every value of h there
    cfg = dataclasses.replace(RobotCertConfig(), eps0=50.0)
    cert = RobotCertificate(system, cfg)
    q = build_queries(cert, kinds=["barrier_safe"])[0]
    assert _dense_ok(q, 20000) < 0
    r = verify(q.module, q.spec(), timeout=10.0)
    assert r.verdict == "sat"
    # h >= 0 inside the obstacles (h_margin < 0 is not allowed, so push it up via unsafe_margin sign):
    cert2 = RobotCertificate(system, RobotCertConfig())
    with torch.no_grad():
        cert2.h.net.body[-1].bias.fill_(5.0)   # h = prior + 5 > 0 on every square
    q2 = build_queries(cert2, kinds=["barrier_unsafe"])[0]
    r2 = verify(q2.module, q2.spec(), timeout=10.0)
    assert r2.verdict == "sat"
    # a Lyapunov query with zero slack and a policy that pushes e away from 0
    cfg3 = dataclasses.replace(RobotCertConfig(), delta=0.0)
    cert3 = RobotCertificate(system, cfg3)
    q3 = build_queries(cert3, kinds=["lyap_leader"])[0]
    r3 = verify(q3.module, q3.spec(), timeout=10.0)
    assert r3.verdict != "unsat"


def test_cegis_smoke_result_fields(system):
    cfg = RobotCegisConfig(encoder="mlp", steps=5, rounds=1, query_timeout_s=0.5, time_budget_s=20.0,
                           imitation_runs=1, imitation_stride=50, pgd_every=0)
    res = run_robots_cegis(system, cfg)
    assert len(res.queries) == len(build_queries(res.cert))
    for q in res.queries:
        assert q.verdict in ("unsat", "sat", "timeout", "unknown", "error")
        assert 0.0 <= q.certified_fraction <= 1.0 and q.seconds >= 0.0
    d = res.to_dict()
    assert d["n_queries"] == len(res.queries) and "cert" not in d
    # the trained team runs in closed loop
    ctrl = policies_controller(system, res.cert.policies())
    x = system.initial_states(2)
    assert ctrl(x).shape == x.shape
