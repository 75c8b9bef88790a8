"""α-β-CROWN configuration for corwa benchmark folders, and the check of its keys.

α-β-CROWN reads a YAML file whose nested keys must each be a "hierarchy" registered
in its ``complete_verifier/arguments.py``; an unknown key stops it at start-up
(``ValueError: Config key [...] not found!``).  ``abcrown_keys.txt`` beside this
module lists the accepted keys of one release (its header names the commit), and
:func:`unknown_keys` checks a mapping against it.  Every config this module writes
is checked before it is written; the shipped ``configs/abcrown/*.yaml`` are checked
by the tests.

The settings are those of an input-split branch-and-bound (our queries have 2-6
inputs): CROWN bounds, the "sb" branching rule on the input box, PGD first.  In csv
mode (``--root_path FOLDER``, ``csv_name: instances.csv``) α-β-CROWN takes each
instance's timeout from the third column of instances.csv; ``bab.timeout`` only
applies to a single instance given with ``--onnx_path`` / ``--vnnlib_path``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Mapping

import yaml

KEYS_FILE = Path(__file__).with_name("abcrown_keys.txt")
CONFIG_NAME = "abcrown.yaml"


def known_keys() -> frozenset:
    """The dotted key paths of ``abcrown_keys.txt`` (comment lines skipped)."""
    lines = KEYS_FILE.read_text(encoding="utf-8").splitlines()
    return frozenset(s.strip() for s in lines if s.strip() and not s.lstrip().startswith("#"))


def leaf_paths(cfg: Mapping, prefix: str = "") -> Iterator[str]:
    """Dotted paths of the leaves of a nested mapping (what α-β-CROWN looks up)."""
    for k, v in cfg.items():
        if isinstance(v, Mapping):
            yield from leaf_paths(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


def unknown_keys(cfg: Mapping) -> List[str]:
    """Leaf paths of ``cfg`` that the listed α-β-CROWN release would refuse."""
    known = known_keys()
    return [p for p in leaf_paths(cfg) if p not in known]


@dataclass
class AbcrownSettings:
    """device: "cpu" or "cuda"; double_fp: run in float64 (needed when margins are
    below float32 resolution, and for float64 ONNX files); batch_size: sub-boxes
    bounded per step; pgd_restarts: random PGD starts before branching."""

    device: str = "cpu"
    double_fp: bool = False
    batch_size: int = 256
    pgd_restarts: int = 1000

    def __post_init__(self) -> None:
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")


def config_mapping(s: AbcrownSettings) -> dict:
    """The nested config (keys as in arguments.py) for an input-split run of a folder."""
    general = {"device": s.device, "csv_name": "instances.csv",
               "enable_incomplete_verification": False, "loss_reduction_func": "max",
               "results_file": "abcrown_results.txt"}
    if s.double_fp:
        general["double_fp"] = True
    return {
        "general": general,
        "solver": {"batch_size": int(s.batch_size), "bound_prop_method": "crown"},
        "bab": {"branching": {"method": "sb", "input_split": {"enable": True, "sb_coeff_thresh": 0.01}}},
        "attack": {"pgd_order": "before", "pgd_restarts": int(s.pgd_restarts)},
    }


def config_text(s: AbcrownSettings, folder_hint: str = "FOLDER", why_double: str = "") -> str:
    """YAML text of :func:`config_mapping` with a header saying how to run it."""
    cfg = config_mapping(s)
    bad = unknown_keys(cfg)
    if bad:  # a programming error here, not a user's: the writer must not ship such a file
        raise ValueError(f"α-β-CROWN would refuse the keys {bad} (see {KEYS_FILE.name})")
    head = [
        "# α-β-CROWN configuration for this benchmark folder (written by corwa-crown; every key",
        f"# checked against corwa_crown/spec/{KEYS_FILE.name}, which names the α-β-CROWN commit).",
        "# All instances (each instance's timeout is the third column of instances.csv):",
        f"#   python ABCROWN/complete_verifier/abcrown.py --config {folder_hint}/{CONFIG_NAME} --root_path {folder_hint}",
        "# One instance (then the timeout is bab.timeout, 360 s unless given):",
        f"#   python ABCROWN/complete_verifier/abcrown.py --config {folder_hint}/{CONFIG_NAME} \\",
        f"#       --onnx_path {folder_hint}/ONNX --vnnlib_path {folder_hint}/VNNLIB --timeout 120",
        "# ABCROWN is a checkout of github.com/Verified-Intelligence/alpha-beta-CROWN"
        + (", FOLDER this folder." if folder_hint == "FOLDER" else "."),
    ]
    if s.double_fp:
        head.append(f"# general.double_fp: float64 throughout{': ' + why_double if why_double else ''}.")
    return "\n".join(head) + "\n" + yaml.safe_dump(cfg, sort_keys=False)


def write_config(folder, double_fp: bool, why_double: str = "", device: str = "cpu") -> Path:
    """Write ``folder``/abcrown.yaml (its commands name the folder FOLDER, so that the
    same inputs give the same file wherever it is written); returns its path."""
    folder = Path(folder)
    path = folder / CONFIG_NAME
    text = config_text(AbcrownSettings(device=device, double_fp=double_fp), "FOLDER", why_double)
    path.write_text(text, encoding="utf-8")
    return path
