"""corwa demo: the quick CI run end to end; the full run (slow) must certify everything."""
from __future__ import annotations

import json
import os

import pytest
import torch

from corwa_crown.scenarios.platoon.demo import run_demo


def test_demo_cli_options():
    import argparse

    from corwa_crown.commands import demo_cmd  # noqa: F401  (registers the command)
    p = argparse.ArgumentParser()
    demo_cmd._add(p)
    a = p.parse_args(["--out", "x", "--quick", "--config", "c.yaml", "--no-sim"])
    assert a.out == "x" and a.quick and a.config == "c.yaml" and a.no_sim


def test_missing_config_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        run_demo(tmp_path / "o", config_path=tmp_path / "nope.yaml")


@pytest.mark.slow
def test_quick_demo_writes_everything(tmp_path):
    torch.set_num_threads(1)
    res = run_demo(tmp_path / "demo", quick=True)
    assert res["ok"], res
    out = tmp_path / "demo"
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["queries"]) == 21 and len(list((out / "onnx").glob("*.onnx"))) == 21
    assert "simulation" in rep


@pytest.mark.slow
def test_full_demo_certifies_every_condition(tmp_path):
    """The acceptance run (configs/train_platoon_learned.yaml): every query unsat, side
    conditions pass, the learned parts moved (nonzero last layers), 1000 simulated runs
    of 2000 steps stay safe and reach the goal, and dense sampling (100k points per
    box, float32 and float64) finds no violation."""
    res = run_demo(tmp_path / "demo")
    assert res["all_unsat"], res["verdicts"]
    assert res["side_conditions_ok"] and res["ok"] and res["simulation_ok"]
    for leader in ("configured", "random"):
        mc = res["simulation"]["monte_carlo"][f"cooperative (certified) / {leader} leader"]
        assert (mc["runs"], mc["steps"]) == (1000, 2000)
        assert mc["unsafe_runs"] == 0 and mc["goal_reached_runs"] == 1000
    assert res["rounds"] >= 1   # round 0 (the prior) does not prove it: training ran
    from corwa_crown.certify import load_certificate
    cert = load_certificate(tmp_path / "demo")
    g = torch.Generator().manual_seed(12345)
    for c in cert.conditions(live=False):
        for lo, hi in c.boxes:
            lo_t, hi_t = torch.as_tensor(lo), torch.as_tensor(hi)
            z = lo_t + torch.rand((100_000, lo_t.numel()), generator=g, dtype=torch.float64) * (hi_t - lo_t)
            with torch.no_grad():
                y32 = c.module(z.float())
                y64 = c.module.double()(z)
                c.module.float()
            assert torch.all(y32 > 0), c.name
            assert torch.all(y64 > 0), c.name


def test_demo_robots_refuses_platoon_only_flags():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "demo", "robots", "--noncoop", "--out", "unused"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--noncoop" in r.stderr


def test_demo_platoon_refuses_the_robots_only_margins_flag():
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "demo", "--margins", "euler", "--out", "unused"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--margins" in r.stderr and "robots" in r.stderr
