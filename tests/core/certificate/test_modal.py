"""The modal vector certificate of the default demo (configs/train_platoon.yaml).

Checks, independent of the verifier unless named: the design's coupling matrix is
a valid comparison system; the modal-coordinate queries compute exactly the
state-coordinate formulas at the mapped points; their boxes cover the domain D;
every one of the 21 designed queries survives dense float64 sampling; the
verifier proves a Lyapunov query and refutes a deliberately broken one (with a
counterexample that re-evaluates as a violation); 1,000 closed-loop runs from the
initial set stay safe and end in the goal box.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.certificate import build_conditions, condition_spec
from corwa_crown.certificate.checks import check_all
from corwa_crown.certificate.modal import to_state
from corwa_crown.certify import build_certificate_nets, load_certify_config
from corwa_crown.nets import component_edges, coupling_edges
from corwa_crown.systems import make
from corwa_crown.train.priors import apply_modal_prior, modal_design

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[3]


def _designed(cfg=None):
    cfg = cfg or load_certify_config(ROOT / "configs" / "train_platoon.yaml")
    system = make(cfg.system_name, config=cfg.system)
    torch.manual_seed(0)
    nets = build_certificate_nets(system, cfg)
    apply_modal_prior(system, nets, cfg.prior.modal_slack, cfg.prior.modal_delta_floor, cfg.prior.phi_scale)
    return cfg, system, nets


@pytest.fixture(scope="module")
def designed():
    return _designed()


def test_design_is_a_valid_comparison_system(designed):
    cfg, system, nets = designed
    des = modal_design(system, cfg.prior.modal_slack, cfg.prior.modal_delta_floor)
    L, d = des["Lambda"], des["delta"]
    assert L.shape == (6, 6) and np.all(d > 0)
    # Metzler, lower triangular, I + T Lambda >= 0, rates = the modes' (1 - slack) share
    assert np.all(L - np.diag(np.diag(L)) >= 0) and np.allclose(np.triu(L, 1), 0)
    assert np.all(np.eye(6) + system.dt * L >= 0)
    for i in range(3):
        mu = des["moduli"][i]
        np.testing.assert_allclose(np.diag(L)[2 * i:2 * i + 2], -(1 - mu) * (1 - cfg.prior.modal_slack) / system.dt)
    # the modal rows diagonalise the closed loop: l_k A = mu_k l_k
    from corwa_crown.train.priors import closed_loop_jacobian
    A = closed_loop_jacobian(system, 0)
    R, mu = des["rows"][0], des["moduli"][0]
    np.testing.assert_allclose(R @ A, mu[:, None] * R, atol=1e-12)
    co = build_conditions(system, nets, cfg.certificate)[0].module.coeffs.get()
    ch = check_all(co["Lambda"], co["Upsilon"], co["delta"], co["b"], system.dt, edges=coupling_edges(system),
                   c_hat=co["c"], lambda_edges=component_edges(system, 2))
    assert ch["ok"], ch


def test_modal_queries_equal_state_queries_at_mapped_points(designed):
    cfg, system, nets = designed
    modal = {c.name: c for c in build_conditions(system, nets, cfg.certificate)}
    plain_cfg = dataclasses.replace(cfg.certificate, coordinates="state", guard=False)
    plain = {c.name: c for c in build_conditions(system, nets, plain_cfg)}
    g = torch.Generator().manual_seed(1)
    n_checked = 0
    for name, c in modal.items():
        if c.kind not in ("lyapunov", "barrier", "domain"):
            continue
        assert c.input_names[0].startswith("y1_"), c.input_names
        y = c.sample(3000, g, torch.float32)
        x = to_state(c, y)
        with torch.no_grad():
            a = c(y)
            b = plain[name](x)
        if c.kind == "lyapunov":  # split outputs: the minimum of each pair is the plain output
            m = a.shape[1] // 2
            a = torch.minimum(a[:, :m], a[:, m:])
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=2e-5, err_msg=name)
        n_checked += 1
    assert n_checked == 9


def test_modal_boxes_cover_the_domain(designed):
    """Points of D = {x in X, V_k <= b_k} (sampled in state coordinates) all map into
    the union of the orthant boxes of their modal query."""
    cfg, system, nets = designed
    conds = {c.name: c for c in build_conditions(system, nets, cfg.certificate)}
    b = conds["lyapunov_1"].module.coeffs.get()["b"]
    g = torch.Generator().manual_seed(2)
    for i in range(3):
        op = system.operating_box(i)
        x = op.sample(200000, g, dtype=torch.float64)
        with torch.no_grad():
            V = nets.V[i].double()(x).numpy()
            nets.V[i].float()
        inD = np.all(V <= b[2 * i:2 * i + 2][None, :], axis=1)
        assert inD.sum() > 1000
        c = conds[f"domain_{i + 1}"]
        W = c.module.in_W.detach().double().numpy().T[:2, :2]
        off = c.module.in_b.detach().double().numpy()[:2]
        y = np.linalg.solve(W, (x.numpy()[inD] - off).T).T
        lo = np.min([bx[0][:2] for bx in c.boxes], axis=0)
        hi = np.max([bx[1][:2] for bx in c.boxes], axis=0)
        assert np.all(y >= lo - 1e-9) and np.all(y <= hi + 1e-9), i


def test_every_designed_query_survives_dense_sampling(designed):
    cfg, system, nets = designed
    conds = build_conditions(system, nets, cfg.certificate)
    assert len(conds) == 21
    nets64 = nets.double()
    g = torch.Generator().manual_seed(3)
    try:
        for c in conds:
            c.module.double()
            z = c.sample(40000, g, torch.float64)
            with torch.no_grad():
                y = c(z)
            assert torch.all(y > 0), (c.name, float(y.min()))
    finally:
        nets64.float()
        for c in conds:
            c.module.float()


def test_verifier_proves_designed_and_refutes_broken_lyapunov(designed):
    """lyapunov_1 of the design is proven; with follower 2's coupling to its
    predecessor cut to a tenth, lyapunov_2 must be refuted (never certified), and
    its counterexample re-evaluates as a violation."""
    from corwa_crown.verify.api import verify

    cfg, system, nets = designed
    conds = {c.name: c for c in build_conditions(system, nets, cfg.certificate)}
    r = verify(conds["lyapunov_1"].module, condition_spec(conds["lyapunov_1"]), timeout=60)
    assert r.verdict == "unsat", r.summary()
    cfg2, system2, nets2 = _designed(cfg)
    L = nets2.Lambda.numpy()
    L[2:4, 0:2] *= 0.1
    from corwa_crown.train.priors import set_coupling
    with torch.no_grad():
        set_coupling(nets2.Lambda, L)
    bad = {c.name: c for c in build_conditions(system2, nets2, cfg2.certificate)}["lyapunov_2"]
    r2 = verify(bad.module, condition_spec(bad), timeout=60)
    assert r2.verdict == "sat", r2.summary()
    x = torch.as_tensor(np.asarray(r2.counterexample.x, dtype=np.float64)).reshape(1, -1)
    with torch.no_grad():
        assert float(bad.module.double()(x).min()) <= 0.0


def test_designed_controller_1000_runs_safe_and_reach_goal(designed):
    """The certified controller (the clipped nominal law as a bounded policy) from
    1,000 random initial states in X_I, 2,000 steps, under every leader profile
    (constant, random, trace): never unsafe, and every run ends with all followers
    in the goal box."""
    from corwa_crown.scenarios.platoon.sim import leader_profiles, nets_controller, rollout, sample_initial_states

    cfg, system, nets = designed
    ctrl = nets_controller(system, nets)
    x0 = sample_initial_states(system, 1000, seed=7)
    goal = system.goal_box(0)
    for name, prof in leader_profiles(system).items():
        res = rollout(system, ctrl, prof, x0, 2000, 0)
        st = res.states                                   # (B, T+1, q, 2)
        assert float(st[..., 0].min()) >= system.cfg.s_min, name
        last = st[:, -1]
        inside = np.all((last >= goal.lo) & (last <= goal.hi), axis=(1, 2))
        assert inside.all(), (name, int((~inside).sum()))


def test_goal_levels_of_earlier_agents_do_not_move_when_later_rows_change():
    """c = (-Lambda)^-1 delta by forward substitution for a lower-triangular Lambda:
    changing a later agent's row leaves earlier entries bit-identical (a dense
    solve moved them by ~1e-15, which changed frozen agents' proof fingerprints)."""
    from corwa_crown.certificate.checks import goal_levels
    rng = np.random.default_rng(0)
    L = np.tril(rng.uniform(0.0, 0.5, (12, 12)), -1) - np.diag(rng.uniform(0.1, 2.0, 12))
    d = rng.uniform(0.0, 1.0, 12)
    c1 = goal_levels(L, d)
    np.testing.assert_allclose(c1, np.linalg.solve(-L, d), rtol=1e-12)
    L2, d2 = L.copy(), d.copy()
    L2[8:, :] *= 1.7
    L2[8:, 8:] = np.diag(np.diag(L)[8:]) * 1.3
    d2[8:] += 5.0
    c2 = goal_levels(L2, d2)
    assert np.array_equal(c1[:8], c2[:8])


def test_verify_first_keeps_a_certificate_that_already_holds(tmp_path):
    """train.verify_first: round 0 verifies before any training; when every query
    is proven nothing is trained and the nets stay exactly as designed."""
    from corwa_crown.train.cegis import Cegis

    cfg, system, nets = _designed()
    cert = dataclasses.replace(cfg.certificate, kinds=["init_level", "goal", "domain"])
    tc = dataclasses.replace(cfg.train, verify_first=True, progress=False, time_budget=120.0, max_rounds=3)
    before = {k: v.clone() for k, v in nets.state_dict().items()}
    res = Cegis(system, nets, cert, tc, out=tmp_path).run()
    assert res.all_unsat and res.rounds == 0
    assert res.history[0]["round"] == 0 and res.history[0]["unsat"] == 9 and res.train_seconds == 0.0
    assert all(torch.equal(before[k], v) for k, v in nets.state_dict().items())


def test_modal_config_mismatch_is_a_clear_error(tmp_path):
    """prior.kind / certificate.coordinates modal with a scalar V, or a bad V_abs:
    a ConfigError at load time naming the file and the fields."""
    import yaml
    from corwa_crown.systems.configio import ConfigError

    d = yaml.safe_load((ROOT / "configs" / "train_platoon.yaml").read_text())
    d["nets"]["V_components"] = 1
    p = tmp_path / "bad_modal.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match=r"bad_modal.yaml: .*nets.V_components is 1, needs 2"):
        load_certify_config(p)
    d["nets"]["V_components"], d["nets"]["V_abs"] = 2, "relux"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match=r"bad_modal.yaml: nets.*V_abs"):
        load_certify_config(p)


def test_goal_inclusion_implies_the_state_goal_condition(designed):
    """Outside the goal box (state coordinates, dense samples) some component of the
    designed V exceeds its goal level: what the modal GoalInclusion query stands for."""
    cfg, system, nets = designed
    conds = build_conditions(system, nets, cfg.certificate)
    c = conds[0].module.coeffs.get()["c"]
    from corwa_crown.certificate.domains import goal_complement_boxes, sample_boxes
    g = torch.Generator().manual_seed(4)
    for i in range(3):
        x = sample_boxes(goal_complement_boxes(system, i), 100000, g, torch.float64)
        with torch.no_grad():
            V = nets.V[i].double()(x).numpy()
            nets.V[i].float()
        assert np.all(np.max(V - c[2 * i:2 * i + 2][None, :], axis=1) > 0), i
