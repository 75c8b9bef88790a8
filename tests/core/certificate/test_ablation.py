"""certificate/ablation.py on a system the package does not ship (the double-integrator
chain of tools/examples): the zeroed copy is the prior, one part at a time, sampled
magnitudes, and the example's claim that the prior alone (round 0 of its certified
learning) refutes goal_1 with a counterexample onnxruntime reproduces, without training."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import corwa_crown as cc
from corwa_crown.certificate.ablation import (confirmed_refutations, learned_magnitudes, verify_from_onnx,
                                              zero_learned_parts)
from corwa_crown.certify import initial_nets, with_fixed_levels
from corwa_crown.nets.factory import local_box

EXAMPLE = Path(__file__).resolve().parents[3] / "tools" / "examples" / "double_integrator_chain"
sys.path.insert(0, str(EXAMPLE))
from chain import chain_factory  # noqa: E402


def _prior(noise: float = 0.0):
    """(cfg with the fixed levels filled in, system, initial nets); noise > 0 puts random
    weights of that size into every learned last layer (a stand-in for training)."""
    torch.set_num_threads(1)
    cc.register("chain", chain_factory, overwrite=True)
    cfg = cc.load_certify_config(EXAMPLE / "config.yaml")
    system = cfg.build_system()
    nets = initial_nets(system, cfg)
    if noise > 0:
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for i in range(system.q):
                for lin in (nets.pi[i].net.body[-1], nets.h[i].net.body[-1], nets.V[i].phi.body[-1]):
                    lin.weight.copy_(noise * torch.randn(lin.weight.shape, generator=g))
    return with_fixed_levels(system, nets, cfg), system, nets


def test_zeroed_copy_is_the_prior_and_parts_zero_alone():
    cfg, system, nets = _prior(noise=0.5)
    z, z_pi = zero_learned_parts(nets), zero_learned_parts(nets, ["pi"])
    g = torch.Generator().manual_seed(0)
    for i in range(system.q):
        y = local_box(system, i).sample(2000, g)
        with torch.no_grad():
            u_nom = system.nominal_local(i, y)
            assert torch.allclose(z.pi[i](y), u_nom, atol=1e-5)
            assert torch.allclose(z_pi.pi[i](y), u_nom, atol=1e-5)
            assert not torch.allclose(nets.pi[i](y), u_nom, atol=1e-3)     # the noise mattered
            assert torch.equal(z.h[i](y), z.h[i].prior(y))
            assert torch.equal(z_pi.h[i](y), nets.h[i](y))                  # only pi was zeroed
            x = y[:, :2]
            r, rest = z.V[i].split(x)
            eps = z.V[i].eps * z.V[i].norm(x).abs().sum(dim=1, keepdim=True)
            assert torch.allclose(rest, eps.expand_as(rest), atol=1e-7)
            assert torch.equal(z_pi.V[i](x), nets.V[i](x))
    assert float(nets.pi[0].net.body[-1].weight.detach().abs().max()) > 0  # the original is untouched
    with pytest.raises(ValueError, match="unknown parts"):
        zero_learned_parts(nets, ["Lambda"])


def test_learned_magnitudes_are_zero_exactly_for_the_prior():
    _, system, nets = _prior()
    m0 = learned_magnitudes(system, zero_learned_parts(nets), n=2000)
    _, _, noisy = _prior(noise=0.5)
    m1 = learned_magnitudes(system, noisy, n=2000)
    for i in ("1", "2", "3"):
        assert m0[i]["max_abs_pi_minus_nominal_on_initial"] == 0.0 and m0[i]["max_phi_on_operating"] == 0.0
        assert m0[i]["max_abs_h_net_on_operating"] == 0.0
        assert m1[i]["max_abs_pi_minus_nominal_on_operating"] > 0.0 and m1[i]["max_phi_on_operating"] > 0.0


def test_with_fixed_levels_fills_invariant_levels_once():
    cfg, system, nets = _prior()
    b = np.asarray(cfg.certificate.level_values)
    assert b.shape == (2 * system.q,) and np.all(b > 0)
    L, d = nets.Lambda.numpy(), nets.delta.numpy()
    assert np.all(L @ b + d <= 0)                                           # (S3): {V <= b} is invariant
    assert with_fixed_levels(system, nets, cfg) is cfg                      # already filled: unchanged


def test_example_prior_refutes_goal_1_confirmed_by_onnxruntime(tmp_path):
    """Round 0 of the example (config.yaml's claim): the prior does not prove goal_1 of the
    +-0.8 m anchor band, and the counterexample is a violation when the exported ONNX file
    is evaluated with onnxruntime; init_level_1 (same V, same files) is proven."""
    cfg, system, nets = _prior()
    res = verify_from_onnx(system, zero_learned_parts(nets), cfg.certificate, tmp_path, timeout=120.0,
                           names=["goal_1", "init_level_1"], max_boxes=cfg.train.final_max_boxes, bab=cfg.train.bab)
    assert res["goal_1"]["verdict"] == "sat", res["goal_1"]
    cex = res["goal_1"]["counterexample"]
    assert cex["checked_by"] == "onnxruntime" and cex["confirmed"] and min(cex["y_onnxruntime"]) <= 0.0
    assert res["init_level_1"]["verdict"] == "unsat" and res["init_level_1"]["stopped_by"] is None
    assert confirmed_refutations(res) == ["goal_1"]
    assert (tmp_path / "onnx" / "goal_1.onnx").is_file() and (tmp_path / "vnnlib" / "goal_1.vnnlib").is_file()
