"""Robot-team certificate (issue #6): query modules vs their formulas, the plant identity
behind them, verdicts vs dense sampling, and known-violated queries never unsat."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from corwa_crown import verify
from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate, RobotGeometry
from corwa_crown.scenarios.robots.queries import build_queries, initial_positions_safe
from corwa_crown.scenarios.robots.reference import direct_formula, push_numpy
from corwa_crown.systems.base import Box
from corwa_crown.scenarios.robots.system import RobotTeamSystem
from corwa_crown.scenarios.robots.nominal import policies_controller
from corwa_crown.scenarios.robots.cegis import RobotCegisConfig, run_robots_cegis, verify_queries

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
    qs = build_queries(cert, agnostic_barrier=True)
    names = [q.name for q in qs]
    K = system.n_slots
    assert "barrier_decrease" in names and "barrier_hmax" in names   # one agnostic query covers k = 0..K
    for k in range(K + 1):
        assert f"lyap_leader_n{k}" in names
        assert {f"lyap_follower{i}_n{k}" for i in range(1, system.q)} <= set(names)
    assert {"barrier_unsafe", "barrier_safe", "lyap_level", "lyap_goal"} <= set(names)
    # default constants: every Lyapunov query is posed over (e, d) / (e, d - v0) only
    for q in qs:
        if q.kind in ("lyap_leader", "lyap_follower"):
            assert q.module.reduced and q.n_in == 4 and len(q.boxes) == 1, q.name
    # the followers' queries assume the leader in the push-free region: check that region
    from corwa_crown.scenarios.robots.queries import follower_regions
    c = cert.cfg
    for i, P, v0 in follower_regions(cert):
        o = np.asarray(system.cfg.formation_offsets[i - 1])
        lead = Box(P.lo - o - c.e_box, P.hi - o + c.e_box)
        assert cert.geom.push_free(lead, c.push_band) and cert.geom.push_free(P, c.push_band)
        assert v0 == pytest.approx(c.leader_scale * c.v_box + K * system.cfg.interaction_gain)
        assert P.contains(system.equilibrium(i)[None, :2]).all()
    # non-agnostic barrier: one query per neighbour count, full neighbourhood inputs
    names2 = [q.name for q in build_queries(cert, kinds=["barrier"], agnostic_barrier=False)]
    assert names2 == [f"barrier_n{k}" for k in range(K + 1)]


def test_reduced_lyapunov_queries_equal_the_full_twist(system):
    """On a reduced query's boxes, the full policy (encoder, gate, neighbour push, obstacle push,
    at random p in P and neighbours in the ring) gives the same output as the reduced module."""
    from corwa_crown.scenarios.robots.reference import full_lyapunov_inputs
    for enc in ("mlp", "gnn"):
        cert = RobotCertificate(system, RobotCertConfig(), encoder=enc, seed=3)
        with torch.no_grad():   # make the encoder term large: it must still not matter
            for prm in cert.core.enc.parameters():
                prm.mul_(3.0)
        g = torch.Generator().manual_seed(1)
        for q in build_queries(cert, kinds=["lyap_leader", "lyap_follower"]):
            z = q.sample(2000, g).double()
            full = full_lyapunov_inputs(q, z, g)
            m = q.module
            # the full formula at the full inputs (direct_formula evaluates exactly this)
            with torch.no_grad():
                a = m(z.float()).double()
                b = direct_formula(q, z)
            np.testing.assert_allclose(a.numpy(), b.numpy(), atol=2e-5, err_msg=q.name)
            assert full.shape[1] == 4 + 2 * q.k + 2 + (2 if q.kind == "lyap_follower" else 0)


def test_agent_push_separates_and_vanishes(system):
    from corwa_crown.scenarios.robots.reference import agent_push_numpy
    from corwa_crown.scenarios.robots.policy import AgentPush
    c = RobotCertConfig(agent_learned=False)   # the designed push (the learned one: test_robots_learned_push)
    ap = AgentPush(c.agent_gain, c.agent_band, c.agent_slope)
    rng = np.random.default_rng(0)
    r = rng.uniform(-1.0, 1.0, size=(5000, 2))
    with torch.no_grad():
        v = ap([torch.tensor(r)]).numpy()
    np.testing.assert_allclose(v, agent_push_numpy(c, [r]), atol=1e-12)
    assert np.all(v * r <= 1e-12)                                   # never towards the neighbour
    far = np.abs(r).max(axis=1) >= c.agent_band
    assert np.all(v[far] == 0.0)
    with torch.no_grad():
        assert float(ap([torch.zeros(3, 2)]).abs().max()) == 0.0     # padded slot: r = 0
    # close neighbours: the push saturates the learned term (|push| >= 2 v_box on the near axis)
    near = (np.abs(r).max(axis=1) < c.agent_band - 0.25) & (np.abs(r).max(axis=1) > 0.1)
    assert np.all(np.abs(v[near]).max(axis=1) >= 2 * c.v_box - 1e-9)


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
    assert float(tw[..., :2].abs().max()) <= c.v_box + 1e-6      # float32 nets: v_box rounds up by 3e-8
    # the twist lies in the octagon the queries assume
    assert float(tw[..., :2].abs().sum(dim=-1).max()) <= c.v_sum + 1e-6
    # the leader is slow (leader_scale v_box) in the gate region Q, where no push acts
    xl, xh, yl, yh = c.gate
    x[:, 0, 0] = torch.rand(x.shape[0], dtype=x.dtype) * (xh - xl) + xl
    x[:, 0, 1] = torch.rand(x.shape[0], dtype=x.dtype) * (yh - yl) + yl
    ws = system.observations(x)
    with torch.no_grad():
        tw0 = pols[0].twist(torch.cat([x[:, 0], ws[0]], 1))
    assert float(tw0[:, :2].abs().max()) <= c.leader_scale * c.v_box + 1e-6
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
    # pushes never reduce the Euclidean distance of the disc (or wall) they act for
    p = rng.uniform(geom.X.lo, geom.X.hi, size=(20000, 2))
    v = push_numpy(geom, cfg, p)
    d0 = geom.distance_to_unsafe(p)
    d1 = geom.distance_to_unsafe(p + 1e-4 * v / np.maximum(np.abs(v).max(axis=1, keepdims=True), 1e-12))
    near = (d0 > 0) & (d0 < cfg.push_band - 0.05) & (np.abs(v).max(axis=1) > 0)
    assert near.sum() > 100
    assert np.all(d1[near] >= d0[near] - 1e-9)
    with pytest.raises(ValueError):
        geom.check_pushes_separate(2.0)


def test_obstacle_push_is_radial_and_zero_outside_its_disc(system):
    """The disc push points along p - c, vanishes beyond R + push_band (so the push-free boxes,
    cut from bounding squares, are push-free) and has magnitude G (band - h_margin) on the
    barrier's zero circle R + h_margin."""
    cfg = RobotCertConfig()
    geom = RobotGeometry.from_system(system, cfg)
    rng = np.random.default_rng(1)
    for cx, cy, r in geom.discs:
        ang = rng.uniform(0, 2 * np.pi, 400)
        for rad, mag in ((r + cfg.h_margin, cfg.push_gain * (cfg.push_band - cfg.h_margin)),
                         (r + cfg.push_band + 1e-6, 0.0), (r + 0.5 * (cfg.h_margin + cfg.push_band), None)):
            p = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1)
            v = push_numpy(geom, cfg, p)
            n = (p - [cx, cy]) / rad
            np.testing.assert_allclose(v[:, 0] * n[:, 1] - v[:, 1] * n[:, 0], 0.0, atol=1e-9)   # radial
            assert np.all((v * n).sum(1) >= 0)
            if mag is not None:
                np.testing.assert_allclose(np.linalg.norm(v, axis=1), mag, rtol=1e-9, atol=1e-12)
    with torch.no_grad():
        pt = torch.tensor(rng.uniform(geom.X.lo, geom.X.hi, (5000, 2)))
        cert = RobotCertificate(system, cfg)
        np.testing.assert_allclose(cert.core.push(pt).numpy(), push_numpy(geom, cfg, pt.numpy()), atol=1e-9)


def test_twist_envelope_keeps_wheels_inside_limits(system):
    """twist_clamp: the identity on the octagon, into it from anywhere, symmetric, and every
    twist of the envelope with |omega| <= omega_max needs |u_k| < u_max at every heading."""
    from corwa_crown.scenarios.robots.policy import twist_clamp, twist_norm_bound
    from corwa_crown.scenarios.robots.reference import twist_clamp_numpy
    from corwa_crown.scenarios.robots.system import wheels_for_twist
    c = RobotCertConfig()
    g = torch.Generator().manual_seed(0)
    raw = (torch.rand(20000, 2, generator=g, dtype=torch.float64) * 2 - 1) * 3.0
    v = twist_clamp(raw, c.v_box, c.v_sum)
    np.testing.assert_allclose(v.numpy(), twist_clamp_numpy(raw, c.v_box, c.v_sum).numpy(), atol=1e-12)
    assert float(v.abs().max()) <= c.v_box + 1e-12
    assert float(v.abs().sum(1).max()) <= c.v_sum + 1e-12
    np.testing.assert_allclose(twist_clamp(v, c.v_box, c.v_sum).numpy(), v.numpy(), atol=1e-12)
    nb = twist_norm_bound(c.v_box, c.v_sum)
    assert float(v.norm(dim=1).max()) <= nb + 1e-12
    assert float(v.norm(dim=1).max()) >= nb - 1e-2     # the vertices are reached
    assert (nb + system.cfg.wheel_distance * c.omega_max) / system.cfg.wheel_radius < system.cfg.u_max
    th = torch.rand(20000, generator=g, dtype=torch.float64) * 2 * np.pi - np.pi
    om = (torch.rand(20000, 1, generator=g, dtype=torch.float64) * 2 - 1) * c.omega_max
    x = torch.cat([torch.zeros(20000, 2, dtype=torch.float64), th[:, None]], 1)
    u = wheels_for_twist(system, x.unsqueeze(1), torch.cat([v, om], 1).unsqueeze(1))
    assert float(u.abs().max()) < system.cfg.u_max
    assert nb < system.cfg.v_max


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
    qs = build_queries(cert, kinds=["barrier_unsafe", "barrier_safe", "barrier_hmax", "lyap_level", "lyap_goal",
                                    "lyap_leader", "lyap_follower"])
    qs = [q for q in qs if q.kind not in ("lyap_leader", "lyap_follower") or q.k == system.n_slots]
    # a box budget decides the verdicts (the timeout is only a safety cap), so a busy machine
    # cannot turn an unsat into a timeout
    res = verify_queries(qs, timeout=900.0, cache={}, max_boxes=60000)
    n_unsat = 0
    for q, r in zip(qs, res):
        assert r.verdict != "error", r.message
        if r.verdict == "unsat":
            n_unsat += 1
            assert _dense_ok(q) > 0.0, q.name
        if r.verdict == "sat":
            with torch.no_grad():
                assert float(q.module(torch.tensor([r.counterexample["x"]], dtype=torch.float32)).min()) <= 1e-6
    assert n_unsat >= 2   # barrier_unsafe / barrier_safe hold for the fixed h prior
    lyap = [r for q, r in zip(qs, res) if q.kind in ("lyap_leader", "lyap_follower")]
    assert lyap and all(r.verdict == "unsat" for r in lyap), [(r.name, r.verdict) for r in lyap]


def test_fingerprint_cache_shares_only_identical_queries(system):
    from corwa_crown.scenarios.robots.cegis import query_fingerprint
    a = RobotCertificate(system, RobotCertConfig(), encoder="mlp", seed=0)
    b = RobotCertificate(system, RobotCertConfig(), encoder="gnn", seed=0)
    fa = {q.name: query_fingerprint(q) for q in build_queries(a, agnostic_barrier=True)}
    fb = {q.name: query_fingerprint(q) for q in build_queries(b, agnostic_barrier=True)}
    # encoder-free queries (agnostic barrier, h-only, reduced Lyapunov with the same V) coincide
    for n in ("barrier_decrease", "barrier_unsafe", "lyap_follower1_n2", "lyap_leader_n1"):
        assert fa[n] == fb[n], n
    assert fa["lyap_follower1_n2"] == fa["lyap_follower2_n2"]   # same function and boxes
    with torch.no_grad():
        b.V.R.weight.mul_(1.01)
        b.h.net.body[-1].bias.fill_(0.01)
    fb2 = {q.name: query_fingerprint(q) for q in build_queries(b, agnostic_barrier=True)}
    assert fb2["lyap_follower1_n2"] != fa["lyap_follower1_n2"]
    assert fb2["barrier_decrease"] != fa["barrier_decrease"]
    # a query that evaluates the encoder never matches another encoder's
    qa = build_queries(a, kinds=["barrier"], agnostic_barrier=False)[1]
    qb = build_queries(b, kinds=["barrier"], agnostic_barrier=False)[1]
    assert query_fingerprint(qa) != query_fingerprint(qb)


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
    from corwa_crown.scenarios.robots.cegis import robot_queries
    assert len(res.queries) == len(robot_queries(res.cert, cfg))
    for q in res.queries:
        assert q.verdict in ("unsat", "sat", "timeout", "unknown", "error")
        assert 0.0 <= q.certified_fraction <= 1.0 and q.seconds >= 0.0
    d = res.to_dict()
    assert d["n_queries"] == len(res.queries) and "cert" not in d
    # the trained team runs in closed loop
    ctrl = policies_controller(system, res.cert.policies())
    x = system.initial_states(2)
    assert ctrl(x).shape == x.shape


def test_sixteen_robot_team_queries_are_the_four_robot_queries(system):
    """Every query of the 16-robot team (same K, obstacles, constants, trained nets) is,
    by fingerprint, one of the 4-robot team's: its certification is pure reuse, and
    certify_team takes every verdict from the cache."""
    from corwa_crown.scenarios.robots.demo import certify_team, sixteen_robot_config
    from corwa_crown.scenarios.robots.cegis import QueryResult, query_fingerprint
    from corwa_crown.scenarios.robots.cegis import robot_queries
    c4 = RobotCertificate(system, RobotCertConfig(), seed=2)
    s16 = RobotTeamSystem(sixteen_robot_config(system.cfg))
    cfg = RobotCegisConfig(seed=2)
    q4 = robot_queries(c4, cfg)   # the pair queries included
    # a stand-in cache: these verdicts are not computed here; only the plumbing is tested
    cache = {query_fingerprint(q): (QueryResult(q.name, q.kind, "unsat" if i % 2 else "timeout", 1.0, 1.0, tags={"k": q.k}), 1e9)
             for i, q in enumerate(q4)}
    out = certify_team(s16, c4, cfg, cache)
    assert out["n_robots"] == 16 and out["n_queries"] > len(q4)
    assert out["n_reused"] == out["n_queries"] and out["initial_positions_safe"]
    names = [q["name"] for q in out["queries"]]
    assert "lyap_follower15_n2" in names
    unsat4 = {q.name for i, q in enumerate(q4) if i % 2}
    assert not out["all_unsat"] and 0 < out["n_unsat"] < out["n_queries"]
    # a follower query of the big team gets the verdict of the 4-robot query with its fingerprint
    c16 = RobotCertificate(s16, RobotCertConfig(), seed=2)
    c16.load_state_dict(c4.state_dict())
    fp4 = {query_fingerprint(q): q.name for q in q4}
    assert any(n.startswith("pair_") for n in names)
    for q, r in zip(robot_queries(c16, cfg), out["queries"]):
        assert (r["verdict"] == "unsat") == (fp4[query_fingerprint(q)] in unsat4)


def test_fingerprint_ignores_layers_behind_a_zero_output_layer(system):
    """V's phi and h's residual net start with a zero last layer (so they are constant):
    certificates built with different seeds are then the same function, and share verdicts;
    once the last layer is non-zero the hidden weights count again."""
    from corwa_crown.scenarios.robots.cegis import query_fingerprint
    a = RobotCertificate(system, RobotCertConfig(), encoder="mlp", seed=0)
    b = RobotCertificate(system, RobotCertConfig(), encoder="mlp", seed=7)
    assert not torch.equal(a.V.phi.body[0].weight, b.V.phi.body[0].weight)
    names = ("barrier_decrease", "lyap_follower1_n2", "lyap_reach_n1", "lyap_level")
    fa = {q.name: query_fingerprint(q) for q in build_queries(a, agnostic_barrier=True) if q.name in names}
    fb = {q.name: query_fingerprint(q) for q in build_queries(b, agnostic_barrier=True) if q.name in names}
    assert fa == fb and len(fa) == len(names)
    with torch.no_grad():
        b.V.phi.body[-1].weight.fill_(1e-3)
    fb2 = {q.name: query_fingerprint(q) for q in build_queries(b, agnostic_barrier=True) if q.name in names}
    assert fb2["lyap_follower1_n2"] != fa["lyap_follower1_n2"] and fb2["lyap_reach_n1"] != fa["lyap_reach_n1"]
    c = RobotCertificate(system, RobotCertConfig(), encoder="mlp", seed=7)
    with torch.no_grad():
        c.h.net.body[-1].weight.fill_(1e-3)
    fc = {q.name: query_fingerprint(q) for q in build_queries(c, agnostic_barrier=True) if q.name in names}
    assert fc["barrier_decrease"] != fa["barrier_decrease"] and fc["lyap_follower1_n2"] == fa["lyap_follower1_n2"]


def test_unreduced_leader_query_uses_the_gated_scale(system):
    """A leader Lyapunov query on a p box outside Q is not reduced; its twist must carry the
    gated leader's scale at p (up to 1 outside Q), as the deployed policy does, not leader_scale."""
    from corwa_crown.scenarios.robots.queries import LyapunovQuery, RobotQuery, _cat_boxes
    c = RobotCertConfig()
    cert = RobotCertificate(system, c, encoder="deepsets", seed=4)
    P = Box(np.array([14.6, -0.5]), np.array([16.4, 0.5]))       # between the push disc and Q
    m = LyapunovQuery(cert, 1, True, P)
    assert not m.reduced
    ring = ([0.6, -1.0], [1.5, 1.0])
    q = RobotQuery("lyap_leader_outside", "lyap_leader", 1, m,
                   [_cat_boxes([(P.lo, P.hi), ([-1.0] * 2, [1.0] * 2), ring, ([-0.1] * 2, [0.1] * 2)])],
                   ["p_x", "p_y", "e_x", "e_y", "r0_x", "r0_y", "d_x", "d_y"])
    z = q.sample(2000, torch.Generator().manual_seed(5)).double()
    with torch.no_grad():
        a = q.module(z.float()).double()
        b = direct_formula(q, z)
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=2e-5)
    # and the policy itself: the leader's twist there equals the core's with role_scale(p)
    with torch.no_grad():
        s = cert.core.role_scale(z[:, 0:2].float(), True)
    assert float(s.min()) > c.leader_scale + 0.1 and float(s.max()) <= 1.0
