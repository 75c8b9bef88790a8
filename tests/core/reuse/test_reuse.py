"""Certificate reuse (corwa_crown.reuse): maps, refusals, sparse checks vs dense numpy.

Sources here carry FAKE verdicts (fake_verdicts): these tests are about the
reuse logic, not about verification."""
import dataclasses
import json
import time
from fractions import Fraction

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.scenarios.platoon.targets import PlatoonTarget
from corwa_crown.reuse import (affine_sign, check_hurwitz, fake_verdicts, find_map, reuse_certificate,
                               set_couplings, source_from_nets, tie_agents)
from corwa_crown.scenarios.platoon.leader import LeaderConfig
from corwa_crown.scenarios.platoon.system import PlatoonConfig, PlatoonSystem

torch.set_num_threads(1)


def _source(q=3, tie=True, uniform=True, lam=(-0.2, 0.1), mu=(-1.0, 0.1), delta=0.05, b=1.0, c_hat=1.0,
            cfg=None, verdicts=None):
    torch.manual_seed(0)
    system = PlatoonSystem(cfg or PlatoonConfig(n_followers=q))
    nets = build_platoon_nets(system)
    if tie:
        tie_agents(nets, 1, list(range(2, q)))  # followers 2..q share nets
    src = source_from_nets(system, nets, verdicts or fake_verdicts(system))
    if uniform:
        src = set_couplings(src, lam[0], lam[1], mu[0], mu[1], delta, b, c_hat)
    return src


def _target(src, n, **kw):
    return PlatoonTarget(dataclasses.replace(src.system.cfg, n_followers=n), **kw)


def _dense_abscissa(M):
    return float(np.linalg.eigvals(M.toarray() if sp.issparse(M) else M).real.max())


# -- maps -----------------------------------------------------------------------------------
def test_chain_extends_through_interior_follower():
    src = _source()
    rep = reuse_certificate(src, n_agents=10)
    assert rep.certified, rep.reasons
    assert rep.phi.tolist() == [0, 1] + [2] * 8
    assert rep.mapping["counts"] == {"follower 1": 1, "follower 2": 1, "follower 3": 8}
    L = rep.assembled.Lambda.toarray()
    np.testing.assert_array_equal(L[:3, :3], src.Lambda)  # the prefix is the source itself
    expect = np.diag(np.full(10, -0.2)) + np.diag(np.full(9, 0.1), -1)
    np.testing.assert_array_equal(L, expect)
    assert rep.checks["Lambda"]["hurwitz"] and rep.checks["Lambda"]["method"].startswith("triangular")
    assert _dense_abscissa(L) < 0


def test_same_size_identity_map_with_chain_levels():
    """Untied nets and b = beta c (c grows along the chain): only the identity map fits."""
    src = _source(tie=False, uniform=False)
    assert not np.all(src.b == src.b[0])
    rep = reuse_certificate(src, n_agents=3)
    assert rep.certified, rep.reasons
    assert rep.phi.tolist() == [0, 1, 2]


def test_growing_levels_refused_beyond_source():
    src = _source(tie=True, uniform=False)
    rep = reuse_certificate(src, n_agents=5)
    assert rep.verdict == "refused"
    text = " ".join(rep.reasons)
    assert "level b_3" in text and "exceeds b_2" in text


def test_untied_nets_refused_beyond_source():
    src = _source(tie=False)
    rep = reuse_certificate(src, n_agents=4)
    assert rep.verdict == "refused"
    assert "nets differ" in " ".join(rep.reasons)


def test_find_map_short_target_uses_prefix():
    src = _source()
    m = find_map(src, _target(src, 2))
    assert m.ok and m.phi.tolist() == [0, 1]


# -- refusals ---------------------------------------------------------------------------------
@pytest.mark.parametrize("field,value,word", [("u_max", 4.0, "control box U (u_max) differs"),
                                              ("dt", 0.05, "dt differs")])
def test_refuse_follower_with_other_parameter(field, value, word):
    src = _source()
    rep = reuse_certificate(src, target=_target(src, 8, overrides={5: {field: value}}))
    assert rep.verdict == "refused"
    assert any("target follower(s) 6:" in r and word in r for r in rep.reasons), rep.reasons
    assert not any("target follower(s) 5:" in r for r in rep.reasons)


def test_refuse_extra_neighbour():
    src = _source()
    rep = reuse_certificate(src, target=_target(src, 8, extra=[(6, 2)]))
    assert rep.verdict == "refused"
    assert any("target follower(s) 7:" in r and "neighbour roles differ" in r for r in rep.reasons), rep.reasons


def test_refuse_larger_leader_domain_accept_smaller():
    src = _source()
    base = src.system.cfg
    wide = dataclasses.replace(base, n_followers=6, leader=LeaderConfig(speed_range=[12.0, 18.0]))
    rep = reuse_certificate(src, target=PlatoonTarget(wide))
    assert rep.verdict == "refused"
    assert any("domain nbr0.state [12..18] is not inside the verified [13.5..16.5]" in r for r in rep.reasons), \
        rep.reasons
    narrow = dataclasses.replace(base, n_followers=6, leader=LeaderConfig(speed_range=[14.0, 16.0]))
    assert reuse_certificate(src, target=PlatoonTarget(narrow)).certified


def test_refuse_larger_operating_box():
    src = _source()
    rep = reuse_certificate(src, target=_target(src, 6, overrides={3: {"operating": {"s": [0.0, 45.0],
                                                                                         "v": [9.0, 21.0]}}}))
    assert rep.verdict == "refused"
    assert any("target follower(s) 4:" in r and "operating_box differs" in r for r in rep.reasons), rep.reasons


def test_refuse_source_query_not_unsat():
    sys3 = PlatoonSystem(PlatoonConfig(n_followers=3))
    v = fake_verdicts(sys3)
    v["barrier_3"] = "unknown"
    src = _source(verdicts=v)
    rep = reuse_certificate(src, n_agents=10)
    assert rep.verdict == "refused"
    assert any("barrier_3: 'unknown'" in r and "(8 in all)" in r for r in rep.reasons), rep.reasons
    # a 2-follower target never uses follower 3, so its proofs suffice
    assert reuse_certificate(src, n_agents=2).certified


def test_ring_local_conditions_transfer_but_not_hurwitz():
    """lam_ii = -0.2, lam_{i,i-1} = 0.2, delta = 0: the chain is Hurwitz (diagonal),
    every local query and Lambda b + delta <= 0 transfer to the ring, but the ring
    matrix is singular (eigenvalue -0.2 + 0.2 = 0): no p > 0 with Lambda p < 0."""
    src = _source(lam=(-0.2, 0.2), delta=0.0, b=1.0, c_hat=0.5)
    chain = reuse_certificate(src, n_agents=10)
    assert chain.certified, chain.reasons
    ring = reuse_certificate(src, target=_target(src, 10, topology="ring"))
    assert ring.mapping["found"], ring.reasons  # every agent maps to the interior follower 3
    assert ring.mapping["counts"] == {"follower 3": 10}
    assert ring.checks["levels"]["ok"] and ring.checks["Lambda"]["metzler"]
    assert ring.verdict == "refused"
    assert not ring.checks["Lambda"]["hurwitz"] and ring.checks["Lambda"]["method"].startswith("p-vector")
    assert any("not certified Hurwitz" in r for r in ring.reasons), ring.reasons
    assert _dense_abscissa(ring.assembled.Lambda) > -1e-9


def test_ring_with_dominant_diagonal_certified():
    src = _source(lam=(-0.2, 0.1))
    ring = reuse_certificate(src, target=_target(src, 12, topology="ring"))
    assert ring.certified, ring.reasons
    assert ring.checks["Lambda"]["method"].startswith("p-vector")
    assert _dense_abscissa(ring.assembled.Lambda) < 0


# -- checks against dense numpy ---------------------------------------------------------------
def _random_metzler(rng, n, kind):
    d = rng.uniform(-1.0, 0.3, n)
    if kind == "chain":
        M = np.diag(d) + np.diag(rng.uniform(0, 1, n - 1), -1)
    elif kind == "ring":
        M = np.diag(d) + np.diag(rng.uniform(0, 1, n - 1), -1)
        M[0, n - 1] = rng.uniform(0, 1)
    else:
        M = np.diag(rng.uniform(-2.0, -0.2, n)) + (rng.uniform(size=(n, n)) < 3.0 / n) * rng.uniform(0, 0.6, (n, n))
        np.fill_diagonal(M, np.diag(M) - (rng.uniform(size=n) < 0.5) * rng.uniform(0, 0.2, n))
    return M


@pytest.mark.parametrize("kind", ["chain", "ring", "random"])
def test_hurwitz_matches_dense_eigenvalues(kind):
    rng = np.random.default_rng(1)
    decided = {True: 0, False: 0}
    for trial in range(150):
        n = int(rng.integers(2, 51))
        M = _random_metzler(rng, n, kind)
        if kind == "ring" and trial % 2 == 0:  # push half of the rings towards stability
            M[np.diag_indices(n)] = -np.abs(M.diagonal()) - 1.0
        s = _dense_abscissa(M)
        got = check_hurwitz(sp.csr_matrix(M))["hurwitz"]
        if got:
            assert s < 0, (kind, n, s)   # soundness: never claim Hurwitz wrongly
        if abs(s) > 1e-6:
            assert got == (s < 0), (kind, n, s)
            decided[got] += 1
    assert decided[True] > 5 and decided[False] > 5, decided  # both outcomes exercised


def test_affine_sign_exact_rows():
    """Rows whose float value is within rounding of 0 are decided in rationals."""
    M = sp.csr_matrix(np.array([[-0.2, 0.2], [0.1, 0.2], [1.0, 0.0]]))
    x = np.array([1.0, 1.0])
    y = np.array([0.0, -0.3, -1.0])
    exact = [sum(Fraction(float(a)) * Fraction(float(b)) for a, b in zip(row, x)) + Fraction(float(c))
             for row, c in zip(M.toarray(), y)]
    res = affine_sign(M, x, y, strict=False)
    assert res["n_exact"] >= 2
    assert res["ok"] == all(v <= 0 for v in exact)
    strict = affine_sign(M, x, y, strict=True)
    assert strict["ok"] == all(v < 0 for v in exact)
    assert not strict["ok"]  # row 0 is exactly 0


# -- scale ---------------------------------------------------------------------------------
def test_300_under_one_second():
    src = _source()
    t = time.perf_counter()
    rep = reuse_certificate(src, n_agents=300)
    assert rep.certified and time.perf_counter() - t < 1.0, rep.seconds


def test_100k_chain_certified():
    src = _source()
    t = time.perf_counter()
    rep = reuse_certificate(src, n_agents=100_000)
    wall = time.perf_counter() - t
    assert rep.certified, rep.reasons
    assert rep.mapping["counts"]["follower 3"] == 99_998
    assert rep.assembled.Lambda.nnz == 2 * 100_000 - 1
    assert wall < 30.0, rep.seconds


# -- certificate directory + CLI ---------------------------------------------------------------
def test_cli_on_certificate_directory(tmp_path):
    from corwa_crown.certify import Certificate, CertifyConfig, build_certificate_nets, side_checks, write_certificate
    from corwa_crown.commands import REGISTRY

    cfg = CertifyConfig(system_name="platoon")
    cfg.export.onnx = False
    system = PlatoonSystem(cfg.system)
    torch.manual_seed(0)
    nets = build_certificate_nets(system, cfg)
    queries = [{"name": n, "agent": int(n.rsplit("_", 1)[1]), "condition": n.rsplit("_", 1)[0], "verdict": v,
                "seconds": 0.0, "boxes": 0, "certified_fraction": 1.0, "source": "fake", "round": 0, "message": ""}
               for n, v in fake_verdicts(system).items()]
    report = {"ok": True, "all_unsat": True, "queries": queries, "checks": side_checks(system, nets, cfg.certificate),
              "times": {"total_s": 12.5}}
    cdir = tmp_path / "cert"
    write_certificate(Certificate(system, nets, cfg, report), cdir)
    _, add_args, run = REGISTRY["reuse"]
    import argparse

    p = argparse.ArgumentParser()
    add_args(p)
    assert run(p.parse_args([str(cdir), "--agents", "3", "--out", str(tmp_path / "r3")])) == 0
    r3 = json.loads((tmp_path / "r3" / "report.json").read_text())
    assert r3["verdict"] == "certified" and r3["source"]["source_seconds"] == 12.5
    assert np.load(tmp_path / "r3" / "mapping.npy").tolist() == [0, 1, 2]
    # a CEGIS certificate has per-agent nets and b = beta c: no reuse beyond its length
    assert run(p.parse_args([str(cdir), "--agents", "7", "--out", str(tmp_path / "r7")])) == 1
    r7 = json.loads((tmp_path / "r7" / "report.json").read_text())
    assert r7["verdict"] == "refused" and r7["reasons"]
    assert run(p.parse_args([str(tmp_path / "nope"), "--agents", "3", "--out", str(tmp_path / "x")])) == 2


def test_fingerprint_sees_prior_constants_and_weights():
    from corwa_crown.reuse import agent_net_key

    src = _source()
    nets = src.nets
    k2, k3 = agent_net_key(nets, 1), agent_net_key(nets, 2)
    assert k2 == k3  # tied
    nets.h[2].prior.s_min += 1.0  # a Python-float constant outside the state_dict
    assert agent_net_key(nets, 2) != k2
    nets.h[2].prior.s_min -= 1.0
    with torch.no_grad():
        nets.pi[2].net.body[0].weight[0, 0] += 1e-6
    assert agent_net_key(nets, 2) != k2


def test_hurwitz_hint_and_lu_agree():
    """A ring certified via the levels b as p (hint) and via the LU solve."""
    n = 40
    M = sp.diags([np.full(n, -0.2), np.full(n - 1, 0.1)], [0, -1], format="lil")
    M[0, n - 1] = 0.1
    M = M.tocsr()
    a = check_hurwitz(M, p_hint=np.ones(n))
    b = check_hurwitz(M)
    assert a["hurwitz"] and "hint" in a["method"]
    assert b["hurwitz"] and "LU" in b["method"]
    bad_hint = check_hurwitz(M, p_hint=-np.ones(n))  # an invalid hint is ignored, not trusted
    assert bad_hint["hurwitz"] and "LU" in bad_hint["method"]


def test_shared_modules_give_equal_keys_and_one_parameter_set():
    from corwa_crown.reuse import agent_net_key, share_agents

    torch.manual_seed(0)
    system = PlatoonSystem(PlatoonConfig(n_followers=4))
    nets = build_platoon_nets(system)
    n_before = sum(p.numel() for p in nets.parameters())
    share_agents(nets, 1, [2, 3])
    assert len({agent_net_key(nets, i) for i in (1, 2, 3)}) == 1
    assert agent_net_key(nets, 0) != agent_net_key(nets, 1)
    assert sum(p.numel() for p in nets.parameters()) < n_before
    with torch.no_grad():
        nets.V[1].R.weight.add_(0.5)  # a change through one agent is seen by all sharers
    assert agent_net_key(nets, 3) == agent_net_key(nets, 1)
