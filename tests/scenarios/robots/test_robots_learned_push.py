"""The learned neighbour push (issue 16): a ReLU net inside a designed envelope decides the
inter-robot pair barrier queries.  Zeroed or freshly initialised it gets them refuted with
counterexamples that re-evaluate in float64 torch and in onnxruntime; trained on the queries'
hinge loss it gets them proven, and dense sampling agrees.  Also: the envelope holds, the
gated leader's three corner queries cover every scale in [leader_scale, 1], and the
fingerprints see the push net exactly where a query reads it."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from corwa_crown.certificate.query import query_fingerprint
from corwa_crown.scenarios.robots.cegis import RobotCegisConfig, depends_on_training, robot_queries, verify_queries
from corwa_crown.scenarios.robots.certificate import RobotCertConfig, RobotCertificate
from corwa_crown.scenarios.robots.pair_barrier import build_pair_queries, pair_condition_reference, pair_drift
from corwa_crown.scenarios.robots.policy import _clamp
from corwa_crown.scenarios.robots.system import RobotTeamSystem

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def system():
    return RobotTeamSystem()


def _n1(cert):
    return {q.name: q for q in build_pair_queries(cert, ks=[1], agnostic=True) if q.kind == "pair_barrier"}


def _zero_push(cert):
    cert.core.agent.zero_()
    return cert


def _confirm(q, r, tmp_path):
    """The counterexample lies in a box and re-evaluates <= 0 in float64 torch and onnxruntime."""
    x = np.asarray(r.counterexample["x"], dtype=np.float64)
    assert any(np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9) for lo, hi in q.boxes)
    with torch.no_grad():
        assert float(copy.deepcopy(q.module).double()(torch.as_tensor(x).reshape(1, -1)).min()) <= 0.0
    from corwa_crown.benchmark import export_condition
    from corwa_crown.spec.ort import run_onnx
    path = tmp_path / f"{q.name}.onnx"
    export_condition(copy.deepcopy(q.module).float(), q.n_in, path, q.boxes[:4])
    assert float(np.min(run_onnx(str(path), x.reshape(1, -1)))) <= 1e-6


def test_envelope_support_and_size(system):
    """|push| <= gain relu(min(band - |r|_inf, slope |r|_inf)) per axis, so it is 0 for
    |r|_inf >= band (the Lyapunov queries' exact reduction) and at r = 0 (padded slots),
    whatever the weights (a net with huge weights included)."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=3)
    ag = cert.core.agent
    assert ag.learned
    with torch.no_grad():
        for p in ag.net.parameters():
            if p.requires_grad:
                p.mul_(40.0)
        r = (torch.rand(200000, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1) * 1.2
        r[:1000] = 0.0
        out = ag([r])
        linf = r.abs().amax(1, keepdim=True)
        env = ag.gain * torch.clamp(torch.minimum(ag.band - linf, ag.slope * linf), min=0.0)
        assert torch.all(out.abs() <= env + 1e-5)
        assert torch.all(out[(linf >= ag.band).squeeze(1)] == 0.0)
        assert torch.all(out[:1000] == 0.0)
        assert float(out.abs().max()) > 0.5   # not trivially zero


@pytest.mark.parametrize("how", ["zeroed", "fresh"])
def test_zeroed_or_fresh_push_is_refuted(system, tmp_path, how):
    """The learned part decides: with the push net zeroed (no repulsion) or freshly initialised,
    every k = 1 pair query (both roles, the leader's corners) is refuted, with a confirmed
    counterexample; the policy-free pair_far query does not read the net."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=0)
    if how == "zeroed":
        _zero_push(cert)
    qs = _n1(cert)
    assert set(qs) == {"pair_n1_s0_leader", "pair_n1_s0_leader_unclipped", "pair_n1_s0_follower"}
    res = verify_queries(list(qs.values()), 600.0, max_boxes=20000)
    refuted = [(q, r) for q, r in zip(qs.values(), res) if r.verdict == "sat"]
    # the zeroed push refutes all three; a fresh random one at least the follower's
    if how == "zeroed":
        assert len(refuted) == 3, [r.verdict for r in res]
    else:
        assert "pair_n1_s0_follower" in {q.name for q, _ in refuted}, [r.verdict for r in res]
    for q, r in refuted:
        _confirm(q, r, tmp_path)


def _train_push(cert, qs, steps=1500, seed=0):
    """Adam on the push net alone with the queries' hinge loss (margin 0.03) on box samples plus a
    buffer of PGD low points (the CEGIS loop's attack), refreshed every 250 steps."""
    from corwa_crown.scenarios.robots.cegis import _attack
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam([p for p in cert.core.agent.net.parameters() if p.requires_grad], lr=3e-3)
    bufs = {q.name: torch.zeros(0, q.n_in) for q in qs}
    for i in range(steps):
        loss = sum(torch.relu(0.03 - q.module(torch.cat([q.sample(256, g), bufs[q.name]]))).mean() for q in qs)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (i + 1) % 250 == 0:
            for q in qs:
                cex = _attack(q, 8, seed + i)
                with torch.no_grad():
                    bad = cex[q.module(cex).min(dim=1).values < 0.03]
                bufs[q.name] = torch.cat([bufs[q.name], bad])[-256:]
    return cert


def test_trained_push_is_proven_and_sampling_agrees(system):
    """Trained on the hinge loss of the k = 1 follower query only, the push net gets that query
    proven (a box budget decides); 2 * 10^5 float64 samples find no violation."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=0)
    q = _n1(cert)["pair_n1_s0_follower"]
    _train_push(cert, [q])
    r = verify_queries([q], 900.0, max_boxes=60000)[0]
    assert r.verdict == "unsat", (r.message, r.certified_fraction)
    z = q.sample(200000, torch.Generator().manual_seed(1)).double()
    with torch.no_grad():
        assert float(copy.deepcopy(q.module).double()(z).min()) > 0.0
    # the same weights with the envelope's net zeroed: refuted (the trained part carried the proof)
    r0 = verify_queries([_n1(_zero_push(cert))["pair_n1_s0_follower"]], 600.0, max_boxes=20000)[0]
    assert r0.verdict == "sat"


def test_leader_corners_cover_every_scale(system):
    """The gated leader's scale s lies in [leader_scale, 1]; the queries are posed only at s =
    leader_scale (clipped), s = 1 unclipped and s = 1 clipped (the followers' query).  For random
    (r, t) the condition along s in [leader_scale, 1] is never below the smallest of the three
    (the convexity argument of pair_barrier.agnostic_forms), in float64."""
    cc = RobotCertConfig()
    cert = RobotCertificate(system, cc, encoder="deepsets", seed=1)
    core = cert.core.double()
    g = torch.Generator().manual_seed(0)
    n = 20000
    r = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * 0.55
    t = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * cc.v_box
    with torch.no_grad():
        a = _clamp(t + core.agent([r]), -cc.v_box, cc.v_box)
        D = pair_drift(cert, 1)

        def c(v):
            return pair_condition_reference(v.numpy(), r.numpy(), cc.pair_distance, cc.a_pair, D)

        corners = np.minimum(np.minimum(c(core.clamp(cc.leader_scale * a)), c(a)), c(core.clamp(a)))
        for s in np.linspace(cc.leader_scale, 1.0, 29):
            assert np.all(c(core.clamp(float(s) * a)) >= corners - 1e-12)


def test_fingerprints_see_the_push_net_where_it_is_read(system):
    """Changing the push net changes every agnostic pair query's fingerprint (and makes it a
    trained query), but not barrier_decrease's, the reduced Lyapunov queries' or pair_far's: those
    never evaluate it, so the encoder variants still share their verdicts."""
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=0)
    cfg = RobotCegisConfig()
    qs = {q.name: q for q in robot_queries(cert, cfg)}
    pair = [n for n, q in qs.items() if q.kind == "pair_barrier"]
    assert pair and all(depends_on_training(qs[n], cfg) for n in pair)
    fixed = ["barrier_decrease", "lyap_leader_n1", "pair_far"]
    fp0 = {n: query_fingerprint(q) for n, q in qs.items()}
    with torch.no_grad():
        next(p for p in cert.core.agent.net.parameters() if p.requires_grad).add_(0.1)
    fp1 = {n: query_fingerprint(q) for n, q in qs.items()}
    assert all(fp1[n] != fp0[n] for n in pair)
    assert all(fp1[n] == fp0[n] for n in fixed)
    # a blind (non-cooperative) policy has no neighbour push: no pair queries at all
    assert not [q for q in robot_queries(cert, RobotCegisConfig(blind=True)) if q.kind.startswith("pair")]


def test_demo_pair_section_reports_coupling_assumptions_and_zeroed_ablation(system):
    """The demo's pair section on a short rollout: Upsilon_pair ok, the assumption counts come from
    the rollout, and with the push net zeroed every pair query is refuted (the trained push is what a
    proof rests on; the certificate passed in is left untouched)."""
    from corwa_crown.scenarios.robots.demo import pair_section
    from corwa_crown.scenarios.robots.metrics import simulate
    from corwa_crown.scenarios.robots.nominal import policies_controller
    cert = RobotCertificate(system, RobotCertConfig(), encoder="deepsets", seed=0)
    before = {k: v.clone() for k, v in cert.state_dict().items()}
    ro = simulate(system, policies_controller(system, cert.policies()), x0=system.initial_states(
        2, torch.Generator().manual_seed(0)), n_steps=20)
    out = pair_section(system, cert, RobotCegisConfig(query_timeout_s=600.0), ro, cache={}, max_boxes=2000)
    assert out["coupling"]["ok"]
    assert out["assumptions"]["runs"] == 2 and out["assumptions"]["robot_steps"] == 2 * 21 * system.q
    z = out["zeroed_push"]
    assert z["n_queries"] == len(z["verdicts"]) > 0 and z["n_sat"] == z["n_queries"], z
    assert all(torch.equal(before[k], v) for k, v in cert.state_dict().items())
