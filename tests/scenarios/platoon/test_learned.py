"""Certified learning for the platoon (configs/train_platoon_learned.yaml, issue 15):
GoalReach against its formula, fixed levels / fixed parameters, the zeroed-weights copy
is the prior, round 0 refutes goal_3 with an onnxruntime-confirmed counterexample, the
pipeline end to end on a reduced budget; slow: the full run proves every query and the
zeroed copy is refuted."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from corwa_crown.certificate.conditions import build_conditions
from corwa_crown.certificate.modal import to_state
from corwa_crown.certify import build_certificate_nets, load_certify_config
from corwa_crown.scenarios.platoon.learned import (default_config_path, learned_magnitudes, run_learned, verify_from_onnx,
                                         zero_learned_parts)
from corwa_crown.systems import make
from corwa_crown.train.cegis import Cegis
from corwa_crown.train.priors import apply_modal_prior
from corwa_crown.certificate.levels import init_rule_levels

VERDICTS = {"unsat", "sat", "unknown", "timeout", "deferred"}


def _setup(trained_noise: float = 0.0, seed: int = 0):
    """(cfg with fixed levels filled in, system, nets after the prior); trained_noise > 0
    puts random weights of that size into every learned last layer (a stand-in for training)."""
    torch.set_num_threads(1)
    cfg = load_certify_config(default_config_path())
    system = make("platoon", config=cfg.system)
    torch.manual_seed(seed)
    nets = build_certificate_nets(system, cfg)
    apply_modal_prior(system, nets, cfg.prior.modal_slack, cfg.prior.modal_delta_floor, cfg.prior.phi_scale)
    b0 = init_rule_levels(system, nets, nets.Lambda.numpy(), nets.delta.numpy(), cfg.certificate.init_factor,
                          cfg.certificate.init_grid)
    cfg = dataclasses.replace(cfg, certificate=dataclasses.replace(cfg.certificate,
                                                                   level_values=[float(v) for v in b0]))
    if trained_noise > 0:
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for i in range(system.q):
                for lin in (nets.pi[i].net.body[-1], nets.h[i].net.body[-1], nets.V[i].phi.body[-1]):
                    lin.weight.copy_(trained_noise * torch.randn(lin.weight.shape, generator=g))
    return cfg, system, nets


def test_goal_reach_matches_formula():
    cfg, system, nets = _setup(trained_noise=0.3)
    conds = {c.name: c for c in build_conditions(system, nets, cfg.certificate, live=False)}
    g = torch.Generator().manual_seed(3)
    C = conds["goal_3"].module.coeffs.get()
    for i in range(system.q):
        c = conds[f"goal_{i + 1}"]
        y = c.sample(5000, g).double()
        mod = c.module.double()
        with torch.no_grad():
            out = mod(y)[:, 0].numpy()
            x = to_state(c, y).numpy()
            V = nets.V[i].double()(torch.as_tensor(x)).numpy()
        gb = system.goal_box(i)
        inside = np.min(np.concatenate([x - gb.lo, gb.hi - x], axis=1), axis=1)
        excess = np.max(V - C["c"][2 * i:2 * i + 2][None, :], axis=1)
        ref = np.maximum(inside, excess) - cfg.certificate.margins.goal
        assert np.allclose(out, ref, atol=1e-9)
        # the modal boxes are the parallelogram {|y| <= c}: every sample has |y_k| <= c_k (1e-6 widening)
        assert np.all(np.abs(y.numpy()) <= C["c"][2 * i:2 * i + 2] * (1 + 1e-6) + 1e-9)
        mod.float()
        nets.V[i].float()


def test_fixed_levels_and_parameters():
    cfg, system, nets = _setup()
    b = np.asarray(cfg.certificate.level_values)
    frozen = build_conditions(system, nets, cfg.certificate, live=False)
    assert np.array_equal(frozen[0].module.coeffs.get()["b"], b)
    live = build_conditions(system, nets, cfg.certificate, live=True)
    assert np.allclose(live[0].module.coeffs.get()["b"].numpy(), b, rtol=1e-6)  # float32 while training
    fixed = {k: v.detach().clone() for k, v in nets.named_parameters()
             if k.endswith("R.weight") or k.startswith(("Lambda.", "delta."))}
    others = {k: v.detach().clone() for k, v in nets.named_parameters() if k.startswith("pi.0.net.body.2")}
    tcfg = dataclasses.replace(cfg.train, n_samples=200, batch_size=100, epochs=2, progress=False,
                               early_stop=False)
    cg = Cegis(system, nets, cfg.certificate, tcfg, None)
    cg.train_round()
    for k, v in nets.named_parameters():
        if k in fixed:
            assert torch.equal(v, fixed[k]), k
    assert any(not torch.equal(dict(nets.named_parameters())[k], v) for k, v in others.items())
    with pytest.raises(ValueError, match="level_values"):
        dataclasses.replace(cfg.certificate, levels="init")  # values only with levels 'fixed'


def test_zeroed_copy_is_the_prior():
    cfg, system, nets = _setup(trained_noise=0.5)
    z = zero_learned_parts(nets)
    g = torch.Generator().manual_seed(0)
    from corwa_crown.nets.factory import local_box
    for i in range(system.q):
        y = local_box(system, i).sample(2000, g)
        with torch.no_grad():
            u_nom = system.nominal_local(i, y).clamp(-system.cfg.u_max, system.cfg.u_max)
            assert torch.allclose(z.pi[i](y), u_nom, atol=1e-5)
            assert not torch.allclose(nets.pi[i](y), u_nom, atol=1e-3)   # the noise mattered
            assert torch.allclose(z.h[i](y), z.h[i].prior(y), atol=0)
            x = y[:, :2]
            r, rest = z.V[i].split(x)
            eps = z.V[i].eps * z.V[i].norm(x).abs().sum(dim=1, keepdim=True)
            assert torch.allclose(rest, eps.expand_as(rest), atol=1e-7)
    # the original is untouched
    assert float(nets.pi[0].net.body[-1].weight.detach().abs().max()) > 0


def test_round_zero_refutes_goal_3_with_onnxruntime(tmp_path):
    """The prior (learned parts zero) does not prove goal_3 of the wider leader band:
    the file-based verifier returns sat and onnxruntime reproduces the violation."""
    cfg, system, nets = _setup()
    res = verify_from_onnx(system, zero_learned_parts(nets), cfg.certificate, tmp_path, timeout=30.0,
                           names=["goal_3", "init_level_3"])
    assert res["goal_3"]["verdict"] == "sat"
    cex = res["goal_3"]["counterexample"]
    assert cex["confirmed"] and cex["checked_by"] == "onnxruntime" and min(cex["y_onnxruntime"]) <= 0.0
    assert res["init_level_3"]["verdict"] == "unsat"


def test_pipeline_end_to_end_reduced(tmp_path):
    """certify + zeroed verification + report on a reduced budget (does not aim at all-unsat)."""
    cfg = load_certify_config(default_config_path())
    tr = dataclasses.replace(cfg.train, n_samples=400, batch_size=200, epochs=2, max_rounds=1,
                             attack_samples=256, attack_restarts=2, attack_steps=5, verify_timeout=2.0,
                             final_timeout=2.0, final_budget=30.0, time_budget=60.0, progress=False)
    kinds = ["lyapunov", "init_level", "goal"]  # fewer queries per agent: the pipeline, not the verdicts
    cfg = dataclasses.replace(cfg, train=tr, export=dataclasses.replace(cfg.export, instance_timeout=5.0),
                              certificate=dataclasses.replace(cfg.certificate, kinds=kinds))
    rep = run_learned(tmp_path, config=cfg, ablation_timeout=20.0, ablation_names=["goal_3"])
    assert (tmp_path / "learned_report.json").is_file()
    assert (tmp_path / "certificate" / "report.json").is_file()
    assert (tmp_path / "zeroed" / "onnx" / "goal_3.onnx").is_file()
    assert len(rep["final"]) == 9 and set(rep["final"].values()) <= VERDICTS
    assert rep["rounds"] == 1
    assert rep["zeroed"]["goal_3"]["verdict"] == "sat"
    assert rep["zeroed_refuted_confirmed_by_onnxruntime"] == ["goal_3"]
    assert set(rep["learned"]) == {"1", "2", "3"}
    # the config's fixed levels were filled in from the prior and written out
    from corwa_crown.certify import load_certificate
    back = load_certificate(tmp_path / "certificate")
    assert back.config.certificate.levels == "fixed" and len(back.config.certificate.level_values) == 6


@pytest.mark.slow
def test_learned_certificate_proves_everything_and_weights_decide(tmp_path):
    """The full learned config: every query unsat, side conditions pass; dense samples of
    every condition hold; zeroing the learned parts gets goal_3 refuted (onnxruntime)."""
    rep = run_learned(tmp_path, ablation_timeout=60.0)
    assert rep["all_unsat"] and rep["checks_ok"] and rep["ok"], rep["final"]
    assert "goal_3" in rep["zeroed_refuted_confirmed_by_onnxruntime"]
    assert rep["learned_weights_decide"]
    for i, m in rep["learned"].items():
        assert m["last_layer_max_abs"]["pi"] > 0 and m["last_layer_max_abs"]["phi"] > 0, i
    from corwa_crown.certify import load_certificate
    cert = load_certificate(tmp_path / "certificate")
    g = torch.Generator().manual_seed(7)
    for c in cert.conditions(live=False):
        z = c.sample(100_000, g)
        with torch.no_grad():
            assert float(c(z).min()) > 0.0, c.name
