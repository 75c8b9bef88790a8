"""certify(): the certificate directory (files, report schema, ONNX / VNN-LIB round trips)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from corwa_crown.certificate import CertificateConfig
from corwa_crown.certify import (CertifyConfig, ExportConfig, build_certificate_nets, certify, load_certificate,
                                 load_certify_config)
from corwa_crown.systems import make
from corwa_crown.scenarios.platoon.system import PlatoonConfig
from corwa_crown.train import TrainConfig

KINDS = ["lyapunov", "barrier_init", "init_level", "goal"]


def tiny_config(cooperative: bool = True, q: int = 1) -> CertifyConfig:
    return CertifyConfig(
        system=PlatoonConfig(n_followers=q),
        certificate=CertificateConfig(kinds=list(KINDS)),
        train=TrainConfig(n_samples=200, batch_size=100, epochs=1, max_rounds=1, verify_timeout=2.0,
                          final_timeout=2.0, attack_samples=256, attack_restarts=2, attack_steps=3,
                          progress=False, time_budget=30.0, cooperative=cooperative),
        export=ExportConfig(onnx=True, instance_timeout=5.0))


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("cert")
    cfg = tiny_config()
    system = make("platoon", config=cfg.system)
    cert = certify(system, cfg, out=out)
    return out, cert


def test_directory_contents(cert_dir):
    out, cert = cert_dir
    for f in ("config.yaml", "train.yaml", "nets.pt", "report.json", "summary.md", "instances.csv",
              "checkpoints/last.pt"):
        assert (out / f).is_file(), f
    names = [f"{k}_1" for k in KINDS]
    for n in names:
        assert (out / "onnx" / f"{n}.onnx").is_file() and (out / "vnnlib" / f"{n}.vnnlib").is_file()
    rows = [r.split(",") for r in (out / "instances.csv").read_text().split("\n") if r]
    assert sorted(r[0] for r in rows) == sorted(f"onnx/{n}.onnx" for n in names)
    assert all(float(r[2]) == 5.0 for r in rows)
    from corwa_crown.verify.batch import read_instances
    assert len(read_instances(out / "instances.csv")) == len(names)
    assert "Certificate summary" in (out / "summary.md").read_text()


def test_report_schema(cert_dir):
    out, cert = cert_dir
    rep = json.loads((out / "report.json").read_text())
    for k in ("ok", "all_unsat", "cooperative", "seed", "rounds", "queries", "checks", "history", "times"):
        assert k in rep, k
    assert rep["rounds"] == 1 and rep["seed"] == 0 and rep["cooperative"] is True
    assert len(rep["queries"]) == len(KINDS)
    for q in rep["queries"]:
        assert set(q) >= {"name", "agent", "condition", "verdict", "seconds", "boxes", "certified_fraction",
                          "onnx", "vnnlib"}
        assert q["agent"] == 1 and q["condition"] in KINDS
        assert q["verdict"] in ("unsat", "sat", "timeout", "unknown")
        assert q["source"] in ("verify", "cached")      # final verdicts never come from our own attack alone
        assert 0.0 <= q["certified_fraction"] <= 1.0
    assert rep["all_unsat"] == all(q["verdict"] == "unsat" for q in rep["queries"])
    ch = rep["checks"]
    assert set(ch) >= {"Lambda", "Upsilon", "levels", "domains", "ok", "coefficients"}
    assert rep["ok"] == (rep["all_unsat"] and ch["ok"])
    assert "total_s" in rep["times"] and rep["times"]["total_s"] > 0


def test_onnx_files_agree_with_torch_modules(cert_dir):
    from corwa_crown.spec.onnx_load import load_onnx
    out, cert = cert_dir
    g = torch.Generator().manual_seed(3)
    for c in cert.conditions(live=False):
        m = load_onnx(str(out / "onnx" / f"{c.name}.onnx"))
        z = c.sample(500, g)
        with torch.no_grad():
            a, b = m(z), c.module(z)
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-5), c.name


def test_vnnlib_files_read_back(cert_dir):
    from corwa_crown.certificate import condition_spec
    from corwa_crown.spec.vnnlib import read_vnnlib
    out, cert = cert_dir
    for c in cert.conditions(live=False):
        spec = read_vnnlib(out / "vnnlib" / f"{c.name}.vnnlib", n_in=c.n_in, n_out=c.n_out)
        ref = condition_spec(c)
        assert spec.n_in == c.n_in and spec.n_out == c.n_out
        assert len(spec.cases) == len(ref.cases) == len(c.boxes)
        got = sorted((tuple(np.round(k.lower, 9)), tuple(np.round(k.upper, 9))) for k in spec.cases)
        want = sorted((tuple(np.round(np.asarray(lo, float), 9)), tuple(np.round(np.asarray(hi, float), 9)))
                      for lo, hi in c.boxes)
        assert got == want


def test_load_certificate_round_trip(cert_dir):
    out, cert = cert_dir
    back = load_certificate(out)
    for k, v in cert.nets.state_dict().items():
        assert torch.equal(v, back.nets.state_dict()[k])
    assert back.config.train == cert.config.train and back.config.certificate == cert.config.certificate
    assert back.report["queries"] == json.loads((out / "report.json").read_text())["queries"]
    # config.yaml alone is a platoon setup (corwa simulate --cert-dir reads it)
    from corwa_crown.scenarios.platoon.setup import load_platoon_setup
    assert load_platoon_setup(out / "config.yaml").system == cert.config.system


def test_resume_continues_from_checkpoint(cert_dir, tmp_path):
    out, cert = cert_dir
    cfg = dataclasses.replace(cert.config, train=dataclasses.replace(cert.config.train, max_rounds=1))
    again = certify(make("platoon", config=cfg.system), cfg, out=out)
    assert again.report["resumed_from_round"] == 1 and again.report["rounds"] == 1


def test_noncooperative_gives_diagonal_matrices():
    cfg = tiny_config(cooperative=False, q=3)
    system = make("platoon", config=cfg.system)
    nets = build_certificate_nets(system, cfg)
    L, U = nets.Lambda.numpy(), nets.Upsilon.numpy()
    assert np.count_nonzero(L - np.diag(np.diag(L))) == 0 and np.count_nonzero(U - np.diag(np.diag(U))) == 0
    assert np.all(np.diag(L) < 0)
    # and stays diagonal under training: there are no off-diagonal parameters at all
    assert nets.Lambda.off_param.numel() == 0 and nets.Upsilon.off_param.numel() == 0
    coop = build_certificate_nets(system, tiny_config(cooperative=True, q=3))
    assert np.count_nonzero(coop.Lambda.numpy() - np.diag(np.diag(coop.Lambda.numpy()))) == 2


def test_shipped_configs_load():
    for name in ("configs/train_platoon.yaml", "configs/train_platoon_ci.yaml"):
        cfg = load_certify_config(name)
        assert cfg.train.cooperative and cfg.system.n_followers == 3
    full = load_certify_config("configs/train_platoon.yaml")
    from corwa_crown.scenarios.platoon.setup import load_platoon_setup
    base = load_platoon_setup("configs/platoon.yaml")
    assert full.system == base.system     # the demo certifies the default platoon


def test_bad_config_names_the_field(tmp_path):
    from corwa_crown.systems.configio import ConfigError
    p = tmp_path / "bad.yaml"
    p.write_text("system:\n  name: platoon\ntrain:\n  epochs: -3\n")
    with pytest.raises(ConfigError, match="bad.yaml: train"):
        load_certify_config(p)
    p.write_text("train:\n  epochs: 3\n")   # no system: the config cannot say what it certifies
    with pytest.raises(ConfigError, match="bad.yaml: system: give 'name'"):
        load_certify_config(p)
    p.write_text("system:\n  name: nosuch\n")
    with pytest.raises(ConfigError, match="unknown system 'nosuch'"):
        load_certify_config(p)
    p.write_text("trian:\n  epochs: 3\n")
    with pytest.raises(ConfigError, match="trian"):
        load_certify_config(p)


def test_reverify_from_exported_files_is_consistent(cert_dir):
    """verify() again from the ONNX / VNN-LIB files: a query refuted on the torch
    module is never proven from its file, and vice versa."""
    from corwa_crown.certify import reverify_from_files
    out, cert = cert_dir
    res = reverify_from_files(out, timeout=3.0)
    verdicts = {q["name"]: q["verdict"] for q in json.loads((out / "report.json").read_text())["queries"]}
    assert set(res) == set(verdicts)
    for name, r in res.items():
        assert r["verdict"] in ("unsat", "sat", "timeout", "unknown")
        assert not {r["verdict"], verdicts[name]} == {"sat", "unsat"}, name


def test_goal_factor_list_length_and_cli_config_errors_exit_2(tmp_path, capsys):
    from corwa_crown.cli import main
    from corwa_crown.systems.configio import ConfigError
    p = tmp_path / "gf.yaml"
    p.write_text("system:\n  name: platoon\ncertificate:\n  goal_factor: [2.0, 1.0]\n")
    with pytest.raises(ConfigError, match="gf.yaml: certificate.goal_factor has 2 entries, the system has 3 agents"):
        load_certify_config(p)
    p.write_text("system:\n  name: platoon\ncertificate:\n  goal_factor: [2.0, 1.5, 1.0]\n")
    assert load_certify_config(p).certificate.goal_factors(3).tolist() == [2.0, 1.5, 1.0]
    # the command line prints the message (no traceback), keeps nothing half-written, exits 2
    p.write_text("system:\n  name: platoon\ntrain:\n  train_policy: maybe\n")
    out = tmp_path / "out"
    assert main(["demo", "--config", str(p), "--no-sim", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "gf.yaml: train.train_policy: expected true/false" in err and "Traceback" not in err
    assert not out.exists()   # refused before anything was written


def test_overrides_set_entries_and_name_bad_ones(tmp_path, capsys):
    from corwa_crown.cli import main
    from corwa_crown.systems.configio import ConfigError
    cfg = load_certify_config("configs/train_platoon_learned.yaml",
                              overrides=["nets.act=relu", "train.seed=7", "nets.hidden=[16, 4]"])
    base = load_certify_config("configs/train_platoon_learned.yaml")
    assert (cfg.nets.act, cfg.train.seed, list(cfg.nets.hidden)) == ("relu", 7, [16, 4])
    assert base.nets.act == "tanh" and cfg.certificate == base.certificate
    with pytest.raises(ConfigError, match="expected SECTION.KEY=VALUE"):
        load_certify_config("configs/train_platoon_learned.yaml", overrides=["nets.act"])
    with pytest.raises(ConfigError, match=r"nets: unknown field\(s\) \[.act_fn.\]"):   # an unknown key is refused like one in the file
        load_certify_config("configs/train_platoon_learned.yaml", overrides=["nets.act_fn=relu"])
    with pytest.raises(ConfigError, match="--set nets.act.x: act is not a section"):
        load_certify_config("configs/train_platoon_learned.yaml", overrides=["nets.act.x=1"])
    assert main(["certify", "--config", "configs/train_platoon_learned.yaml", "--set", "train.epochs=-1",
                 "--out", str(tmp_path / "o")]) == 2
    assert "train" in capsys.readouterr().err and not (tmp_path / "o").exists()
