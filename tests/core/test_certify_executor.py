"""certify() through an executor (issue 18): the same verdicts, box counts, CEGIS
history and trained nets as the in-process path; the executor settings live in
train (YAML) and on the command line, and stay out of the config fingerprint."""
from __future__ import annotations

import importlib.util
import sys

import pytest
import torch

from corwa_crown.certificate import CertificateConfig
from corwa_crown.certify import CertifyConfig, ExportConfig, certify, config_fingerprint
from corwa_crown.scenarios.platoon.system import PlatoonConfig
from corwa_crown.systems import make
from corwa_crown.systems.configio import ConfigError
from corwa_crown.train import TrainConfig
from corwa_crown.verify.executor import SerialExecutor, make_executor

HAVE_RAY = importlib.util.find_spec("ray") is not None


def budget_config(**train) -> CertifyConfig:
    """Two followers, two CEGIS rounds; box budgets decide every verdict (the wall-clock
    timeouts are caps far above what a query needs), so the runs are comparable."""
    kw = dict(n_samples=200, batch_size=100, epochs=1, max_rounds=2, verify_timeout=120.0, final_timeout=120.0,
              verify_max_boxes=60, final_max_boxes=120, attack_samples=256, attack_restarts=2, attack_steps=3,
              progress=False, time_budget=600.0, final_budget=600.0)
    kw.update(train)
    return CertifyConfig(system=PlatoonConfig(n_followers=2),
                         certificate=CertificateConfig(kinds=["lyapunov", "barrier_init", "init_level", "goal"]),
                         train=TrainConfig(**kw), export=ExportConfig(onnx=False))


def _run(cfg: CertifyConfig, executor=None):
    torch.set_num_threads(1)
    return certify(make("platoon", config=cfg.system), cfg, executor=executor)


def _outcome(cert) -> dict:
    """Everything that must not depend on where the verifier ran (times excluded)."""
    rep = cert.report
    hist = [{k: h[k] for k in ("round", "unsat", "total", "buffer", "frozen", "failed", "deferred")}
            for h in rep["history"]]
    return {"queries": [(q["name"], q["verdict"], q["boxes"], q["source"], q["round"]) for q in rep["queries"]],
            "rounds": rep["rounds"], "history": hist, "caps": rep["budgets"]["wall_clock_caps_hit"]}


def _same_nets(a, b) -> bool:
    sa, sb = a.nets.state_dict(), b.nets.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.fixture(scope="module")
def in_process():
    return _run(budget_config())


def test_the_in_process_run_verifies_and_trains(in_process):
    """The reference is not vacuous: the verifier ran in the final pass and training
    changed the nets between rounds (a buffer was filled or a query proven)."""
    rep = in_process.report
    assert rep["executor"]["backend"] == "in-process"
    assert any(q["source"] == "verify" and q["boxes"] > 0 for q in rep["queries"])
    assert rep["rounds"] >= 1 and len(rep["history"]) == rep["rounds"]


def test_fanned_out_replay_equals_the_serial_loop(in_process):
    """The executor path (jobs, second wave of twins, in-order replay of buffer additions
    and proofs) run on an in-process executor: identical outcome and nets."""
    other = _run(budget_config(), executor=SerialExecutor(1))
    assert _outcome(other) == _outcome(in_process)
    assert _same_nets(other, in_process)


def test_two_worker_processes_give_the_same_certificate(in_process):
    cfg = budget_config(workers=2)   # certify() makes and closes the pool itself
    two = _run(cfg)
    assert two.report["executor"] == {"backend": "process", "workers": 2}
    assert _outcome(two) == _outcome(in_process)
    assert _same_nets(two, in_process)


def test_twins_are_cached_or_verified_again_as_in_the_serial_loop(monkeypatch):
    """Queries with one fingerprint (here: every condition of a kind, by a patched
    fingerprint, the same for both paths): a twin of a proven query is 'cached', a twin
    of an unproven one is verified again (the executor path's second wave)."""
    import corwa_crown.train.cegis as cegis
    monkeypatch.setattr(cegis, "condition_fingerprint", lambda c, system=None: f"twin:{c.kind}")
    cfg = budget_config(max_rounds=1)
    a, b = _run(cfg), _run(cfg, executor=SerialExecutor(1))
    assert _outcome(a) == _outcome(b) and _same_nets(a, b)
    final = {q[0]: q for q in _outcome(a)["queries"]}
    second = [final[f"{k}_2"] for k in ("lyapunov", "barrier_init", "init_level", "goal")]
    assert any(q[3] == "cached" for q in second)                       # a proven twin
    assert any(q[3] == "verify" and q[1] != "unsat" for q in second)   # an unproven one, run again


def test_lazy_verify_off_attacks_in_the_driver_and_matches():
    """With lazy_verify false the serial loop attacks each query right before verifying
    it; the executor path attacks first and replays: the same outcome."""
    cfg = budget_config(lazy_verify=False, max_rounds=1)
    a, b = _run(cfg), _run(cfg, executor=SerialExecutor(1))
    assert _outcome(a) == _outcome(b) and _same_nets(a, b)


def test_executor_settings_do_not_change_the_fingerprint():
    base = budget_config()
    assert config_fingerprint(base) == config_fingerprint(budget_config(workers=3))
    assert config_fingerprint(base) == config_fingerprint(budget_config(backend="ray", address="auto"))
    assert config_fingerprint(base) != config_fingerprint(budget_config(verify_max_boxes=61))


def test_bad_settings_name_the_field():
    from corwa_crown.systems.configio import from_mapping
    with pytest.raises(ConfigError, match=r"train: train.workers must be an integer >= 1, got 0"):
        from_mapping(TrainConfig, {"workers": 0}, "train")
    with pytest.raises(ConfigError, match=r"train.backend must be one of \['process', 'ray'\], got 'pool'"):
        from_mapping(TrainConfig, {"backend": "pool"}, "train")
    with pytest.raises(ConfigError, match=r"train.address is for backend ray only"):
        from_mapping(TrainConfig, {"address": "auto"}, "train")
    assert from_mapping(TrainConfig, {"backend": "ray", "address": "10.0.0.1:6379"}, "train").workers == 1


# -- the command line ------------------------------------------------------------------------
def _yaml(tmp_path, extra: str = "") -> str:
    p = tmp_path / "c.yaml"
    p.write_text("system:\n  name: platoon\n  n_followers: 1\ncertificate:\n  kinds: [init_level]\n"
                 "train:\n  n_samples: 100\n  batch_size: 50\n  epochs: 1\n  max_rounds: 1\n  progress: false\n"
                 "  attack_samples: 64\n  attack_restarts: 1\n  attack_steps: 1\n  verify_max_boxes: 20\n"
                 "  final_max_boxes: 20\n" + extra + "export:\n  onnx: false\n")
    return str(p)


@pytest.mark.parametrize("argv, needle", [
    (["--workers", "0"], "argument --workers: expected an integer >= 1, got 0"),
    (["--workers", "two"], "argument --workers: expected an integer >= 1, got 'two'"),
    (["--backend", "pool"], "argument --backend: invalid choice: 'pool'"),
])
def test_cli_bad_flag_values_exit_2(tmp_path, capsys, argv, needle):
    from corwa_crown.cli import main
    for cmd in (["certify", "--config", _yaml(tmp_path), "--out", str(tmp_path / "o")], ["demo", "--no-sim"]):
        with pytest.raises(SystemExit) as e:
            main(cmd + argv)
        assert e.value.code == 2
        assert needle in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_cli_address_needs_ray_and_demo_flags_only_where_read(tmp_path, capsys):
    from corwa_crown.cli import main
    out = tmp_path / "o"
    assert main(["certify", "--config", _yaml(tmp_path), "--out", str(out), "--address", "auto"]) == 2
    assert "corwa certify: error: --address needs --backend ray" in capsys.readouterr().err
    assert main(["demo", "--out", str(out), "--no-sim", "--address", "auto"]) == 2
    assert "corwa demo platoon: error: --address needs --backend ray" in capsys.readouterr().err
    # a config asking for Ray keeps its address unless a flag picks another backend
    assert main(["certify", "--config", _yaml(tmp_path, "  backend: process\n  address: auto\n"),
                 "--out", str(out)]) == 2
    assert "train.address is for backend ray only" in capsys.readouterr().err
    assert not out.exists()


def test_cli_ray_without_ray_installed_gives_the_install_hint(tmp_path, capsys, monkeypatch):
    from corwa_crown.cli import main
    monkeypatch.setitem(sys.modules, "ray", None)   # `import ray` now raises ImportError
    out = tmp_path / "o"
    assert main(["certify", "--config", _yaml(tmp_path), "--out", str(out), "--backend", "ray"]) == 2
    err = capsys.readouterr().err
    assert "corwa certify: error: the Ray backend needs the optional dependency ray" in err
    assert "pip install 'corwa-crown[ray]'" in err
    assert main(["demo", "--out", str(out), "--no-sim", "--backend", "ray", "--config", _yaml(tmp_path)]) == 2
    assert "pip install 'corwa-crown[ray]'" in capsys.readouterr().err
    assert not out.exists()


def test_cli_certify_with_two_workers_writes_the_same_verdicts(tmp_path):
    import json

    from corwa_crown.cli import main
    cfg = _yaml(tmp_path)
    reps = {}
    for name, flags in (("one", []), ("two", ["--workers", "2"])):
        main(["certify", "--config", cfg, "--out", str(tmp_path / name), *flags])
        reps[name] = json.loads((tmp_path / name / "report.json").read_text())
    assert reps["two"]["executor"] == {"backend": "process", "workers": 2}
    assert [(q["name"], q["verdict"], q["boxes"]) for q in reps["one"]["queries"]] == \
        [(q["name"], q["verdict"], q["boxes"]) for q in reps["two"]["queries"]]


@pytest.mark.skipif(not HAVE_RAY, reason="ray not installed (tools/install.sh installs corwa-crown[ray])")
def test_a_local_ray_gives_the_same_certificate(in_process):
    # a private local Ray for the run (35 s with its start-up, load average 5.4 on 2 cores)
    with make_executor("ray", 2) as ex:
        ray_cert = _run(budget_config(), executor=ex)
    assert ray_cert.report["executor"]["backend"] == "ray"
    assert _outcome(ray_cert) == _outcome(in_process)
    assert _same_nets(ray_cert, in_process)
