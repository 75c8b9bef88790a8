"""α-β-CROWN configs: every key of the shipped and generated YAML files is one that the
listed α-β-CROWN release accepts (corwa_crown/spec/abcrown_keys.txt), the commands in their
comments name files that exist, and float64 / tight-margin folders ask for double_fp."""
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from corwa_crown.spec.abcrown_config import (CONFIG_NAME, KEYS_FILE, known_keys, leaf_paths, unknown_keys,
                                             write_config)
from corwa_crown.spec.precision import float32_margin_check

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = ROOT / "vnnlib" / "corwa_platoon"
# keys of older releases that the current one refuses ("Config key [...] not found!")
REMOVED = ["bab.branching.input_split.enhanced_bound_prop_method",
           "bab.branching.input_split.enhanced_branching_method",
           "bab.branching.input_split.enhanced_bound_patience", "bab.branching.input_split.attack_patience"]


def test_key_list_names_its_source_and_is_consistent():
    head = KEYS_FILE.read_text().splitlines()[:12]
    assert any(re.search(r"commit [0-9a-f]{40}", s) for s in head)
    keys = known_keys()
    assert len(keys) > 250
    assert {"general.double_fp", "general.csv_name", "bab.timeout", "bab.branching.method",
            "bab.branching.input_split.enable", "attack.pgd_order"} <= keys
    assert not set(REMOVED) & keys
    # no key is both a leaf and a section (YAML could not hold both)
    for k in keys:
        parts = k.split(".")
        assert not any(".".join(parts[:i]) in keys for i in range(1, len(parts))), k


def test_unknown_keys_are_reported():
    cfg = {"general": {"device": "cpu"}, "bab": {"branching": {"input_split": {"enable": True,
                                                                               "attack_patience": 20}}}}
    assert unknown_keys(cfg) == ["bab.branching.input_split.attack_patience"]
    assert list(leaf_paths(cfg)) == ["general.device", "bab.branching.input_split.enable",
                                     "bab.branching.input_split.attack_patience"]


@pytest.mark.parametrize("name,device", [("corwa_platoon_cpu.yaml", "cpu"), ("corwa_platoon_gpu.yaml", "cuda")])
def test_shipped_configs_load_on_the_listed_release(name, device):
    path = ROOT / "configs" / "abcrown" / name
    cfg = yaml.safe_load(path.read_text())
    assert unknown_keys(cfg) == []
    assert cfg["general"]["device"] == device and cfg["general"]["csv_name"] == "instances.csv"
    assert cfg["bab"]["branching"]["input_split"]["enable"] is True
    # root_path comes from the command line (a path in the file would be relative to
    # wherever abcrown.py is started)
    assert "root_path" not in cfg["general"]
    text = path.read_text()
    # the commands in the comments work from the repository root: every path they name exists
    named = re.findall(r"--(?:config|root_path|onnx_path|vnnlib_path) (\S+)", text)
    assert len(named) >= 5
    for p in named:
        assert (ROOT / p).exists(), p
    # the comment states the timeout that csv runs use: instances.csv's third column
    timeouts = {line.rsplit(",", 1)[1].strip() for line in (SHIPPED / "instances.csv").read_text().splitlines()}
    assert len(timeouts) == 1 and f"{timeouts.pop()} s" in text


@pytest.mark.parametrize("double_fp", [False, True])
def test_written_config_keys_and_double_fp(tmp_path, double_fp):
    path = write_config(tmp_path, double_fp=double_fp, why_double="test")
    assert path.name == CONFIG_NAME
    cfg = yaml.safe_load(path.read_text())
    assert unknown_keys(cfg) == []
    assert cfg["general"].get("double_fp", False) is double_fp


def test_shipped_folder_has_a_checked_config():
    cfg = yaml.safe_load((SHIPPED / CONFIG_NAME).read_text())
    assert unknown_keys(cfg) == []
    assert (SHIPPED / "expected.csv").is_file()


def test_generated_folder_has_a_checked_config(tmp_path):
    from corwa_crown.benchmark import BenchmarkConfig, generate, memory_sources

    generate(tmp_path, memory_sources(0, "platoon", flavours=["relu"]), BenchmarkConfig(kinds=["init_level"], agents=[0],
                                                                             verify=False))
    cfg = yaml.safe_load((tmp_path / CONFIG_NAME).read_text())
    assert unknown_keys(cfg) == []


class _Lin(torch.nn.Module):
    def __init__(self, c):
        super().__init__()
        self.c = c

    def forward(self, x):
        # 10 * (x0 - x0) + c: exact zero in float64, float32 keeps c only if c >> ulp(10)
        return (10.0 + x[:, :1]) - (10.0 + x[:, :1]) * (1.0 - 1e-9) + self.c


def test_float32_margin_check_flags_margins_below_resolution():
    boxes = [(np.zeros(2), np.ones(2))]
    assert float32_margin_check(_Lin(1.0), boxes).tight is False
    tight = float32_margin_check(_Lin(0.0), boxes)   # margin ~1e-8, float32 error ~1e-6
    assert tight.tight and 0 < tight.tight_margin <= 4 * tight.tight_error
    assert "below float32 resolution" in tight.message("q")


def test_band_lyapunov_queries_are_flagged(tmp_path):
    from corwa_crown.scenarios.band.queries import BandConstants, build_band_queries
    from corwa_crown.scenarios.band.certify import load_band_config

    p, b, _ = load_band_config(ROOT / "configs" / "platoon_band.yaml")
    qs = {q.name: q for q in build_band_queries(BandConstants.make(p, b), p.n_followers)}
    assert float32_margin_check(qs["band_lyapunov_1"].module, qs["band_lyapunov_1"].boxes).tight
    assert not float32_margin_check(qs["band_barrier_1"].module, qs["band_barrier_1"].boxes).tight
