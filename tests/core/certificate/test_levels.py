"""The "init" domain-level rule (certificate.levels) and the smooth-phi Lyapunov net."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from corwa_crown.certificate import CertificateConfig, build_conditions, check_levels
from corwa_crown.certificate.levels import init_set_maxima, lattice, smallest_invariant_levels
from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.nets.factory import NetsConfig
from corwa_crown.nets.lyapunov import LyapunovNet
from corwa_crown.systems import Box, make

torch.set_num_threads(1)


def _random_metzler_hurwitz(q: int, rng) -> np.ndarray:
    L = np.diag(-rng.uniform(0.1, 1.0, q))
    for i in range(q):
        for j in range(q):
            if i != j and rng.random() < 0.4:
                L[i, j] = rng.uniform(0.0, 0.3)
    # make it strictly row diagonally dominant -> Hurwitz
    off = L.sum(axis=1) - np.diag(L)
    L[np.diag_indices(q)] = np.minimum(np.diag(L), -(off + 0.05))
    return L


@pytest.mark.parametrize("seed", range(6))
def test_smallest_levels_feasible_and_minimal(seed):
    rng = np.random.default_rng(seed)
    q = 4
    L = _random_metzler_hurwitz(q, rng)
    d = rng.uniform(0.0, 0.2, q)
    floor = rng.uniform(0.0, 2.0, q)
    b = smallest_invariant_levels(L, d, floor)
    assert np.all(b >= floor)
    assert check_levels(L, d, b)["ok"]
    # minimal: lowering any coordinate by 0.1 % breaks the floor or Lambda b + delta <= 0
    for i in range(q):
        bb = b.copy()
        bb[i] *= 0.999
        assert bb[i] < floor[i] or np.any(L @ bb + d > 0)


def test_smallest_levels_chain_is_one_sweep():
    L = np.array([[-0.2, 0, 0], [0.3, -0.2, 0], [0, 0.3, -0.2]])
    d = np.array([0.01, 0.0, 0.0])
    b = smallest_invariant_levels(L, d, [1.0, 1.0, 1.0])
    # b1 = 1, b2 = max(1, 0.3*1/0.2) = 1.5, b3 = 0.3*1.5/0.2 = 2.25 (levels grow along the chain)
    assert np.allclose(b, [1.0, 1.5, 2.25], rtol=1e-8)


def test_smallest_levels_refuses_non_hurwitz():
    L = np.array([[-0.1, 0.2], [0.2, -0.1]])  # Metzler, eigenvalue +0.1
    with pytest.raises(ValueError, match="did not settle"):
        smallest_invariant_levels(L, np.array([0.01, 0.01]), [1.0, 1.0])


def test_lattice_has_corners():
    box = Box(np.array([0.0, 1.0]), np.array([2.0, 3.0]))
    pts = lattice(box, 5).numpy()
    assert pts.shape == (25, 2)
    for c in itertools.product([0.0, 2.0], [1.0, 3.0]):
        assert np.any(np.all(np.isclose(pts, c), axis=1))


def test_init_rule_used_by_frozen_conditions():
    sys = make("platoon")
    torch.manual_seed(0)
    nets = build_platoon_nets(sys)
    cfg = CertificateConfig(levels="init", init_factor=1.1)
    conds = build_conditions(sys, nets, cfg)
    co = conds[0].module.coeffs.get()
    m = init_set_maxima(sys, nets)
    assert np.all(co["b"] >= 1.1 * m * (1 - 1e-12))
    assert check_levels(co["Lambda"], co["delta"], co["b"])["ok"]
    # the init_level query has exactly the factor's room at the lattice maximiser
    il = [c for c in conds if c.kind == "init_level"]
    for c in il:
        x = lattice(Box(*[np.asarray(v) for v in c.boxes[0]]), 33)
        with torch.no_grad():
            y = c.module(x.float())
        assert float(y.min()) > 0.0
    # live coefficients give the same b (no gradient through b)
    live = build_conditions(sys, nets, cfg, live=True)
    bl = live[0].module.coeffs.get()["b"]
    assert not bl.requires_grad
    assert np.allclose(bl.detach().numpy(), co["b"], rtol=1e-5)


def test_config_rejects_bad_level_rule():
    with pytest.raises(ValueError, match="levels"):
        CertificateConfig(levels="bogus")
    with pytest.raises(ValueError, match="init_factor"):
        CertificateConfig(levels="init", init_factor=1.0)


def test_square_phi_is_smooth_at_equilibrium():
    torch.manual_seed(3)
    x_star = [20.0, 15.0]
    Va = LyapunovNet(x_star, [20.0, 6.0], eps=1e-4, quad="square", phi="abs").double()
    Vs = LyapunovNet(x_star, [20.0, 6.0], eps=1e-4, quad="square", phi="square").double()
    Vs.load_state_dict(Va.state_dict())
    with torch.no_grad():
        for V in (Va, Vs):
            assert float(V(torch.tensor([x_star], dtype=torch.float64))) == 0.0
        d = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
        ra = [float(Va(torch.tensor([x_star], dtype=torch.float64) + t * d)) / t for t in (1e-2, 1e-3)]
        rs = [float(Vs(torch.tensor([x_star], dtype=torch.float64) + t * d)) / t for t in (1e-2, 1e-3)]
    # abs: V/t tends to a positive slope; square: V/t -> eps |d/scale|_1 only
    assert ra[1] > 10 * rs[1]
    assert rs[1] < 1e-4 * 0.05 + 1e-6
    with pytest.raises(ValueError, match="phi"):
        LyapunovNet(x_star, [1.0, 1.0], phi="cube")


def test_nets_config_passes_phi_form():
    sys = make("platoon")
    nets = build_platoon_nets(sys, NetsConfig(V_phi="square"))
    assert all(V.phi_form == "square" for V in nets.V)


def test_goal_factor_scales_goal_level_frozen_and_live():
    sys = make("platoon")
    torch.manual_seed(1)
    nets = build_platoon_nets(sys)
    base = build_conditions(sys, nets, CertificateConfig())[0].module.coeffs.get()
    cfg = CertificateConfig(goal_factor=2.5)
    fr = build_conditions(sys, nets, cfg)[0].module.coeffs.get()
    assert np.allclose(fr["c"], 2.5 * base["c"]) and np.allclose(fr["b"], base["b"])
    lv = build_conditions(sys, nets, cfg, live=True)[0].module.coeffs.get()
    assert np.allclose(lv["c"].detach().numpy(), fr["c"], rtol=1e-5)
    assert check_levels(fr["Lambda"], fr["delta"], fr["b"], c_hat=fr["c"])["ok"]
    with pytest.raises(ValueError, match="goal_factor"):
        CertificateConfig(goal_factor=0.5)


def test_per_agent_goal_factor_scales_each_level_and_checks_length():
    sys = make("platoon")
    torch.manual_seed(2)
    nets = build_platoon_nets(sys)
    base = build_conditions(sys, nets, CertificateConfig())[0].module.coeffs.get()
    gf = [3.0, 1.7, 1.0]
    fr = build_conditions(sys, nets, CertificateConfig(goal_factor=gf))[0].module.coeffs.get()
    assert np.allclose(fr["c"], np.array(gf) * base["c"])
    lv = build_conditions(sys, nets, CertificateConfig(goal_factor=gf), live=True)[0].module.coeffs.get()
    assert np.allclose(lv["c"].detach().numpy(), fr["c"], rtol=1e-5)
    assert check_levels(fr["Lambda"], fr["delta"], fr["b"], c_hat=fr["c"])["ok"]
    with pytest.raises(ValueError, match="2 entries, the system has 3"):
        build_conditions(sys, nets, CertificateConfig(goal_factor=[2.0, 1.0]))
    with pytest.raises(ValueError, match="goal_factor"):
        CertificateConfig(goal_factor=[2.0, 0.9, 1.0])


def test_yaml_goal_factor_accepts_number_or_list(tmp_path):
    from corwa_crown.systems.configio import ConfigError, from_mapping
    assert from_mapping(CertificateConfig, {"goal_factor": [2, 1.5, 1]}).goal_factor == [2.0, 1.5, 1.0]
    assert from_mapping(CertificateConfig, {"goal_factor": 2}).goal_factor == 2.0
    with pytest.raises(ConfigError, match="goal_factor"):
        from_mapping(CertificateConfig, {"goal_factor": "big"})
