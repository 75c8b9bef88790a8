"""Training pieces: hinge losses, counterexample buffer, CEGIS round + resume, freezing."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from corwa_crown.certificate import CertificateConfig, build_conditions
from corwa_crown.scenarios.platoon.nets import build_platoon_nets
from corwa_crown.systems import make
from corwa_crown.train import (AgentFreezer, Cegis, ConditionData, CounterexampleBuffer, LossConfig, TrainConfig,
                               condition_fingerprint, gaussian_variants, hinge, total_loss)
from corwa_crown.train.losses import condition_loss


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def small_system(q: int = 1):
    return make("platoon", n_followers=q)


class Const(torch.nn.Module):
    """Stands in for a condition module: fixed outputs y (N, k) = values."""

    def __init__(self, values):
        super().__init__()
        self.values = torch.as_tensor(values, dtype=torch.float32)

    def forward(self, z):
        return self.values.expand(z.shape[0], -1)


def test_hinge_zero_with_margin_positive_otherwise():
    y_ok = torch.tensor([[0.3, 0.2], [0.5, 0.11]])
    assert float(hinge(y_ok, 0.1)) == 0.0
    y_bad = torch.tensor([[0.3, -0.2], [0.05, 0.5]])
    # (0.1 + 0.2) + (0.1 - 0.05) over 2 samples, scaled by 1 / 0.5
    assert float(hinge(y_bad, 0.1, 0.5)) == pytest.approx((0.3 + 0.05) / 2 / 0.5, rel=1e-6)
    # inside (0, margin): holds for the verifier but is still penalised
    assert float(hinge(torch.tensor([[0.05]]), 0.1)) > 0


def test_condition_losses_zero_iff_conditions_hold_with_margin():
    system = small_system(1)
    nets = build_platoon_nets(system)
    conds = build_conditions(system, nets, CertificateConfig(), live=True)
    cfg = LossConfig()
    g = torch.Generator().manual_seed(0)
    for c in conds:
        z = c.sample(256, g)
        with torch.no_grad():
            y = c(z)
        loss = float(condition_loss(c, z, cfg).detach())
        holds_with_margin = bool(torch.all(y >= cfg.margin(c.kind)))
        assert (loss == 0.0) == holds_with_margin, c.name
    # replace one module by constants: zero above the margin, positive below
    c = conds[0]
    m = cfg.margin(c.kind)
    z = c.sample(8, g)
    c.module = Const([[m + 0.1]])
    assert float(condition_loss(c, z, cfg)) == 0.0
    c.module = Const([[m - 0.1]])
    assert float(condition_loss(c, z, cfg)) > 0.0


def test_total_loss_families_and_gradients_reach_couplings():
    system = small_system(2)
    nets = build_platoon_nets(system)
    conds = build_conditions(system, nets, CertificateConfig(), live=True)
    g = torch.Generator().manual_seed(1)
    batches = {c.name: c.sample(512, g) for c in conds}
    ctrl = {i: torch.rand(64, 3, generator=g) * 10 + 10 for i in range(system.q)}
    loss, parts = total_loss(conds, batches, LossConfig(), None, system, nets, ctrl)
    assert parts["clf"] > 0  # the untrained V violates its conditions somewhere
    loss.backward()
    assert nets.Lambda.diag_param.grad is not None and torch.any(nets.Lambda.diag_param.grad != 0)
    assert nets.delta.param.grad is not None and torch.any(nets.delta.param.grad != 0)
    # pi starts as the clipped nominal law: L_ctrl is zero there
    assert parts["ctrl"] == pytest.approx(0.0, abs=1e-10)


def test_buffer_adds_20_gaussian_variants_clipped_to_the_box():
    system = small_system(1)
    nets = build_platoon_nets(system)
    cond = [c for c in build_conditions(system, nets) if c.kind == "goal"][0]   # 4 boxes
    assert len(cond.boxes) > 1
    buf = CounterexampleBuffer(n_variants=20, sigma=0.5, cap=10000, seed=0)
    g = torch.Generator().manual_seed(0)
    x = cond.sample(5, g)
    n = buf.add(cond, x)
    assert n == 5 * 21 and buf.get(cond.name).shape == (105, cond.n_in)
    pts = buf.get(cond.name).double().numpy()
    assert np.allclose(pts[:5], x.double().numpy(), atol=1e-6)   # originals first
    # every variant lies in the box of its original (sigma 0.5 of the width: many are clipped)
    from corwa_crown.train.data import home_box
    k = home_box(x, cond.boxes).numpy()
    var = pts[5:].reshape(5, 20, -1)
    clipped = 0
    for j in range(5):
        lo, hi = cond.boxes[k[j]]
        assert np.all(var[j] >= lo - 1e-6) and np.all(var[j] <= hi + 1e-6)
        clipped += int(np.sum(np.isclose(var[j], lo) | np.isclose(var[j], hi)))
        assert not np.allclose(var[j], pts[j])   # variants differ from the original
    assert clipped > 0
    # the cap drops the oldest points
    small = CounterexampleBuffer(n_variants=20, sigma=0.1, cap=50)
    small.add(cond, x)
    assert small.get(cond.name).shape[0] == 50


def test_gaussian_variants_of_outside_points_are_clipped_into_nearest_box():
    boxes = [(np.array([0.0, 0.0]), np.array([1.0, 1.0])), (np.array([5.0, 0.0]), np.array([6.0, 1.0]))]
    x = torch.tensor([[7.0, 0.5], [-1.0, 2.0]])
    v = gaussian_variants(x, boxes, 3, 0.1, torch.Generator().manual_seed(0)).numpy()
    assert v.shape == (8, 2)
    assert np.allclose(v[0], [6.0, 0.5]) and np.allclose(v[1], [0.0, 1.0])
    assert np.all((v[2:5, 0] >= 5) & (v[2:5, 0] <= 6)) and np.all((v[5:, 0] >= 0) & (v[5:, 0] <= 1))


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(n_samples=200, batch_size=100, epochs=1, max_rounds=1, verify_timeout=2.0, final_timeout=2.0,
                attack_samples=256, attack_restarts=2, attack_steps=3, progress=False, time_budget=60.0)
    base.update(kw)
    return TrainConfig(**base)


def test_cegis_round_checkpoints_and_resumes(tmp_path):
    system = small_system(1)
    cert = CertificateConfig(kinds=["barrier_init", "init_level"])
    nets = build_platoon_nets(system)
    cg = Cegis(system, nets, cert, tiny_cfg(max_rounds=1), out=tmp_path)
    r1 = cg.run()
    assert r1.rounds == 1 and len(r1.history) == 1
    ck = tmp_path / "checkpoints" / "last.pt"
    assert ck.is_file() and (tmp_path / "checkpoints" / "round_001.pt").is_file()
    state = torch.load(ck, weights_only=False)
    assert state["round"] == 1 and set(state) >= {"nets", "optimizer", "buffer", "records"}
    assert set(r1.records) == {"barrier_init_1", "init_level_1"}
    # a second run with a larger round budget continues from round 1
    nets2 = build_platoon_nets(system)
    cg2 = Cegis(system, nets2, cert, tiny_cfg(max_rounds=2), out=tmp_path)
    r2 = cg2.run()
    assert r2.resumed_from == 1
    if r1.all_unsat:   # nothing left to do: the loop stops at once, weights as saved
        assert r2.rounds == 1
    else:
        assert r2.rounds == 2 and [h["round"] for h in r2.history] == [1, 2]
    for k, v in nets.state_dict().items():   # resumed weights are the checkpoint's (round 1)
        if r2.rounds == 1:
            assert torch.equal(v, nets2.state_dict()[k])


def test_cegis_resume_round_counter_continues(tmp_path):
    """Force a failing query so that the loop cannot finish early."""
    system = small_system(1)
    cert = CertificateConfig(kinds=["lyapunov", "barrier_init"])
    cfg = tiny_cfg(max_rounds=1, epochs=1, lr=1e-6)
    Cegis(system, build_platoon_nets(system), cert, cfg, out=tmp_path).run()
    r = Cegis(system, build_platoon_nets(system), cert, dataclasses.replace(cfg, max_rounds=2), out=tmp_path).run()
    assert r.resumed_from == 1
    assert r.rounds == 2 or r.all_unsat
    assert torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)["round"] == r.rounds


def test_freezer_keeps_frozen_agent_fixed_and_fingerprints_track_changes():
    system = small_system(2)
    nets = build_platoon_nets(system)
    conds = build_conditions(system, nets, CertificateConfig(kinds=["lyapunov", "init_level"]), live=False)
    fp0 = {c.name: condition_fingerprint(c, system) for c in conds}
    fr = AgentFreezer(nets)
    fr.freeze(0)
    before0 = {k: v.clone() for k, v in nets.V[0].state_dict().items()}
    d0 = nets.delta().detach().clone()
    with torch.no_grad():
        for p in nets.parameters():
            if p.requires_grad:
                p.add_(0.1)
    fr.restore()
    for k, v in nets.V[0].state_dict().items():
        assert torch.equal(v, before0[k])
    assert torch.isclose(nets.delta()[0], d0[0]) and not torch.isclose(nets.delta()[1], d0[1])
    conds2 = build_conditions(system, nets, CertificateConfig(kinds=["lyapunov", "init_level"]), live=False)
    fp1 = {c.name: condition_fingerprint(c, system) for c in conds2}
    # agent 1's queries read only agent 1 (frozen): unchanged; agent 2's changed
    assert fp1["lyapunov_1"] == fp0["lyapunov_1"] and fp1["init_level_1"] == fp0["init_level_1"]
    assert fp1["lyapunov_2"] != fp0["lyapunov_2"] and fp1["init_level_2"] != fp0["init_level_2"]


def test_condition_data_split():
    system = small_system(1)
    conds = build_conditions(system, build_platoon_nets(system))
    d = ConditionData(conds, 1000, 0.2, seed=0)
    for c in conds:
        assert d.train[c.name].shape == (800, c.n_in) and d.val[c.name].shape == (200, c.n_in)
    d2 = ConditionData(conds, 1000, 0.2, seed=0)
    assert all(torch.equal(d.train[k], d2.train[k]) for k in d.train)


def test_train_config_validation():
    with pytest.raises(ValueError):
        TrainConfig(val_fraction=1.0)
    with pytest.raises(ValueError):
        LossConfig(margins={"nope": 0.1})
    # defaults sized for a small system (the paper used 30000 samples); 20 Gaussian variants per counterexample
    assert TrainConfig().n_samples == 4000 and TrainConfig().cex_variants == 20 and TrainConfig().time_budget <= 600


def test_square_lyapunov_option_and_eigen_prior():
    """V_quad = square: V(x*) = 0, V > 0 elsewhere, second order at x* once phi = 0;
    the eigen prior's directions contract under the linearised nominal loop."""
    from corwa_crown.nets import LyapunovNet, NetsConfig
    from corwa_crown.train import apply_lyapunov_prior, closed_loop_jacobian, eigen_lyapunov_directions
    with pytest.raises(ValueError):
        LyapunovNet([20.0, 15.0], [20.0, 6.0], quad="cube")
    system = small_system(1)
    nets = build_platoon_nets(system, NetsConfig(V_quad="square", V_eps=0.005))
    apply_lyapunov_prior(system, nets, 1.0, 0.0)
    V = nets.V[0]
    xs = torch.tensor([[20.0, 15.0]])
    assert float(V(xs)) == 0.0
    g = torch.Generator().manual_seed(0)
    x = system.operating_box(0).sample(2000, g)
    assert torch.all(V(x) > 0)
    # quadratic part dominates away from the eps term: V(x* + t h) - eps|.|  scales like t^2
    h = torch.tensor([[1.0, 0.5]])
    eps_part = lambda t: 0.005 * float((t * h / torch.tensor([20.0, 6.0])).abs().sum())
    r = (float(V(xs + 0.2 * h)) - eps_part(0.2)) / (float(V(xs + 0.1 * h)) - eps_part(0.1))
    assert r == pytest.approx(4.0, rel=1e-3)
    A = closed_loop_jacobian(system, 0)
    inv = V.norm.inv_scale.detach().double().numpy()
    R = eigen_lyapunov_directions(A, inv)
    Az = np.diag(inv) @ A @ np.diag(1 / inv)
    assert np.all(np.abs(np.linalg.eigvals(A)) < 1)
    for row in R:   # each direction is a left eigenvector: row A_z = mu row
        y = row @ Az
        mu = float(y @ row / (row @ row))
        assert np.allclose(y, mu * row, atol=1e-9) and abs(mu) < 1


def test_cegis_refuses_checkpoint_of_another_run(tmp_path):
    system = small_system(1)
    cert = CertificateConfig(kinds=["barrier_init"])
    cg = Cegis(system, build_platoon_nets(system), cert, tiny_cfg(max_rounds=1), out=tmp_path)
    cg.fingerprint = "aaaa"
    cg.run()
    other = Cegis(system, build_platoon_nets(system), cert, tiny_cfg(max_rounds=2), out=tmp_path)
    other.fingerprint = "bbbb"
    with pytest.raises(ValueError, match="different configuration"):
        other.run()
    # networks of another shape (here: anchored policies add buffers) -> clear error, not a torch traceback
    from corwa_crown.nets.factory import NetsConfig
    third = Cegis(system, build_platoon_nets(system, NetsConfig(pi_anchor=True)), cert, tiny_cfg(max_rounds=2),
                  out=tmp_path)
    with pytest.raises(ValueError, match="does not match the current networks"):
        third.run()


def test_config_fingerprint_ignores_budgets_only():
    import dataclasses as dc
    from corwa_crown.certify import CertifyConfig, config_fingerprint
    a = CertifyConfig(system_name="platoon")
    assert config_fingerprint(a) == config_fingerprint(dc.replace(a, train=dc.replace(a.train, time_budget=999.0)))
    b = dc.replace(a, nets=dc.replace(a.nets, V_phi="square"))
    assert config_fingerprint(a) != config_fingerprint(b)


def test_train_policy_false_keeps_the_policy_and_trains_the_rest():
    system = small_system(1)
    cert = CertificateConfig(kinds=["lyapunov", "barrier"])
    nets = build_platoon_nets(system)
    pi0 = {k: v.clone() for k, v in nets.pi.state_dict().items()}
    V0 = {k: v.clone() for k, v in nets.V.state_dict().items()}
    Cegis(system, nets, cert, tiny_cfg(train_policy=False, epochs=2, lr=1e-2)).run()
    assert all(torch.equal(v, pi0[k]) for k, v in nets.pi.state_dict().items())
    assert any(not torch.equal(v, V0[k]) for k, v in nets.V.state_dict().items())
