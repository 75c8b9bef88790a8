"""The speed-band chain certificate (certificate/band.py) and its reuse (reuse/band.py)."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from corwa_crown.scenarios.band.queries import (BandConstants, BandLyapunov, agent_queries, band_controller,
                                                band_values, build_band_queries)
from corwa_crown.scenarios.band.certify import band_verify_config, certify_band, load_band_config, load_band_source
from corwa_crown.scenarios.band.reuse import assemble_band, band_chain_target, reuse_band, trajectory_bound
from corwa_crown.reuse.checks import check_levels
from corwa_crown.scenarios.platoon.targets import PlatoonTarget
from corwa_crown.spec.spec import Spec
from corwa_crown.verify.api import VerifyConfig, verify
from corwa_crown.verify.bab import BabConfig

ROOT = Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "platoon_band.yaml"


@pytest.fixture(scope="module")
def consts():
    p, b, _ = load_band_config(CONFIG)
    return BandConstants.make(p, b)


@pytest.fixture(scope="module")
def source_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("band_source")
    torch.set_num_threads(1)
    certify_band(CONFIG, out=d, timeout=120.0, export=True, progress=False)
    return d


def _numpy_rows(k: BandConstants, z: np.ndarray, role: str) -> np.ndarray:
    e, v, vp = z[:, 0], z[:, 1], z[:, 2]
    s = e + k.s_star + k.headway * (v - k.v_star)
    u = np.clip(k.k_s * e + k.k_v * (vp - v), -k.u_max, k.u_max)
    s1, v1 = s + k.dt * (vp - v), v + k.dt * u
    e1 = s1 - k.s_star - k.headway * (v1 - k.v_star)
    g = lambda x: np.maximum(x - k.band_hi, 0) + np.maximum(k.band_lo - x, 0)
    ya = (1 - k.dt * k.lam_a) * np.abs(e) + k.dt * k.delta_a - np.abs(e1)
    yg = (1 - k.dt * k.alpha) * g(v) + k.dt * k.kappa * np.abs(e) + k.dt * k.delta_g - g(v1)
    if role == "follow":
        yg += k.dt * k.gamma * g(vp)
    return np.stack([ya, yg], 1)


@pytest.mark.parametrize("role", ["lead", "follow"])
def test_lyapunov_module_is_the_stated_formula_and_holds_densely(consts, role):
    q = agent_queries(consts, 2, role)[0]
    rng = np.random.default_rng(0)
    z = np.concatenate([lo + (hi - lo) * rng.random((4000, 3)) for lo, hi in q.boxes])
    with torch.no_grad():
        y = q.module(torch.as_tensor(z)).numpy()
    np.testing.assert_allclose(y, _numpy_rows(consts, z, role), rtol=0, atol=1e-12)
    assert y.min() > 0
    # the slack is tight: at e = 0 inside the band both rows equal their floor T delta
    with torch.no_grad():
        y0 = q.module(torch.tensor([[0.0, 15.0, 15.0]], dtype=torch.float64)).numpy()[0]
    np.testing.assert_allclose(y0, [consts.dt * consts.delta_a, consts.dt * consts.delta_g], rtol=1e-6)


def test_float64_search_proves_a_margin_below_float32_resolution():
    class Tiny(torch.nn.Module):
        def forward(self, x):  # exactly 1e-7 in the reals; float32 loses it next to 20
            return torch.relu(x[:, 0:1] + 20.0) - 20.0 - x[:, 0:1] + 1e-7

    spec = Spec.all_nonnegative([0.0], [1.0])
    r64 = verify(Tiny().double(), spec, timeout=20, config=VerifyConfig(threads=1, bab=BabConfig(search_float64=True)))
    assert r64.verdict == "unsat"
    r32 = verify(Tiny().double(), spec, timeout=3, config=VerifyConfig(threads=1))
    assert r32.verdict != "sat"  # never a false counterexample, whatever float32 manages

    class TinyBad(torch.nn.Module):
        def forward(self, x):  # exactly -1e-7 in the reals: violated everywhere, never certified
            return torch.relu(x[:, 0:1] + 20.0) - 20.0 - x[:, 0:1] - 1e-7

    bad = verify(TinyBad().double(), spec, timeout=20,
                 config=VerifyConfig(threads=1, bab=BabConfig(search_float64=True)))
    assert bad.verdict == "sat" and float(np.min(bad.counterexample.y)) <= 0.0


def test_known_violation_is_sat_with_an_onnx_confirmed_counterexample(consts, tmp_path):
    # a decay rate above the exact one (1.05 h k_s) is false: |e+| = 0.9 |e| > (1 - 0.105) |e|
    bad = dataclasses.replace(consts, lam_a=1.05 * consts.headway * consts.k_s)
    q = agent_queries(bad, 1, "lead")[0]
    r = verify(q.module, q.spec(), timeout=60, config=band_verify_config())
    assert r.verdict == "sat"
    x = np.asarray(r.counterexample.x, dtype=np.float64).reshape(1, -1)
    from corwa_crown.benchmark import export_condition
    from corwa_crown.spec.ort import run_onnx
    path = tmp_path / "bad.onnx"
    export_condition(q.module, q.n_in, path, q.boxes)
    assert run_onnx(str(path), x).min() <= 0.0
    assert any(np.all(lo <= x[0]) and np.all(x[0] <= hi) for lo, hi in q.boxes)


def test_source_is_fully_proven_and_exported(source_dir):
    rep = json.loads((source_dir / "report.json").read_text())
    assert rep["kind"] == "band_chain" and rep["all_unsat"] is True
    assert len(rep["queries"]) == 15 and all(r["verdict"] == "unsat" for r in rep["queries"])
    # follower 3's queries are follower 2's modules: verified once
    assert {r["name"]: r.get("reused_from") for r in rep["queries"]}["band_lyapunov_3"] == "band_lyapunov_2"
    files = sorted(p.name for p in (source_dir / "queries").iterdir())
    assert "band_lyapunov_1.onnx" in files and "band_lyapunov_1.vnnlib" in files
    # the exported folder carries our verdicts and an α-β-CROWN config that asks for float64
    from corwa_crown.spec.abcrown_config import unknown_keys
    from corwa_crown.spec.benchmark_folder import read_expected_csv
    from corwa_crown.verify.batch import read_instances

    exp = read_expected_csv(source_dir / "queries" / "expected.csv")
    insts = read_instances(source_dir / "queries" / "instances.csv")
    assert {(i.onnx, i.vnnlib) for i in insts} == set(exp)
    assert {r["result"] for r in exp.values()} == {"unsat"}
    cfg = yaml.safe_load((source_dir / "queries" / "abcrown.yaml").read_text())
    assert unknown_keys(cfg) == [] and cfg["general"]["double_fp"] is True


def test_exported_lyapunov_query_is_float64_and_proven_from_the_files(source_dir):
    import onnx

    from corwa_crown.verify.instance import verify_files
    from corwa_crown.verify.api import Verifier

    onnx_path = source_dir / "queries" / "band_lyapunov_1.onnx"
    assert onnx.load(str(onnx_path)).graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.DOUBLE
    v = Verifier(band_verify_config())
    res = verify_files(str(onnx_path), str(source_dir / "queries" / "band_lyapunov_1.vnnlib"), 120.0, verifier=v)
    assert res.verdict == "unsat"


def test_reuse_certifies_long_chains_within_limits(source_dir):
    src = load_band_source(source_dir)
    for n in (1, 6, 300, 100_000):
        rep = reuse_band(src, band_chain_target(src, n))
        assert rep.certified, (n, rep.reasons)
        assert rep.mapping["counts"] == {"lead": 1, "follow": n - 1}
        assert rep.checks["Lambda"]["acyclic"] and rep.checks["Lambda"]["hurwitz"]
        assert rep.checks["Upsilon"]["order_preserving"]
    lv = rep.checks["levels"]
    assert lv["b_bar_max"]["g"] <= lv["B"]["g"] and lv["c_bar_max"]["g"] <= lv["c_hat"]["g"]


def test_uniform_invariant_levels_do_not_exist_but_the_trajectory_bound_does(consts):
    # theory 6.1: Lambda b + delta <= 0 fails for the uniform verified levels (gain 1 along the chain)
    asm = assemble_band(consts, np.array([0] + [1] * 49, dtype=np.int8), ring=False)
    assert not check_levels(asm["Lambda"], asm["delta"], asm["B"])["ok"]
    tb = trajectory_bound(asm["Lambda"], asm["delta"], asm["z0"])
    assert tb["ok"] and np.all(tb["b_bar"] <= asm["B"])


@pytest.mark.parametrize("leader", ["random", "bang"])
def test_comparison_trajectory_bounds_the_simulated_chain(consts, leader):
    """Theory 6.2 end to end: V(x(k)) <= z(k) <= b_bar along closed-loop runs (any leader in the band)."""
    N, K, B = 60, 1500, 8
    rng = np.random.default_rng(1)
    (slo, shi), (vlo, vhi) = consts.initial
    x = np.stack([rng.uniform(slo, shi, (B, N)), rng.uniform(vlo, vhi, (B, N))], axis=2)
    x[0, :, 0], x[0, :, 1] = slo, vhi  # a corner: every follower too close and fast
    if leader == "random":
        v0 = rng.uniform(consts.band_lo, consts.band_hi, (K, B))
    else:  # jumps between the band edges every 30 steps (no acceleration limit is assumed)
        v0 = np.where((np.arange(K) // 30) % 2 == 0, consts.band_lo, consts.band_hi)[:, None].repeat(B, 1)
    asm = assemble_band(consts, np.array([0] + [1] * (N - 1), dtype=np.int8), ring=False)
    P = (np.eye(2 * N) + consts.dt * asm["Lambda"].toarray())
    z = asm["z0"].copy()
    tb = trajectory_bound(asm["Lambda"], asm["delta"], asm["z0"])
    ctrl = band_controller(consts)
    for k in range(K):
        a, g = band_values(consts, x)
        assert np.all(a <= z[0::2] + 1e-12) and np.all(g <= z[1::2] + 1e-12), k
        assert np.all(z <= tb["b_bar"]) and np.all(x[..., 0] > consts.s_min)
        u = ctrl(torch.as_tensor(x), torch.as_tensor(v0[k])).numpy()
        vp = np.concatenate([v0[k][:, None], x[:, :-1, 1]], axis=1)
        x = np.stack([x[..., 0] + consts.dt * (vp - x[..., 1]), x[..., 1] + consts.dt * u], axis=2)
        z = P @ z + consts.dt * asm["delta"]


def _refused(src, target) -> str:
    rep = reuse_band(src, target)
    assert rep.verdict == "refused"
    return " | ".join(rep.reasons)


def test_reuse_refusals(source_dir):
    src = load_band_source(source_dir)
    cfg = dataclasses.replace(src.platoon, n_followers=30)
    assert "follower 6: u_max" in _refused(src, PlatoonTarget(cfg, overrides={5: {"u_max": 4.0}}))
    assert "follower 3: dt" in _refused(src, PlatoonTarget(cfg, overrides={2: {"dt": 0.05}}))
    assert "extra neighbour" in _refused(src, PlatoonTarget(cfg, extra=[(4, 2)]))
    bigger = {5: {"initial": {"s": [17.0, 22.0], "v": [14.2, 15.8]}}}
    assert "not inside the verified" in _refused(src, PlatoonTarget(cfg, overrides=bigger))
    assert "not certified Hurwitz" in _refused(src, band_chain_target(src, 30, topology="ring"))
    wide = dataclasses.replace(cfg, leader=dataclasses.replace(cfg.leader, speed_range=(13.0, 16.5)))
    assert "certified band" in _refused(src, PlatoonTarget(wide))
    # a source whose follow role is not proven cannot cover followers 2..N
    src2 = dataclasses.replace(src, verdicts={**src.verdicts, "band_lyapunov_2": "unknown",
                                              "band_lyapunov_3": "timeout"})
    assert "role 'follow'" in _refused(src2, band_chain_target(src2, 5))
    assert reuse_band(src2, band_chain_target(src2, 1)).certified  # follower 1 alone is still covered


def test_reuse_refuses_a_chain_beyond_the_slack_limit(source_dir):
    src = load_band_source(source_dir)
    # larger slack (levels only; the verdicts stay those of the source): the goal level grows faster
    k = dataclasses.replace(src.constants, delta_g=1e-3)
    src_big = dataclasses.replace(src, constants=k)
    limit = reuse_band(src_big, band_chain_target(src_big, 10)).checks["levels"]["chain_limit_estimate"]["followers"]
    assert 100 < limit < 10_000
    msg = _refused(src_big, band_chain_target(src_big, 2 * limit))
    assert "exceeds" in msg and "follower" in msg


def test_load_band_source_rejects_a_changed_config(source_dir, tmp_path):
    import shutil
    d = tmp_path / "copy"
    shutil.copytree(source_dir, d)
    text = (d / "config.yaml").read_text().replace("k_s: 0.4", "k_s: 0.41")
    (d / "config.yaml").write_text(text)
    with pytest.raises(ValueError, match="fingerprint"):
        load_band_source(d)


def test_cli_band_certify_and_reuse(source_dir, tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "corwa_crown.cli", *a], capture_output=True, text=True,
                                    cwd=ROOT)
    r = run("reuse", str(source_dir), "--agents", "300", "--out", str(tmp_path / "r"))
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["verdict"] == "certified" and rep["n_agents"] == 300
    r = run("reuse", str(source_dir), "--agents", "30", "--topology", "ring", "--out", str(tmp_path / "ring"))
    assert r.returncode == 1 and "Hurwitz" in r.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text((CONFIG.read_text()).replace("box_a: 3.51", "box_a: -1"))
    r = run("band-certify", "--config", str(bad), "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "band.box_a" in r.stderr and "bad.yaml" in r.stderr


def test_every_source_query_is_named_per_follower(consts):
    names = [q.name for q in build_band_queries(consts, 3)]
    assert len(names) == len(set(names)) == 15


def test_every_query_holds_on_dense_samples(consts):
    rng = np.random.default_rng(3)
    for q in build_band_queries(consts, 2):
        z = np.concatenate([lo + (hi - lo) * rng.random((2000, lo.shape[0])) for lo, hi in q.boxes])
        z = np.concatenate([z] + [np.stack([lo, hi]) for lo, hi in q.boxes])  # and every box's corners lo, hi
        with torch.no_grad():
            y = q.module(torch.as_tensor(z)).numpy()
        assert y.min() > 0, q.name


def test_compatible_targets_are_certified(source_dir):
    src = load_band_source(source_dir)
    cfg = dataclasses.replace(src.platoon, n_followers=40)
    ov = {3: {"initial": {"s": [19.0, 21.0], "v": [14.5, 15.5]}},     # a smaller initial set
          7: {"operating": {"s": [-1.0, 41.0], "v": [8.0, 22.0]}},    # a larger operating box
          9: {"s_min": 4.0}}                                          # a weaker safety requirement
    rep = reuse_band(src, PlatoonTarget(cfg, overrides=ov))
    assert rep.certified, rep.reasons


def test_a_false_config_gives_confirmed_counterexamples_and_no_reuse(tmp_path):
    # goal_g = 1.5 puts speeds 12.0 .. 18.0 in the goal level set: outside the goal box's 12.5 .. 17.5
    bad = tmp_path / "bad.yaml"
    bad.write_text(CONFIG.read_text().replace("goal_g: 0.9", "goal_g: 1.5").replace("n_followers: 3", "n_followers: 1"))
    src = certify_band(bad, out=tmp_path / "src", export=True, progress=False)
    assert not src.all_unsat and src.verdicts["band_goal_1"] == "sat"
    rec = {r["name"]: r for r in json.loads((tmp_path / "src" / "report.json").read_text())["queries"]}
    cex = rec["band_goal_1"]["counterexample"]
    assert cex["confirmed_by_onnxruntime"] and min(cex["onnxruntime_y"]) <= 0
    rep = reuse_band(load_band_source(tmp_path / "src"), band_chain_target(src, 1))
    assert not rep.certified and "band_goal_1: 'sat'" in " ".join(rep.reasons)
    # without --export the counterexample is still re-evaluated by onnxruntime (temporary file)
    mem = certify_band(bad, progress=False)
    r = {x["name"]: x for x in mem.records}["band_goal_1"]
    assert r["verdict"] == "sat" and r["counterexample"]["confirmed_by_onnxruntime"]
