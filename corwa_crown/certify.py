"""``certify(system, config) -> Certificate``: train, verify and write a certificate.

A certificate directory holds
  config.yaml            system / nets / certificate sections (load_platoon_setup reads it, so
                         ``corwa simulate --cert-dir`` works on the directory)
  train.yaml             train / prior / export sections (load_certificate merges both)
  nets.pt                torch state dict of the CertificateNets
  onnx/<name>.onnx       one file per condition (frozen module: outputs must be > 0)
  vnnlib/<name>.vnnlib   its VNN-LIB property (the violation: some output <= 0)
  instances.csv          onnx,vnnlib,timeout rows, for ``corwa batch``
  report.json            per-query verdicts, side-condition checks, times, seed, rounds
  summary.md             the same for people
  checkpoints/           the CEGIS checkpoints (resume by re-running with the same out)
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Union

import numpy as np
import torch
import yaml

from .certificate.checks import check_all, check_domains, steps_to_goal
from .certificate.conditions import CertificateConfig, Condition, build_conditions, condition_spec
from .certificate.setup import PlatoonSetup
from .nets.coupling import CouplingMatrix
from .nets.factory import (CertificateNets, NetsConfig, build_nets, build_platoon_nets, component_edges,
                           coupling_edges)
from .systems.configio import ConfigError, from_mapping, load_yaml
from .systems.platoon import PlatoonConfig
from .systems.registry import make
from .train.cegis import Cegis, QueryRecord
from .train.config import TrainConfig
from .train.priors import apply_lyapunov_prior, apply_modal_prior

REPORT_VERSION = 1
SETUP_SECTIONS = ("system", "nets", "certificate")
RUN_SECTIONS = ("train", "prior", "export")


@dataclass
class PriorConfig:
    """Initial certificate (train.priors).  kind "eigen": eigen-direction prior with
    R scaled by V_scale and the MLP part by phi_scale; for neighbourhood-input V
    the neighbours-off-nominal direction by marginal_scale as well.  kind "modal":
    one V component per closed-loop mode with Lambda and delta designed from the
    linearisation (needs nets.V_components = state dimension)."""

    lyapunov: bool = True
    kind: str = "eigen"          # "eigen": scalar eigen-direction prior; "modal": vector modal design
    V_scale: float = 1.0
    phi_scale: float = 0.1
    marginal_scale: float = 0.3
    modal_slack: float = 0.05    # "modal": rate and gain slack (strict inequalities)
    modal_delta_floor: float = 1e-4

    def __post_init__(self) -> None:
        if self.kind not in ("eigen", "modal"):
            raise ValueError(f"prior.kind must be 'eigen' or 'modal', got {self.kind!r}")
        if not 0.0 < self.modal_slack < 1.0:
            raise ValueError(f"prior.modal_slack must lie in (0, 1), got {self.modal_slack}")
        if self.modal_delta_floor <= 0:
            raise ValueError(f"prior.modal_delta_floor must be > 0, got {self.modal_delta_floor}")


@dataclass
class ExportConfig:
    """onnx: write ONNX + VNN-LIB + instances.csv; reverify_onnx: verify every
    query again from the exported files (read back with load_onnx / read_vnnlib)."""

    onnx: bool = True
    reverify_onnx: bool = False
    instance_timeout: float = 60.0


@dataclass
class CertifyConfig:
    system: PlatoonConfig = field(default_factory=PlatoonConfig)
    nets: NetsConfig = field(default_factory=NetsConfig)
    certificate: CertificateConfig = field(default_factory=CertificateConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    system_name: str = "platoon"

    @property
    def setup(self) -> PlatoonSetup:
        return PlatoonSetup(self.system, self.nets, self.certificate, self.system_name)


_SECTIONS = {"system": PlatoonConfig, "nets": NetsConfig, "certificate": CertificateConfig,
             "train": TrainConfig, "prior": PriorConfig, "export": ExportConfig}


def certify_config_from_mapping(data: dict, where: str = "config") -> CertifyConfig:
    """CertifyConfig from a mapping with sections system, nets, certificate, train,
    prior, export (all optional).  Errors name ``where`` and the field."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{where}: unknown top-level section(s) {unknown}; allowed {sorted(_SECTIONS)}")
    sysd = dict(data.get("system") or {})
    name = sysd.pop("name", "platoon")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: system.name must be a string")
    kw = {k: from_mapping(cls, (sysd if k == "system" else data.get(k)) or {}, f"{where}: {k}")
          for k, cls in _SECTIONS.items()}
    gf, q = kw["certificate"].goal_factor, getattr(kw["system"], "n_followers", None)
    if isinstance(gf, list) and q is not None and len(gf) != q:
        raise ConfigError(f"{where}: certificate.goal_factor has {len(gf)} entries, "
                          f"system.n_followers is {q} (one factor per follower, or one number)")
    _check_modal(kw["nets"], kw["certificate"], kw["prior"], where)
    return CertifyConfig(system_name=name, **kw)


def _check_modal(nets: NetsConfig, cert: CertificateConfig, prior: "PriorConfig", where: str) -> None:
    """The modal prior and modal coordinates need one V component per state
    dimension with one abs R row each (platoon: 2), on the state (not the
    neighbourhood); say so at load time, naming the fields."""
    users = [f for f, on in (("prior.kind: modal", prior.lyapunov and prior.kind == "modal"),
                             ("certificate.coordinates: modal", cert.coordinates == "modal")) if on]
    if not users:
        return
    n = 2  # the platoon state (s, v); the robot team has its own certificate code
    bad = []
    if nets.V_components != n:
        bad.append(f"nets.V_components is {nets.V_components}, needs {n}")
    if nets.V_quad_rank != nets.V_components:
        bad.append(f"nets.V_quad_rank is {nets.V_quad_rank}, needs {nets.V_components} (one row per component)")
    if nets.V_quad != "abs":
        bad.append(f"nets.V_quad is {nets.V_quad!r}, needs 'abs'")
    if nets.V_input != "state":
        bad.append(f"nets.V_input is {nets.V_input!r}, needs 'state'")
    if bad:
        raise ConfigError(f"{where}: {' and '.join(users)} need a modal vector V: " + "; ".join(bad))


def load_certify_config(path: Union[str, Path]) -> CertifyConfig:
    return certify_config_from_mapping(load_yaml(path), Path(path).name)


def certify_config_to_mapping(cfg: CertifyConfig) -> dict:
    out = {k: dataclasses.asdict(getattr(cfg, k)) for k in _SECTIONS}
    out["system"] = {"name": cfg.system_name, **out["system"]}
    return out


def config_fingerprint(cfg: CertifyConfig) -> str:
    """sha1 of the run configuration (system, nets, certificate, train, prior
    sections; train.time_budget / max_rounds / final_* excluded so that a run can
    be resumed with a larger budget)."""
    import hashlib
    import json

    m = certify_config_to_mapping(cfg)
    tr = dict(m.get("train", {}))
    for k in ("time_budget", "max_rounds", "final_timeout", "final_budget", "progress"):
        tr.pop(k, None)
    m["train"] = tr
    m.pop("export", None)
    return hashlib.sha1(json.dumps(m, sort_keys=True, default=str).encode()).hexdigest()[:16]


# -- nets -----------------------------------------------------------------------------
def build_certificate_nets(system, cfg: CertifyConfig) -> CertificateNets:
    """Nets for ``system``; non-cooperative (train.cooperative = false): Lambda and
    Upsilon diagonal (no edges, so off-diagonals are exactly 0 and not trained)."""
    nets = build_platoon_nets(system, cfg.nets) if cfg.system_name == "platoon" else build_nets(system, cfg.nets)
    if not cfg.train.cooperative:
        n = cfg.nets
        nets.Lambda = CouplingMatrix(system.q * nets.m, [], system.dt, diag_hi=n.lambda_diag_hi,
                                     diag_init=n.lambda_diag_init, offdiag_init=n.lambda_offdiag_init)
        nets.Upsilon = CouplingMatrix(system.q, [], system.dt, diag_hi=n.upsilon_diag_hi,
                                      diag_init=n.upsilon_diag_init, offdiag_init=n.upsilon_offdiag_init)
    return nets


# -- the certificate object ------------------------------------------------------------------
@dataclass
class Certificate:
    system: object
    nets: CertificateNets
    config: CertifyConfig
    report: dict
    path: Optional[Path] = None

    @property
    def all_unsat(self) -> bool:
        return bool(self.report.get("all_unsat"))

    @property
    def ok(self) -> bool:
        return bool(self.report.get("ok"))

    def conditions(self, live: bool = False) -> List[Condition]:
        return build_conditions(self.system, self.nets, self.config.certificate, live=live)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, float) and not np.isfinite(v):
        return None if np.isnan(v) else (1e308 if v > 0 else -1e308)
    return v


def side_checks(system, nets, cert: CertificateConfig) -> dict:
    """(S1)-(S3) on the frozen coefficients plus (S4) (docs/theory.md)."""
    conds = build_conditions(system, nets, cert, live=False)
    C = conds[0].module.coeffs.get() if conds else None
    L, U, d = nets.Lambda.numpy(), nets.Upsilon.numpy(), nets.delta.numpy()
    b = C["b"] if C is not None else cert.beta * np.linalg.solve(-L, d)
    c = C["c"] if C is not None else np.linalg.solve(-L, d)
    edges = coupling_edges(system) if nets.Upsilon.edges else []
    lam_edges = component_edges(system, nets.m) if nets.Lambda.edges else []
    out = check_all(L, U, d, b, system.dt, edges=edges, c_hat=c, lambda_edges=lam_edges)
    out["domains"] = check_domains(system)
    out["ok"] = bool(out["ok"] and out["domains"]["ok"])
    m = cert.margins.goal
    try:
        out["steps_to_goal"] = steps_to_goal(L, d, b, system.dt, m, c_hat=c) if m > 0 else None
    except ValueError:
        out["steps_to_goal"] = None
    out["coefficients"] = {"Lambda": L, "Upsilon": U, "delta": d, "b": b, "c": c}
    return _jsonable(out)


# -- certify -------------------------------------------------------------------------------
def certify(system, config: CertifyConfig, out: Optional[Union[str, Path]] = None,
            nets: Optional[CertificateNets] = None, log: Optional[Callable[[str], None]] = None,
            verify_config=None) -> Certificate:
    """Train (CEGIS) and verify a certificate for ``system``; write it to ``out``
    (if given; re-running with the same ``out`` resumes training from its last
    checkpoint).  The final verdicts come from verify() on the frozen modules
    (live=False): every query without a proof of the identical function is run
    again with train.final_timeout."""
    t0 = time.monotonic()
    log = log or (lambda s: None)
    cfg = config
    torch.manual_seed(cfg.train.seed)
    if nets is None:
        nets = build_certificate_nets(system, cfg)
        if cfg.prior.lyapunov and cfg.prior.kind == "modal":
            apply_modal_prior(system, nets, cfg.prior.modal_slack, cfg.prior.modal_delta_floor, cfg.prior.phi_scale)
        elif cfg.prior.lyapunov:
            apply_lyapunov_prior(system, nets, cfg.prior.V_scale, cfg.prior.phi_scale, cfg.prior.marginal_scale)
    if cfg.certificate.levels == "fixed" and cfg.certificate.level_values is None:
        # "fixed" levels: b from the prior by the "init" rule, then constant while the
        # networks train (written to config.yaml, so the certificate reloads with them)
        from .certificate.levels import init_rule_levels
        b0 = init_rule_levels(system, nets, nets.Lambda.numpy(), nets.delta.numpy(), cfg.certificate.init_factor,
                              cfg.certificate.init_grid)
        cfg = dataclasses.replace(cfg, certificate=dataclasses.replace(
            cfg.certificate, level_values=[float(v) for v in b0]))
    outp = Path(out) if out is not None else None
    if outp is not None:
        outp.mkdir(parents=True, exist_ok=True)
    cg = Cegis(system, nets, cfg.certificate, cfg.train, outp, verify_config=verify_config, log=log)
    cg.fingerprint = config_fingerprint(cfg)
    res = cg.run(resume=True)
    t1 = time.monotonic()
    final = cg.verify_all(cfg.train.final_timeout, deadline=t1 + cfg.train.final_budget, allow_attack=False)
    t2 = time.monotonic()
    checks = side_checks(system, nets, cfg.certificate)
    all_unsat = all(r.verdict == "unsat" for r in final.values())
    report = {
        "version": REPORT_VERSION,
        "ok": bool(all_unsat and checks["ok"]),
        "all_unsat": bool(all_unsat),
        "cooperative": bool(cfg.train.cooperative),
        "seed": int(cfg.train.seed),
        "rounds": int(res.rounds),
        "resumed_from_round": res.resumed_from,
        "queries": [_query_entry(r) for r in final.values()],
        "checks": checks,
        "history": _jsonable(res.history),
        "times": {"train_s": res.train_seconds, "cegis_verify_s": res.verify_seconds,
                  "cegis_s": t1 - t0, "final_verify_s": t2 - t1},
    }
    cert = Certificate(system, nets, cfg, report, outp)
    if outp is not None:
        write_certificate(cert, outp, log=log)
    report["times"]["total_s"] = time.monotonic() - t0
    if outp is not None:
        _write_report(cert, outp)
    return cert


def _query_entry(r: QueryRecord) -> dict:
    return {"name": r.name, "agent": r.agent + 1, "condition": r.kind, "verdict": r.verdict,
            "seconds": float(r.seconds), "boxes": int(r.boxes), "certified_fraction": float(r.certified_fraction),
            "source": r.source, "round": int(r.round), "message": r.message}


# -- writing / reading ----------------------------------------------------------------------
def write_certificate(cert: Certificate, out: Union[str, Path], log: Optional[Callable[[str], None]] = None) -> None:
    """config.yaml, weights, ONNX + VNN-LIB + instances.csv (if export.onnx),
    report.json and summary.md under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    full = _jsonable(certify_config_to_mapping(cert.config))
    for fname, keys in (("config.yaml", SETUP_SECTIONS), ("train.yaml", RUN_SECTIONS)):
        with open(out / fname, "w", encoding="utf-8") as fh:
            yaml.safe_dump({k: full[k] for k in keys}, fh, sort_keys=False)
    torch.save(cert.nets.state_dict(), out / "nets.pt")
    ex = cert.config.export
    if ex.onnx:
        from .spec.onnx_export import export_onnx
        from .spec.vnnlib import write_vnnlib

        (out / "onnx").mkdir(exist_ok=True)
        (out / "vnnlib").mkdir(exist_ok=True)
        rows = []
        by_name = {q["name"]: q for q in cert.report.get("queries", [])}
        for c in cert.conditions(live=False):
            onnx_rel, vnn_rel = f"onnx/{c.name}.onnx", f"vnnlib/{c.name}.vnnlib"
            export_onnx(c.module, c.n_in, out / onnx_rel)
            write_vnnlib(condition_spec(c), out / vnn_rel,
                         comment=f"{c.name}: agent {c.agent + 1}, {c.kind}; inputs {', '.join(c.input_names)}; "
                                 f"holds iff every output > 0")
            rows.append(f"{onnx_rel},{vnn_rel},{ex.instance_timeout:g}")
            if c.name in by_name:
                by_name[c.name]["onnx"], by_name[c.name]["vnnlib"] = onnx_rel, vnn_rel
        (out / "instances.csv").write_text("\n".join(rows) + "\n")
        if ex.reverify_onnx:
            cert.report["onnx_reverify"] = reverify_from_files(out, ex.instance_timeout)
    cert.report.setdefault("times", {})["export_s"] = time.monotonic() - t0
    _write_report(cert, out)


def reverify_from_files(out: Path, timeout: float) -> dict:
    """Verify every instances.csv row again from the files (ONNX import + VNN-LIB parse)."""
    from .spec.vnnlib import read_vnnlib
    from .verify.api import verify

    res = {}
    for line in (Path(out) / "instances.csv").read_text().splitlines():
        if not line.strip():
            continue
        onnx_rel, vnn_rel, _ = line.split(",")
        r = verify(str(Path(out) / onnx_rel), read_vnnlib(Path(out) / vnn_rel), timeout=timeout)
        res[Path(onnx_rel).stem] = {"verdict": r.verdict, "seconds": float(r.time_s), "boxes": int(r.boxes)}
    return res


def _write_report(cert: Certificate, out: Path) -> None:
    with open(out / "report.json", "w", encoding="utf-8") as fh:
        json.dump(_jsonable(cert.report), fh, indent=2)
    (out / "summary.md").write_text(summary_markdown(cert.report))


def summary_markdown(report: dict) -> str:
    q = report.get("queries", [])
    n_ok = sum(r["verdict"] == "unsat" for r in q)
    ch = report.get("checks", {})
    lines = ["# Certificate summary", "",
             f"* result: **{'CERTIFIED' if report.get('ok') else 'NOT certified'}** "
             f"({n_ok}/{len(q)} queries unsat; side conditions {'pass' if ch.get('ok') else 'FAIL'})",
             f"* cooperative couplings: {report.get('cooperative')}; seed {report.get('seed')}; "
             f"CEGIS rounds {report.get('rounds')}",
             f"* times [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in report.get("times", {}).items()), "",
             "| query | agent | condition | verdict | seconds | boxes | certified fraction | source |",
             "|---|---|---|---|---|---|---|---|"]
    for r in q:
        lines.append(f"| {r['name']} | {r['agent']} | {r['condition']} | {r['verdict']} | {r['seconds']:.2f} | "
                     f"{r['boxes']} | {r['certified_fraction']:.4f} | {r['source']} |")
    if ch:
        lines += ["", "Side conditions (docs/theory.md (S1)-(S4)): "
                  f"Lambda {'ok' if ch['Lambda']['ok'] else 'FAIL'}, Upsilon {'ok' if ch['Upsilon']['ok'] else 'FAIL'}, "
                  f"levels {'ok' if ch['levels']['ok'] else 'FAIL'}, domains {'ok' if ch['domains']['ok'] else 'FAIL'}"]
        co = ch.get("coefficients", {})
        for k in ("Lambda", "Upsilon", "delta", "b", "c"):
            if k in co:
                lines.append(f"* {k} = {np.round(np.asarray(co[k], dtype=float), 5).tolist()}")
    if "onnx_reverify" in report:
        rv = report["onnx_reverify"]
        lines += ["", f"Re-verified from ONNX/VNN-LIB files: "
                  f"{sum(v['verdict'] == 'unsat' for v in rv.values())}/{len(rv)} unsat"]
    if "simulation" in report:
        lines += ["", "## Simulation", "", str(report["simulation"].get("table_md", ""))]
    return "\n".join(lines) + "\n"


def load_certificate(path: Union[str, Path]) -> Certificate:
    """Read a certificate directory back (config, weights, report)."""
    path = Path(path)
    for need in ("config.yaml", "train.yaml", "nets.pt", "report.json"):
        if not (path / need).is_file():
            raise FileNotFoundError(f"{path}: not a certificate directory (missing {need})")
    data = {**load_yaml(path / "config.yaml"), **load_yaml(path / "train.yaml")}
    cfg = certify_config_from_mapping(data, str(path))
    system = make(cfg.system_name, config=cfg.system)
    nets = build_certificate_nets(system, cfg)
    nets.load_state_dict(torch.load(path / "nets.pt", weights_only=True))
    report = json.loads((path / "report.json").read_text())
    return Certificate(system, nets, cfg, report, path)
