"""Inter-robot DL-VCBF (issue #16): the pair queries evaluate the deployed policy on real
neighbourhoods, their local conditions assemble into the pair barrier's decrease, the
policy-free outer part is proven and never violated by dense sampling, and a corrupted encoder
gets the through-the-policy query refuted with a counterexample that re-evaluates in float64
torch and in onnxruntime."""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.cegis import RobotCegisConfig, depends_on_training, robot_queries, verify_queries
from corwa_crown.scenarios.robots.pair_barrier import (GUARD, build_pair_queries, pair_condition_reference,
                                                       pair_coupling_report, pair_drift)
from corwa_crown.scenarios.robots.policy import robot_features
from corwa_crown.scenarios.robots.system import RobotTeamSystem

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def system():
    return RobotTeamSystem()


def _random_team(system, n, gen, spread=1.2):
    """(n, q, 3) joint states: a cluster of q robots within +-spread of a random centre in X_in."""
    c = torch.stack([torch.rand(n, generator=gen) * 20.0 - 2.0, torch.rand(n, generator=gen) * 6.0 - 3.0], 1)
    p = c.unsqueeze(1) + (torch.rand((n, system.q, 2), generator=gen) * 2 - 1) * spread
    th = (torch.rand((n, system.q, 1), generator=gen) * 2 - 1) * 0.5
    return torch.cat([p, th], 2).double()


def _local(system, cert, x):
    """Per robot i: (p, e^, slots r (N, K, 2), mask (N, K), twist v (N, 2), scale (N, 1), the query's
    lowest scale) from the real pipeline (the gated leader's scale depends on p)."""
    ws = system.observations(x.float())
    out = []
    for i in range(system.q):
        y = torch.cat([x[:, i].float(), ws[i]], 1)
        feat = robot_features(system, i, y, cert.cfg)
        K = cert.K
        s0 = cert.cfg.leader_scale if i == 0 else 1.0
        with torch.no_grad():
            v = cert.policies()[i].twist(y)[:, :2].double()
            s = cert.core.role_scale(feat[:, 0:2], i == 0)
        s = s if torch.is_tensor(s) else torch.full((feat.shape[0], 1), float(s))
        out.append((feat[:, 0:2], feat[:, 2:4], feat[:, 4:4 + 2 * K].reshape(-1, K, 2), feat[:, 4 + 2 * K:], v,
                    (s, s0)))
    return out


def test_masks_are_prefixes(system):
    """The Top-(M-1) slots are nearest-first, present before padded: the prefix patterns the
    queries enumerate are every pattern the system produces (random clusters of all densities)."""
    g = torch.Generator().manual_seed(0)
    seen = set()
    for spread in (0.3, 1.0, 2.5, 6.0):
        x = _random_team(system, 3000, g, spread)
        m = system.neighbourhood(x).slot_mask(torch.float64)
        assert torch.all(m[..., 1:] <= m[..., :-1])
        seen |= {tuple(int(v) for v in row) for row in m.reshape(-1, system.n_slots).tolist()}
    assert seen == {tuple([1] * k + [0] * (system.n_slots - k)) for k in range(system.n_slots + 1)}


@pytest.mark.parametrize("encoder", ["mlp", "deepsets", "gnn"])
def test_pair_query_is_the_deployed_policy(system, encoder):
    """Dense check over random neighbourhoods and masks: each pair query's output at the
    observed (p, e^, r, s) equals the plain formula with the policy's own twist."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder=encoder, seed=3)
    qs = {(q.k, q.module.slot, q.boxes[0][0][-1]): q for q in build_pair_queries(cert) if q.kind == "pair_barrier"}
    g = torch.Generator().manual_seed(1)
    x = _random_team(system, 2000, g, 1.5)
    n_checked = 0
    for i, (p, e, r, mask, v, (s, s0)) in enumerate(_local(system, cert, x)):
        k = mask.sum(1).long()
        for kk in range(1, cert.K + 1):
            rows = k == kk
            if not rows.any():
                continue
            z = torch.cat([p[rows], e[rows], r[rows, :kk].reshape(-1, 2 * kk), s[rows]], 1)
            for l in range(kk):
                q = qs[(kk, l, s0)]
                # the query's s box holds the robot's scale (the gated leader's: [leader_scale, 1])
                assert float(s[rows].min()) >= q.boxes[0][0][-1] - 1e-7 and float(s[rows].max()) <= q.boxes[0][1][-1] + 1e-7
                with torch.no_grad():
                    got = q.module(z).double().numpy()[:, 0]
                rl = r[rows, l].double().numpy()
                c = pair_condition_reference(v[rows].numpy(), rl, cert.cfg.pair_distance, cert.cfg.a_pair,
                                             pair_drift(cert, kk))
                want = np.maximum(c, -GUARD * (np.sum(rl * rl, 1) - cert.cfg.pair_distance ** 2))
                np.testing.assert_allclose(got, want, atol=2e-4, rtol=1e-4, err_msg=f"robot {i} k {kk} slot {l}")
                n_checked += len(got)
    assert n_checked > 3000


def test_local_conditions_assemble_into_the_pair_decrease(system):
    """For every mutual pair with both local conditions > 0 (and h >= 0), the forward-Euler step of
    the closed loop gives h_ij(r+) >= (1 - T a_pair) h_ij(r): the Upsilon_pair = -a_pair I assembly."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=0)
    c = cert.cfg
    rep = pair_coupling_report(cert)
    assert rep["ok"] and rep["pairs"] == system.q * (system.q - 1) // 2
    g = torch.Generator().manual_seed(2)
    x = _random_team(system, 4000, g, 0.8)
    loc = _local(system, cert, x)
    nbh = system.neighbourhood(x)
    pols = cert.policies()
    ws = system.observations(x.float())
    with torch.no_grad():
        u = torch.stack([pols[i](torch.cat([x[:, i].float(), ws[i]], 1)).double() for i in range(system.q)], 1)
    x1 = system.step(x, None, u)
    idx = nbh.index
    tested = 0
    for i in range(system.q):
        for j in range(i + 1, system.q):
            mutual = (idx[:, i] == j).any(1) & (idx[:, j] == i).any(1)
            r = (x[:, j, :2] - x[:, i, :2]).numpy()
            h = np.sum(r * r, 1) - c.pair_distance ** 2
            ki, kj = loc[i][3].sum(1).long().numpy(), loc[j][3].sum(1).long().numpy()
            ci = pair_condition_reference(loc[i][4].numpy(), r, c.pair_distance, c.a_pair, 0.0) \
                - 2.0 * np.abs(r).sum(1) * np.array([pair_drift(cert, int(k)) for k in ki])
            cj = pair_condition_reference(loc[j][4].numpy(), -r, c.pair_distance, c.a_pair, 0.0) \
                - 2.0 * np.abs(r).sum(1) * np.array([pair_drift(cert, int(k)) for k in kj])
            ok = mutual.numpy() & (ci > 0) & (cj > 0) & (h >= 0)
            r1 = (x1[:, j, :2] - x1[:, i, :2]).numpy()
            h1 = np.sum(r1 * r1, 1) - c.pair_distance ** 2
            assert np.all(h1[ok] >= (1 - system.dt * c.a_pair) * h[ok] - 1e-9), (i, j)
            tested += int(ok.sum())
    assert tested > 1000


def test_pair_far_is_proven_and_dense_sampling_agrees(system):
    """pair_far: the condition for every twist in the envelope wherever |r| >= rho_free.  Proven;
    float64 samples of (r, twist) (twists from twist_clamp of raw values well outside the box, as the
    obstacle push gives them) agree with the plain-numpy condition; a radius 5 cm smaller is refuted
    with a counterexample that violates the condition at an envelope vertex."""
    from corwa_crown.scenarios.robots.pair_barrier import (PairFarQuery, pair_free_radius,
                                                           twist_envelope_vertices)
    from corwa_crown.scenarios.robots.policy import twist_clamp
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets")
    c = cert.cfg
    q = [q for q in build_pair_queries(cert) if q.kind == "pair_far"][0]
    rho = pair_free_radius(cert)
    assert c.pair_distance < rho < float(system.cfg.sensing_radius)
    # the through-the-policy queries' r boxes hold the disc |r| < rho_free that pair_far leaves out,
    # and a training square smaller than that is refused
    from corwa_crown.scenarios.robots.pair_barrier import pair_ring
    assert max(float(np.abs(b.hi).max()) for b in pair_ring(cert)) >= rho
    with pytest.raises(ValueError, match="leaves pairs unproven"):
        pair_ring(cert, rho - 0.01)
    g = torch.Generator().manual_seed(0)
    z = q.sample(200000, g).double()
    with torch.no_grad():
        assert float(q.module(z).min()) > 0.0
    # ground truth: every twist the policy can give, at |r| >= rho
    r = z[(z * z).sum(1) >= rho ** 2].numpy()
    raw = (torch.rand(r.shape[0], 2, generator=g, dtype=torch.float64) * 2 - 1) * 6.0
    v = twist_clamp(raw, c.v_box, c.v_sum).numpy()
    assert np.all(pair_condition_reference(v, r, c.pair_distance, c.a_pair, pair_drift(cert, cert.K)) > 0)
    res = verify_queries([q], 60.0)[0]
    assert res.verdict == "unsat", res.message
    # too small a radius: refuted, and the counterexample violates the condition at some vertex
    small = PairFarQuery(cert, pair_drift(cert, cert.K), rho - 0.05)
    q2 = dataclasses.replace(q, module=small)
    res = verify_queries([q2], 60.0)[0]
    assert res.verdict == "sat", res.message
    x = np.asarray(res.counterexample["x"], dtype=np.float64).reshape(1, 2)
    vs = twist_envelope_vertices(cert)
    cond = pair_condition_reference(vs, np.repeat(x, len(vs), 0), c.pair_distance, c.a_pair,
                                    pair_drift(cert, cert.K))
    assert cond.min() <= 0 and float(np.sum(x * x)) >= (rho - 0.05) ** 2


def test_pair_queries_depend_on_the_encoder(system):
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets")
    cfg = RobotCegisConfig(pair_barrier=True, pair_agnostic=False)
    qs = robot_queries(cert, cfg)
    dep = [q.name for q in qs if depends_on_training(q, cfg)]
    assert {q.name for q in qs if q.kind == "pair_barrier"} <= set(dep)
    assert "pair_far" not in dep
    # the fingerprint sees the encoder's weights: a changed encoder is a different query
    from corwa_crown.certificate.query import query_fingerprint
    q = [q for q in qs if q.name == "pair_n1_s0_follower"][0]
    fp0 = query_fingerprint(q)
    with torch.no_grad():
        next(cert.core.enc.parameters()).add_(0.1)
    assert query_fingerprint(q) != fp0


def _toward_neighbour_encoder(cert, gain=50.0):
    """Corrupt the learned encoder: its output is a large multiple of slot 0's r (towards the
    neighbour), added after the encoder through a wrapper with the same interface."""
    class Toward(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, feat):
            return self.inner(feat) * 0.0 + gain * feat[:, 4:6]

    cert.core.enc = Toward(cert.core.enc)
    return cert


@pytest.mark.parametrize("encoder", ["mlp", "deepsets", "gnn"])
def test_corrupted_encoder_is_refuted_with_a_confirmed_counterexample(system, tmp_path, encoder):
    """An encoder that steers towards the neighbour: the pair query through the policy gets 'sat',
    and the counterexample re-evaluates <= 0 in float64 torch and in onnxruntime.  With half the
    default neighbour push (agent_gain 2) the encoder decides: dense sampling of the same query with
    the freshly initialised encoder finds no violation (the default push, 4, is strong enough to
    hold the k = 1 condition for every encoder output in this region: there it does not decide)."""
    # free space, gate = 1, no obstacle push
    cfg = RobotCertConfig(pair_region=[[1.0, 4.0, -3.0, 3.0]], agent_gain=2.0, agent_learned=False)
    fresh = RobotCertificate(system, cfg, encoder=encoder, seed=5)
    q0 = [q for q in build_pair_queries(fresh, ks=[1]) if q.kind == "pair_barrier"][0]
    with torch.no_grad():
        assert float(q0.module(q0.sample(100000, torch.Generator().manual_seed(0))).min()) > 0.0
    cert = _toward_neighbour_encoder(RobotCertificate(system, cfg, encoder=encoder, seed=5))
    q = [q for q in build_pair_queries(cert, ks=[1]) if q.kind == "pair_barrier"][0]
    r = verify_queries([q], 60.0)[0]
    assert r.verdict == "sat", r.message
    x = np.asarray(r.counterexample["x"], dtype=np.float64)
    lo, hi = np.min([b[0] for b in q.boxes], 0), np.max([b[1] for b in q.boxes], 0)
    assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)
    m64 = copy.deepcopy(q.module).double()
    with torch.no_grad():
        assert float(m64(torch.as_tensor(x).reshape(1, -1)).min()) <= 0.0
    from corwa_crown.benchmark import export_condition
    from corwa_crown.spec.ort import run_onnx
    path = tmp_path / "pair.onnx"
    export_condition(copy.deepcopy(q.module).float(), q.n_in, path, q.boxes[:4])
    assert float(np.min(run_onnx(str(path), x.reshape(1, -1)))) <= 1e-6


def test_pair_fingerprints_tell_roles_slots_and_forms_apart(system):
    """Two pair queries that differ only in a module constant (role scale, slot, drift) must never
    share a cached verdict.  (pair_crowd None: with the default split the k = 2 'apart' queries of
    slots 0 and 1 are the same function, slot l alone, and share a fingerprint on purpose.)"""
    from corwa_crown.certificate.query import query_fingerprint
    cert = RobotCertificate(system, RobotCertConfig(pair_crowd=None), encoder="deepsets")
    qs = build_pair_queries(cert) + [q for q in build_pair_queries(cert, agnostic=True) if q.kind != "pair_far"]
    fps = [query_fingerprint(q) for q in qs]
    assert len(set(fps)) == len(fps)


@pytest.mark.parametrize("gain,expect", [(6.0, "unsat"), (0.0, "sat")])
def test_agnostic_single_neighbour_query(system, gain, expect):
    """k = 1, policy-agnostic form (every encoder output), designed neighbour push: proven with the
    designed push at gain 6, refuted without it; dense sampling agrees with the verdict, and the counterexample re-evaluates."""
    cert = RobotCertificate(system, RobotCertConfig(agent_gain=gain, agent_learned=False), encoder="deepsets")
    qs = [q for q in build_pair_queries(cert, ks=[1], agnostic=True) if q.kind == "pair_barrier"]
    # a box budget decides (the timeout is a safety cap), so a busy machine does not change the verdict
    res = verify_queries(qs, 900.0, max_boxes=60000)
    assert [r.verdict for r in res] == [expect] * len(qs), [r.message for r in res]
    for q, r in zip(qs, res):
        z = q.sample(200000, torch.Generator().manual_seed(1)).double()
        m64 = copy.deepcopy(q.module).double()
        with torch.no_grad():
            lo = float(m64(z).min())
            if expect == "unsat":
                assert lo > 0.0, q.name
            else:
                x = torch.as_tensor(r.counterexample["x"], dtype=torch.float64).reshape(1, -1)
                assert float(m64(x).min()) <= 0.0


def test_two_neighbours_apart_proven_crowded_refuted(system):
    """k = 2, agnostic, pair_crowd = agent_band: with the other neighbour at L-inf distance >= 0.5
    the slot-0 query (exactly reduced to slot 0 alone, drift D_2) is proven; the crowded remainder
    (both neighbours within 0.5: a robot squeezed between two) is refuted for every policy, with a
    counterexample that re-evaluates in float64."""
    cert = RobotCertificate(system, RobotCertConfig(pair_crowd=0.5, pair_crowded_queries=True, agent_learned=False),
                            encoder="deepsets")
    qs = {q.name: q for q in build_pair_queries(cert, ks=[2], agnostic=True)}
    assert {"pair_n2_s0_follower", "pair_n2_s0_follower_crowded1", "pair_n2_s1_leader_crowded0"} <= set(qs)
    apart, crowded = qs["pair_n2_s0_follower"], qs["pair_n2_s0_follower_crowded1"]
    assert apart.module.drift == pytest.approx(pair_drift(cert, 2))
    ra, rc = verify_queries([apart, crowded], 900.0, max_boxes=60000)
    assert ra.verdict == "unsat", ra.message
    assert rc.verdict == "sat", rc.message
    x = torch.as_tensor(rc.counterexample["x"], dtype=torch.float64).reshape(1, -1)
    with torch.no_grad():
        assert float(copy.deepcopy(crowded.module).double()(x).min()) <= 0.0
    with torch.no_grad():
        assert float(copy.deepcopy(apart.module).double()(apart.sample(200000).double()).min()) > 0.0


def test_assumption_stats_on_a_known_rollout(system):
    """Robot 1 at 0.2 m from robot 0 (below d), robot 2 at 0.4 m on the other side (both within
    L-inf 0.5 of robot 0: crowded), robot 3 far; one step later all far apart."""
    from corwa_crown.scenarios.robots.pair_barrier import pair_assumption_stats
    cert = RobotCertificate(system, RobotCertConfig(pair_crowd=0.5), encoder="deepsets")
    s0 = np.array([[2.0, 0.0, 0.0], [2.2, 0.0, 0.0], [1.6, 0.0, 0.0], [2.0, 3.0, 0.0]])
    s1 = np.array([[2.0, 0.0, 0.0], [3.5, 0.0, 0.0], [0.5, 0.0, 0.0], [2.0, 3.0, 0.0]])
    st = np.stack([s0, s1])[None]
    out = pair_assumption_stats(system, st, cert)
    assert out["min_pair_distance"] == pytest.approx(0.2)
    assert out["pair_steps_below_d"] == 1
    assert out["crowded_robot_steps"] == 1
    assert out["A2_violations"] == 0          # K = 2 slots: robots 1 and 2 are robot 0's two nearest
    assert out["robot_steps"] == 8


def test_sixteen_robot_pair_queries_are_the_four_robot_ones(system):
    """Same K, constants and nets: every pair query of the 16-robot team has the fingerprint of a
    4-robot one (reuse), and the Upsilon_pair report covers all 120 pairs."""
    from corwa_crown.certificate.query import query_fingerprint
    from corwa_crown.scenarios.robots.demo import sixteen_robot_config
    c4 = RobotCertificate(system, RobotCertConfig(pair_crowd=0.5), seed=2)
    s16 = RobotTeamSystem(sixteen_robot_config(system.cfg))
    c16 = RobotCertificate(s16, RobotCertConfig(pair_crowd=0.5), seed=2)
    c16.load_state_dict(c4.state_dict())
    for agn in (False, True):
        fp4 = {query_fingerprint(q) for q in build_pair_queries(c4, agnostic=agn)}
        q16 = build_pair_queries(c16, agnostic=agn)
        assert q16 and all(query_fingerprint(q) in fp4 for q in q16)
    rep = pair_coupling_report(c16)
    assert rep["pairs"] == 120 and rep["ok"]


@pytest.mark.parametrize("encoder", ["mlp", "deepsets", "gnn"])
def test_agnostic_query_covers_the_learned_encoder(system, encoder):
    """Why the agnostic pair queries prove the statement *through* the learned encoder: at every
    observed neighbourhood of a push-free follower, the encoder's term t = v_box tanh(gate enc + (1 -
    gate) prior) lies in the agnostic query's t box, and the agnostic module at (r_1..r_k, t) equals
    the pair condition with the deployed twist (encoder, neighbour push and clamps of the real
    pipeline).  So each point of the query through the encoder (inputs p, e^, slots, masks) maps to
    a point of the agnostic query with the same output, and an agnostic proof covers it.  Weights
    scaled x5 so the encoder term is far from the prior."""
    from corwa_crown.scenarios.robots.pair_barrier import PairAgnosticQuery
    from corwa_crown.scenarios.robots.queries import _slot_feat
    cert = RobotCertificate(system, RobotCertConfig(), encoder=encoder, seed=4)
    with torch.no_grad():
        for prm in cert.core.enc.parameters():
            prm.mul_(5.0)
    c = cert.cfg
    x = _random_team(system, 3000, torch.Generator().manual_seed(2), 1.5)
    n_checked = 0
    for i, (p, e, r, mask, v, (s, s0)) in enumerate(_local(system, cert, x)):
        if i == 0:
            continue    # the gated leader: its scale is covered by the corner queries (test_robots_learned_push)
        with torch.no_grad():
            free = (cert.core.push(p) == 0).all(1)
        k = mask.sum(1).long()
        for kk in range(1, cert.K + 1):
            rows = free & (k == kk)
            if not rows.any():
                continue
            rs = [r[rows, j] for j in range(kk)]
            with torch.no_grad():
                feat = _slot_feat(p[rows], e[rows], rs, cert.K)
                t = cert.core.learned(feat, use_enc=True, use_agent=False)
            assert float(t.abs().max()) <= c.v_box + 1e-6
            z = torch.cat(rs + [t], 1).double()
            for l in range(kk):
                m = copy.deepcopy(PairAgnosticQuery(cert, kk, l, pair_drift(cert, kk), 1.0)).double()
                with torch.no_grad():
                    got = m(z).numpy()[:, 0]
                rl = r[rows, l].double().numpy()
                cond = pair_condition_reference(v[rows].numpy(), rl, c.pair_distance, c.a_pair, pair_drift(cert, kk))
                want = np.maximum(cond, -GUARD * (np.sum(rl * rl, 1) - c.pair_distance ** 2))
                np.testing.assert_allclose(got, want, atol=2e-4, rtol=1e-4, err_msg=f"robot {i} k {kk} slot {l}")
                n_checked += len(got)
    assert n_checked > 3000
