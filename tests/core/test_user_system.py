"""A system the package does not ship (the double-integrator chain of
tools/examples) goes through the generic pipeline as a first-class citizen: config
load with its own fields, certify, a directory that records its parameters and
factory, load_certificate / simulate / export / reuse from that directory, and clear
errors at config load."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

import corwa_crown as cc
from corwa_crown.systems.configio import ConfigError

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "tools" / "examples" / "double_integrator_chain"
sys.path.insert(0, str(EXAMPLE))
from chain import ChainConfig, ChainSystem, chain_factory  # noqa: E402

KINDS = ["barrier_init", "init_level", "goal"]


def _config(tmp_path: Path, **system) -> Path:
    data = yaml.safe_load((EXAMPLE / "config.yaml").read_text())
    data["system"].update(system)
    data["certificate"]["kinds"] = KINDS
    data["train"].update(max_rounds=1, verify_timeout=20.0, final_timeout=20.0, final_budget=120.0,
                         time_budget=60.0, n_samples=200, epochs=1)
    p = tmp_path / "chain.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="module")
def chain_dir(tmp_path_factory):
    torch.set_num_threads(1)
    cc.register("chain", chain_factory, overwrite=True)
    tmp = tmp_path_factory.mktemp("chain")
    cfg = cc.load_certify_config(_config(tmp))
    system = cfg.build_system()
    cert = cc.certify(system, cfg, out=tmp / "cert")
    return tmp / "cert", cert


def test_config_maps_onto_the_systems_own_dataclass(tmp_path):
    cc.register("chain", chain_factory, overwrite=True)
    cfg = cc.load_certify_config(_config(tmp_path, k_c=0.3))
    assert isinstance(cfg.system, ChainConfig) and cfg.system.k_c == 0.3
    assert type(cfg.nets).__name__ == "NetsConfig"          # no platoon fields forced on a user system
    assert not hasattr(cfg.nets, "headway_tau")
    with pytest.raises(ConfigError, match="chain.yaml: system: unknown field.*'gain'"):
        cc.load_certify_config(_config(tmp_path, gain=1.0))


def test_modal_prior_on_a_repeated_mode_fails_at_config_load(tmp_path):
    """k_p = 1, k_d = 2, k_c = 0, T = 0.1: the closed loop has the double eigenvalue 0.9."""
    cc.register("chain", chain_factory, overwrite=True)
    with pytest.raises(ConfigError, match="prior.kind: modal cannot apply.*repeated closed-loop mode"):
        cc.load_certify_config(_config(tmp_path, k_p=1.0, k_d=2.0, k_c=0.0))


def test_factory_given_by_entry_point_without_registering(tmp_path):
    data = yaml.safe_load(_config(tmp_path).read_text())
    data["system"].pop("name")
    data["system"]["factory"] = "chain:chain_factory"
    p = tmp_path / "ep.yaml"
    p.write_text(yaml.safe_dump(data))
    cfg = cc.load_certify_config(p)
    assert isinstance(cfg.build_system(), ChainSystem) and cfg.system_factory == "chain:chain_factory"
    with pytest.raises(ConfigError, match="cannot import module 'nosuchmodule'"):
        cc.load_certify_config(p, system_factory="nosuchmodule:make")


def test_directory_records_the_systems_parameters_and_factory(chain_dir):
    d, cert = chain_dir
    sysd = yaml.safe_load((d / "config.yaml").read_text())["system"]
    assert sysd["name"] == "chain" and sysd["factory"] == "chain:chain_factory"
    assert sysd["k_c"] == 0.2 and sysd["p_unsafe"] == 1.8 and "n_followers" not in sysd
    again = cc.load_certificate(d)
    assert isinstance(again.system, ChainSystem) and again.system.cfg == cert.system.cfg
    assert {q["name"] for q in again.report["queries"]} == {f"{k}_{i}" for k in KINDS for i in (1, 2, 3)}
    for q in cert.report["queries"]:
        assert q["verdict"] != "error", q


def _corwa(*args, cwd=REPO):
    env = {"PYTHONPATH": str(EXAMPLE), "PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    import os
    env = {**os.environ, **env}
    return subprocess.run([sys.executable, "-m", "corwa_crown.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=600, env=env)


def test_cli_simulate_and_export_work_on_the_directory(chain_dir, tmp_path):
    d, _ = chain_dir
    r = _corwa("simulate", "--cert-dir", str(d), "--runs", "5", "--steps", "50", "--out", str(tmp_path / "sim"))
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "sim" / "table.json").read_text())["rows"]
    assert rows["0"]["runs"] == 5 and rows["0"]["unsafe_runs"] == 0
    assert (tmp_path / "sim" / "states.png").stat().st_size > 1000
    r = _corwa("simulate", "--cert-dir", str(d), "--profiles", "random", "--out", str(tmp_path / "bad"))
    assert r.returncode == 2 and "only apply to scenario comparisons" in r.stderr
    r = _corwa("export", str(d), "--out", str(tmp_path / "bench"), "--kinds", "init_level", "--no-verify")
    assert r.returncode == 0, r.stderr
    assert len((tmp_path / "bench" / "instances.csv").read_text().splitlines()) >= 3


def test_cli_reuse_and_certify_on_a_user_system(chain_dir, tmp_path):
    d, _ = chain_dir
    r = _corwa("reuse", str(d), "--agents", "3", "--out", str(tmp_path / "r"))
    # a vector (modal) certificate is refused with the reason, as for the platoon's
    assert r.returncode == 2 and "Lyapunov components per agent" in r.stderr
    r = _corwa("certify", "--config", str(_config(tmp_path)), "--system", "nosuch:factory", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "cannot import module 'nosuch'" in r.stderr and "Traceback" not in r.stderr
