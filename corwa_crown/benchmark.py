"""VNN-COMP-style benchmark folders from certificate conditions.

``generate(out, sources, config)`` writes

  onnx/<label>_<condition>.onnx          one network per condition (input "X", output "Y")
  vnnlib/<label>_<condition>_b<k>[_p<j>].vnnlib   one input box each (the violation)
  instances.csv                          onnx,vnnlib,timeout rows (no header)
  README.md                              what each instance asserts, how it was made
  abcrown.yaml                           an α-β-CROWN config for the folder (double_fp when a
                                         condition's margins are below float32 resolution)
  expected.csv                           our verifier's verdicts and times (when verified)

A *source* is a set of condition networks: the nets of a certificate directory
(``certificate_sources``) or nets built in memory from a seed (``memory_sources``).
The same seed and settings give byte-identical onnx/, vnnlib/, instances.csv and
README.md (expected.csv holds measured times, so only its verdicts repeat).

Module entry, in the spirit of VNN-COMP's generate_properties.py::

    python -m corwa_crown.benchmark SEED OUT [--cert DIR] [--split K] [--timeout S] [--no-verify]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch

from .spec.abcrown_config import write_config as write_abcrown_config
from .spec.onnx_standard import STANDARD_OPS, check_ops, is_piecewise_linear, standardize_file
from .spec.precision import float32_margin_check
from .spec.spec import Spec
from .spec.splits import centred_hole, grid_split, hole_split, widest_dims_counts
from .spec.benchmark_folder import EXPECTED_COLUMNS, read_expected_csv, write_expected_csv  # noqa: F401
from .spec.vnnlib import format_vnnlib, read_vnnlib

OPSET = 17
FLAVOURS = ("relu", "tanh")


@dataclass
class BenchmarkConfig:
    """seed: nets (memory sources) and test inputs; split: grid parts along the
    ``split_dims`` widest input dimensions of every box (1 = no split); hole: if
    > 0, lyapunov boxes become the 2n boxes around a centred hole of this width
    fraction; timeout: seconds per instance written to instances.csv; kinds /
    agents (0-based): which conditions to include (None = all)."""

    seed: int = 0
    split: int = 1
    split_dims: int = 2
    hole: float = 0.0
    timeout: float = 60.0
    opset: int = OPSET
    kinds: Optional[List[str]] = None
    agents: Optional[List[int]] = None
    verify: bool = True
    # "<source label>:<condition>" pairs left out (e.g. an instance our verifier
    # cannot solve within the timeout); listed in the README
    exclude: List[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if int(self.split) < 1:
            raise ValueError(f"split must be >= 1, got {self.split}")
        if not (0.0 <= float(self.hole) < 1.0):
            raise ValueError(f"hole must be in [0, 1), got {self.hole}")
        if not float(self.timeout) > 0:
            raise ValueError(f"timeout must be > 0, got {self.timeout}")


@dataclass
class Source:
    """Condition networks of one set of nets.  label: file-name prefix; stage:
    e.g. "certified", "round0" (untrained); note: one line for the README."""

    label: str
    stage: str
    system: object
    nets: object
    certificate: object  # CertificateConfig
    note: str = ""


@dataclass
class Instance:
    name: str
    onnx: str       # relative to the benchmark root
    vnnlib: str
    timeout: float
    label: str
    stage: str
    flavour: str    # "relu" (ReLU-only ops) or "tanh" (smooth)
    condition: str
    kind: str
    agent: int      # 1-based follower number
    input_names: List[str] = field(default_factory=list)
    n_out: int = 1
    lo: Optional[np.ndarray] = None
    hi: Optional[np.ndarray] = None
    float32_note: str = ""   # set when the condition's margins are below float32 resolution


# -- sources -----------------------------------------------------------------------------
def memory_sources(seed: int, system_name: str, flavours: Sequence[str] = FLAVOURS) -> List[Source]:
    """Untrained ("round 0") nets of the registered system ``system_name`` (default
    config, the system's own priors) per flavour, seeded from ``seed``.

    relu: every hidden activation ReLU, clamp-bounded policy (ReLU-only graph);
    tanh: tanh activations (smooth).  Their conditions partly hold and partly fail,
    which is what makes the verdict mix: nothing is forced, every verdict in
    expected.csv is what the verifier returned."""
    from .certificate.conditions import CertificateConfig
    from .certify import CertifyConfig, build_certificate_nets
    from .nets.factory import NetsConfig
    from .systems.registry import make

    out = []
    for k, fl in enumerate(flavours):
        if fl not in FLAVOURS:
            raise ValueError(f"unknown flavour {fl!r}; allowed {list(FLAVOURS)}")
        system = make(system_name)
        torch.manual_seed(int(seed) * 1000 + k)
        nets = build_certificate_nets(system, CertifyConfig(system_name=system_name,
                                                            nets=NetsConfig(act=fl, pi_bound="clamp")))
        out.append(Source(f"{fl}_r0", "round0", system, nets, CertificateConfig(),
                          f"{fl} activations, untrained (round 0) nets, torch seed {int(seed) * 1000 + k}"))
    return out


def certificate_sources(cert_dir, seed: int) -> List[Source]:
    """The certified nets of a certificate directory plus the untrained round-0
    nets of the same configuration (seeded from ``seed``, with the Lyapunov prior
    if the configuration uses one), as the "early round" source."""
    from .certify import initial_nets, load_certificate

    cert = load_certificate(cert_dir)
    cfg = cert.config
    act = cfg.nets.act
    early = initial_nets(cert.system, cfg, seed=int(seed))
    q = cert.report.get("queries", [])
    proven = sum(1 for r in q if r.get("verdict") == "unsat")
    stage = "certified" if q and proven == len(q) else "trained"
    return [Source(f"{act}_cert", stage, cert.system, cert.nets, cfg.certificate,
                   f"{act} nets of the certificate directory {Path(cert_dir).name} (trained; its report: "
                   f"{proven} of {len(q)} queries unsat)"),
            Source(f"{act}_r0", "round0", cert.system, early, cfg.certificate,
                   f"{act} nets of the same configuration before training (round 0), torch seed {int(seed)}")]


# -- ONNX export --------------------------------------------------------------------------
def export_condition(module: torch.nn.Module, n_in: int, path, boxes: Sequence[tuple], opset: int = OPSET,
                     seed: int = 0, n_check: int = 256, tol: float = 1e-5) -> str:
    """Export ``module`` to ``path`` in the standard operator set; return its
    flavour ("relu" if the graph is piecewise linear (ReLU-only), else "tanh": smooth).

    Checks: onnx.checker (in standardize_file), op types within STANDARD_OPS, and
    onnxruntime equal to the float32 module within tol * max(1, |y|) on n_check
    points drawn uniformly from ``boxes`` (raises OnnxError otherwise)."""
    from .spec.onnx_error import OnnxError
    from .spec.onnx_export import export_onnx
    from .spec.ort import run_onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        export_onnx(module, n_in, raw, opset=opset, seed=seed)
        standardize_file(raw, path)
    check_ops(path, STANDARD_OPS)
    rng = np.random.default_rng(seed)
    xs = [lo + (hi - lo) * rng.random((max(1, n_check // len(boxes)), len(lo))) for lo, hi in boxes]
    x = np.concatenate(xs)
    with torch.no_grad():
        ref = module.float()(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    got = run_onnx(str(path), x)
    err = float(np.max(np.abs(got - ref) / np.maximum(1.0, np.abs(ref))))
    if not np.all(np.isfinite(got)) or err > tol:
        raise OnnxError(f"{path}: onnxruntime differs from the torch module by {err:.3g} (tolerance {tol})")
    return "relu" if is_piecewise_linear(path) else "tanh"


# -- instances -----------------------------------------------------------------------------
def _boxes_for(cond, config: BenchmarkConfig) -> List[tuple]:
    """[(k, j, lo, hi)]: box k of the condition, piece j (j = -1: unsplit)."""
    out = []
    for k, (lo, hi) in enumerate(cond.boxes):
        pieces = [(lo, hi)]
        if config.hole > 0 and cond.kind == "lyapunov":
            hlo, hhi = centred_hole(lo, hi, 0.5 * (lo + hi), config.hole)
            pieces = hole_split(lo, hi, hlo, hhi)
        if config.split > 1:
            pieces = [p for plo, phi in pieces
                      for p in grid_split(plo, phi, widest_dims_counts(plo, phi, config.split, config.split_dims))]
        if len(pieces) == 1:
            out.append((k, -1, pieces[0][0], pieces[0][1]))
        else:
            out += [(k, j, plo, phi) for j, (plo, phi) in enumerate(pieces)]
    return out


def _vnnlib_comment(inst: Instance, source: Source) -> str:
    lines = [f"corwa-crown benchmark instance {inst.name}",
             f"condition {inst.condition} ({inst.kind}) of follower {inst.agent}; nets: {source.note}",
             f"inputs X_0..X_{len(inst.input_names) - 1} = {', '.join(inst.input_names)}",
             f"the certificate condition is: every output Y_j > 0 on this box",
             "this file asserts its VIOLATION (some Y_j <= 0): unsat = the condition holds here"]
    return "\n".join(lines)


def build_instances(out: Path, sources: Sequence[Source], config: BenchmarkConfig,
                    log=None) -> List[Instance]:
    """Write onnx/ and vnnlib/ for every selected condition of every source."""
    from .certificate.conditions import build_conditions

    out = Path(out)
    insts: List[Instance] = []
    known = {f"{src.label}:{c.name}" for src in sources
             for c in build_conditions(src.system, src.nets, src.certificate)}
    unknown = [e for e in config.exclude if e not in known]
    if unknown:
        raise ValueError(f"exclude: {unknown} name no condition of these sources (use LABEL:CONDITION, "
                         f"labels {sorted({s.label for s in sources})}, e.g. {sorted(known)[0]})")
    for src in sources:
        conds = build_conditions(src.system, src.nets, src.certificate)
        for cond in conds:
            if config.kinds is not None and cond.kind not in config.kinds:
                continue
            if config.agents is not None and cond.agent not in config.agents:
                continue
            if f"{src.label}:{cond.name}" in config.exclude:
                continue
            onnx_rel = f"onnx/{src.label}_{cond.name}.onnx"
            flavour = export_condition(cond.module, cond.n_in, out / onnx_rel, cond.boxes, config.opset,
                                       seed=config.seed)
            chk = float32_margin_check(cond.module, cond.boxes, seed=config.seed)
            note = chk.message(f"{src.label}:{cond.name}") if chk.tight else ""
            for k, j, lo, hi in _boxes_for(cond, config):
                stem = f"{src.label}_{cond.name}_b{k}" + (f"_p{j}" if j >= 0 else "")
                inst = Instance(stem, onnx_rel, f"vnnlib/{stem}.vnnlib", float(config.timeout), src.label,
                                src.stage, flavour, cond.name, cond.kind, cond.agent + 1,
                                list(cond.input_names), cond.n_out, np.asarray(lo), np.asarray(hi), note)
                # the file states the strict reading (Y_j > 0), as its comment says
                spec = Spec.all_greater_than(lo, hi, n_out=cond.n_out, threshold=0.0)
                (out / "vnnlib").mkdir(parents=True, exist_ok=True)
                with open(out / inst.vnnlib, "w", encoding="utf-8", newline="\n") as fh:
                    fh.write(format_vnnlib(spec, _vnnlib_comment(inst, src)))
                insts.append(inst)
            if log:
                log(f"exported {onnx_rel} ({flavour})")
    return insts


def write_instances_csv(out: Path, insts: Sequence[Instance]) -> None:
    with open(Path(out) / "instances.csv", "w", encoding="utf-8", newline="\n") as fh:
        for i in insts:
            fh.write(f"{i.onnx},{i.vnnlib},{_fmt_timeout(i.timeout)}\n")


def _fmt_timeout(t: float) -> str:
    return str(int(t)) if float(t).is_integer() else repr(float(t))


def verify_instances(root: Path, insts: Sequence[Instance], log=None) -> List[dict]:
    """Run our verifier on every instance from its files (ONNX read back with
    load_onnx, VNN-LIB with read_vnnlib), one torch thread.  Returns one row per
    instance with exactly what the verifier returned."""
    from .verify.api import Verifier, VerifyConfig

    ver = Verifier(VerifyConfig(threads=1))
    rows = []
    for i in insts:
        spec = read_vnnlib(Path(root) / i.vnnlib)
        r = ver.verify(Path(root) / i.onnx, spec, timeout=i.timeout)
        rows.append({"onnx": i.onnx, "vnnlib": i.vnnlib, "result": r.verdict, "time_s": f"{r.time_s:.3f}",
                     "boxes": str(r.boxes), "certified_fraction": f"{r.certified_fraction:.6f}"})
        if log:
            log(f"{i.name}: {r.summary()}")
    return rows


def generate(out, sources: Sequence[Source], config: Optional[BenchmarkConfig] = None,
             command: str = "", log=None) -> List[Instance]:
    """Write a whole benchmark folder to ``out`` (created; existing onnx/ and
    vnnlib/ files of the same names are overwritten, others left alone)."""
    from .benchmark_readme import readme_text

    cfg = config or BenchmarkConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    insts = build_instances(out, sources, cfg, log)
    if not insts:
        raise ValueError("no instances selected (check kinds / agents)")
    write_instances_csv(out, insts)
    with open(out / "README.md", "w", encoding="utf-8", newline="\n") as fh:
        fh.write(readme_text(insts, sources, cfg, command))
    notes = list(dict.fromkeys(i.float32_note for i in insts if i.float32_note))
    for n in notes:
        print(f"warning: {n}", file=sys.stderr)
    write_abcrown_config(out, double_fp=bool(notes),
                         why_double=f"{len(notes)} condition(s) have margins below float32 resolution")
    if cfg.verify:
        write_expected_csv(out, verify_instances(out, insts, log))
    return insts


# -- entry --------------------------------------------------------------------------------
def add_generation_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", type=int, default=1, help="grid parts along the 2 widest box dimensions (default 1)")
    p.add_argument("--hole", type=float, default=0.0,
                   help="lyapunov boxes as 2n boxes around a centred hole of this width fraction (default 0: off)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per instance (default 60)")
    p.add_argument("--kinds", default=None, help="comma-separated condition kinds (default: all)")
    p.add_argument("--no-verify", action="store_true", help="do not run the verifier (no expected.csv)")
    p.add_argument("--exclude", default=None,
                   help="comma-separated LABEL:CONDITION pairs to leave out, e.g. relu_cert:barrier_3 "
                        "(listed in the README)")


def config_from_args(a, seed: int) -> BenchmarkConfig:
    kinds = [k.strip() for k in a.kinds.split(",")] if a.kinds else None
    excl = [e.strip() for e in a.exclude.split(",") if e.strip()] if getattr(a, "exclude", None) else []
    return BenchmarkConfig(seed=int(seed), split=a.split, hole=a.hole, timeout=a.timeout, kinds=kinds,
                           verify=not a.no_verify, exclude=excl)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m corwa_crown.benchmark",
                                description="Generate the corwa VNN-COMP benchmark from a seed.")
    p.add_argument("seed", type=int)
    p.add_argument("out")
    p.add_argument("--cert", action="append", default=None,
                   help="certificate directory (repeatable: one source pair per directory; default: nets built "
                        "in memory)")
    p.add_argument("--system", default=None,
                   help="registered system whose untrained nets are built in memory (without --cert)")
    add_generation_args(p)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if not a.cert and not a.system:
        print("error: give --cert DIR (repeatable) or --system NAME", file=sys.stderr)
        return 2
    try:
        cfg = config_from_args(a, a.seed)
        sources = ([s for d in a.cert for s in certificate_sources(d, a.seed)] if a.cert
                   else memory_sources(a.seed, a.system))
        labels = [s.label for s in sources]
        if len(set(labels)) != len(labels):
            raise ValueError(f"certificate directories give clashing source labels {labels} "
                             f"(two certificates with the same activation)")
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cmd = "python -m corwa_crown.benchmark " + " ".join(
        [str(a.seed), "OUT"] + [t for d in (a.cert or []) for t in ("--cert", _cert_arg(d))] + _flag_text(a))
    try:
        insts = generate(a.out, sources, cfg, command=cmd, log=lambda s: print(s, flush=True))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(insts)} instances to {a.out}")
    return 0


def _cert_arg(d) -> str:
    """A certificate directory as written in the README command: relative to the
    current directory when below it (stable across machines), else its name."""
    p = Path(d).resolve()
    try:
        return p.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.name


def _flag_text(a) -> List[str]:
    out = []
    if a.split != 1:
        out += ["--split", str(a.split)]
    if a.hole:
        out += ["--hole", repr(a.hole)]
    if a.timeout != 60.0:
        out += ["--timeout", _fmt_timeout(a.timeout)]
    if a.kinds:
        out += ["--kinds", a.kinds]
    if getattr(a, "exclude", None):
        out += ["--exclude", a.exclude]
    if a.no_verify:
        out += ["--no-verify"]
    return out


if __name__ == "__main__":
    sys.exit(main())
