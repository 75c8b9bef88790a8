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
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
import yaml

from .certificate.checks import check_all, check_domains, steps_to_goal
from .certificate.conditions import CertificateConfig, Condition, build_conditions, condition_spec
from .nets.coupling import CouplingMatrix
from .nets.factory import CertificateNets, NetsConfig, build_nets, component_edges, coupling_edges
from .report import jsonable as _jsonable, write_report
from .systems.configio import ConfigError, from_mapping, load_yaml
from .systems.registry import config_class, factory_path, load_entry_point, name_for_config, resolve
from .train.cegis import Cegis, QueryRecord
from .train.config import TrainConfig
from .train.priors import apply_lyapunov_prior, apply_modal_prior, modal_design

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
    """One run: the system (by registered name or "module:factory" entry point, and its
    config: the factory's ``config_class`` instance, or a mapping of keyword fields when
    the factory declares none), nets, certificate, training, prior and export settings."""

    system: Any = None
    nets: NetsConfig = field(default_factory=NetsConfig)
    certificate: CertificateConfig = field(default_factory=CertificateConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    system_name: Optional[str] = None
    system_factory: Optional[str] = None

    def __post_init__(self) -> None:
        if self.system_name is None and self.system_factory is None and dataclasses.is_dataclass(self.system):
            self.system_name = name_for_config(self.system)
        if self.system is None and (self.system_name or self.system_factory):
            cls = config_class(self.factory())
            self.system = cls() if cls is not None else {}
        cls = getattr(self.factory(), "nets_config_class", None) if (self.system_name or self.system_factory) else None
        if cls is not None and not isinstance(self.nets, cls):
            self.nets = cls(**dataclasses.asdict(self.nets))

    def factory(self) -> Callable:
        """The system factory: the entry point if given, else the registered name."""
        if self.system_factory:
            try:
                f = load_entry_point(self.system_factory)
            except ValueError as e:
                raise ConfigError(f"system.factory: {e}") from None
            if not callable(f):
                raise ConfigError(f"system.factory {self.system_factory!r} is not callable")
            return f
        if not self.system_name:
            raise ConfigError("system: give 'name' (a registered system) or 'factory' ('package.module:factory')")
        try:
            return resolve(self.system_name)
        except KeyError as e:
            raise ConfigError(f"system.name: {e.args[0]}") from None

    def build_system(self):
        """The system this config describes (factory(config=...) or factory(**fields))."""
        f = self.factory()
        if config_class(f) is not None:
            return f(config=self.system)
        return f(**dict(self.system or {}))


_SECTIONS = {"nets": NetsConfig, "certificate": CertificateConfig,
             "train": TrainConfig, "prior": PriorConfig, "export": ExportConfig}


def certify_config_from_mapping(data: dict, where: str = "config", system_factory: Optional[str] = None,
                                validate: bool = True) -> CertifyConfig:
    """CertifyConfig from a mapping with sections system, nets, certificate, train,
    prior, export (all optional but ``system.name`` or ``system.factory``, or the
    ``system_factory`` argument, which wins).  The system section maps onto the
    factory's config class.  With ``validate`` the system is built once and the prior
    checked against it, so a prior that cannot apply fails here.  Errors name
    ``where`` and the field."""
    unknown = sorted(set(data) - set(_SECTIONS) - {"system"})
    if unknown:
        raise ConfigError(f"{where}: unknown top-level section(s) {unknown}; allowed {sorted(set(_SECTIONS) | {'system'})}")
    sysd = dict(data.get("system") or {})
    name = sysd.pop("name", None)
    fac = system_factory or sysd.pop("factory", None)
    sysd.pop("factory", None)
    for key, v in (("name", name), ("factory", fac)):
        if v is not None and not isinstance(v, str):
            raise ConfigError(f"{where}: system.{key} must be a string")
    try:
        factory = CertifyConfig(system={}, system_name=name, system_factory=fac).factory()
    except (ConfigError, ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from None
    cls = config_class(factory)
    system_cfg = from_mapping(cls, sysd, f"{where}: system") if cls is not None else sysd
    sections = dict(_SECTIONS)
    sections["nets"] = getattr(factory, "nets_config_class", None) or NetsConfig
    kw = {k: from_mapping(c, data.get(k) or {}, f"{where}: {k}") for k, c in sections.items()}
    cfg = CertifyConfig(system=system_cfg, system_name=name, system_factory=fac, **kw)
    if validate:
        validate_config(cfg, where)
    return cfg


def validate_config(cfg: CertifyConfig, where: str = "config", system=None) -> None:
    """Checks that need the system: one goal factor per agent, and a prior / coordinate
    choice that can apply (the modal design needs real, distinct, contracting modes and
    one V component per state dimension).  Raises ConfigError naming the field."""
    if system is None:
        try:
            system = cfg.build_system()
        except ConfigError:
            raise
        except (TypeError, ValueError, KeyError) as e:
            raise ConfigError(f"{where}: system: cannot build the system ({type(e).__name__}: {e})") from None
    gf = cfg.certificate.goal_factor
    if isinstance(gf, list) and len(gf) != system.q:
        raise ConfigError(f"{where}: certificate.goal_factor has {len(gf)} entries, the system has "
                          f"{system.q} agents (one factor per agent, or one number)")
    _check_modal(cfg.nets, cfg.certificate, cfg.prior, where, system)


def _check_modal(nets: NetsConfig, cert: CertificateConfig, prior: "PriorConfig", where: str, system) -> None:
    """The modal prior and modal coordinates need one V component per state
    dimension with one abs R row each, on the state (not the neighbourhood), and a
    closed loop with real, distinct modes in (0, 1); say so at load time, naming the fields."""
    users = [f for f, on in (("prior.kind: modal", prior.lyapunov and prior.kind == "modal"),
                             ("certificate.coordinates: modal", cert.coordinates == "modal")) if on]
    if not users:
        return
    n = int(system.state_dim)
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
    if prior.lyapunov and prior.kind == "modal":
        try:
            modal_design(system, prior.modal_slack, prior.modal_delta_floor)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise ConfigError(f"{where}: prior.kind: modal cannot apply to this closed loop: {e}") from None


def load_certify_config(path: Union[str, Path], system_factory: Optional[str] = None,
                        overrides: Sequence[str] = ()) -> CertifyConfig:
    """CertifyConfig from a YAML file (see certify_config_from_mapping); ``system_factory``
    ("package.module:factory") overrides the file's system.name / system.factory;
    ``overrides``: "section.key=VALUE" strings applied to the file's mapping first
    (:func:`apply_overrides`)."""
    data = apply_overrides(load_yaml(path), overrides)
    return certify_config_from_mapping(data, Path(path).name, system_factory=system_factory)


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Copy of the config mapping ``data`` with each "a.b.c=VALUE" set (VALUE read as
    YAML: ``nets.act=relu``, ``train.seed=3``, ``nets.hidden=[16,16]``).  Missing
    intermediate sections are created; unknown keys are reported when the config is
    built, like keys in the file.  ConfigError names the bad override."""
    import copy

    out = copy.deepcopy(data)
    for item in overrides:
        key, sep, raw = str(item).partition("=")
        path = [k for k in key.strip().split(".")]
        if not sep or not all(path):
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {key}: value {raw!r} is not YAML ({e})") from None
        node = out
        for k in path[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {key}: {k} is not a section")
        node[path[-1]] = value
    return out


def system_fields(cfg: CertifyConfig, system=None) -> dict:
    """The system's parameters as plain data: its config dataclass, a mapping of
    factory fields, or (neither given) the built system's ``cfg`` dataclass."""
    sc = cfg.system
    if dataclasses.is_dataclass(sc):
        return dataclasses.asdict(sc)
    if sc:
        return dict(sc)
    own = getattr(system, "cfg", None)
    return dataclasses.asdict(own) if dataclasses.is_dataclass(own) else {}


def certify_config_to_mapping(cfg: CertifyConfig, system=None) -> dict:
    """Plain data for config.yaml: the system section records its name, the factory
    that rebuilds it ("module:attribute", where one can be found) and every field."""
    out = {k: dataclasses.asdict(getattr(cfg, k)) for k in _SECTIONS}
    fac = cfg.system_factory
    if fac is None:
        try:
            fac = factory_path(cfg.factory()) if (cfg.system_name or cfg.system_factory) else None
        except (ConfigError, ValueError):
            fac = None
    head = {"name": cfg.system_name} if cfg.system_name else {}
    if fac:
        head["factory"] = fac
    out["system"] = {**head, **system_fields(cfg, system)}
    return {"system": out["system"], **{k: out[k] for k in _SECTIONS}}


def config_fingerprint(cfg: CertifyConfig) -> str:
    """sha1 of the run configuration (system, nets, certificate, train, prior
    sections; train.time_budget / max_rounds / final_* excluded so that a run can
    be resumed with a larger budget, and the executor settings train.workers /
    backend / address, which change where the verifier runs, never a result)."""
    import hashlib
    import json

    from .verify.executor_options import FIELDS as EXECUTOR_FIELDS

    m = certify_config_to_mapping(cfg)
    tr = dict(m.get("train", {}))
    for k in ("time_budget", "max_rounds", "final_timeout", "final_budget", "final_max_boxes", "progress",
              *EXECUTOR_FIELDS):
        tr.pop(k, None)
    m["train"] = tr
    m.pop("export", None)
    return hashlib.sha1(json.dumps(m, sort_keys=True, default=str).encode()).hexdigest()[:16]


def apply_executor_flags(cfg: CertifyConfig, args) -> CertifyConfig:
    """``cfg`` with the --workers / --backend / --address flags of ``args`` (an argparse
    namespace, see verify.executor_options.add_executor_arguments) merged into its train
    section; a flag left out keeps the config's value.  SettingsError (a ValueError) for
    bad combinations."""
    from .verify.executor_options import settings_from_args

    st = settings_from_args(args, cfg.train.executor_settings())
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **st.describe()))


# -- nets -----------------------------------------------------------------------------
def build_certificate_nets(system, cfg: CertifyConfig) -> CertificateNets:
    """Nets for ``system``: ``system.build_nets(cfg.nets)`` if the system defines it,
    else the generic builder with the system's optional per-agent priors
    ``barrier_prior(i)`` and ``policy_prior(i)`` (torch modules on y_i); non-cooperative (train.cooperative = false): Lambda and
    Upsilon diagonal (no edges, so off-diagonals are exactly 0 and not trained)."""
    own = getattr(system, "build_nets", None)
    if callable(own):
        nets = own(cfg.nets)
    else:  # per-agent priors the system offers (system.barrier_prior(i), system.policy_prior(i))
        nets = build_nets(system, cfg.nets, barrier_prior=getattr(system, "barrier_prior", None),
                          policy_prior=getattr(system, "policy_prior", None))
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
def initial_nets(system, cfg: CertifyConfig, seed: Optional[int] = None) -> CertificateNets:
    """The nets certify() starts from (round 0): built with torch seeded by
    ``seed`` (default train.seed), then the configured Lyapunov prior (modal or eigen)
    applied."""
    torch.manual_seed(cfg.train.seed if seed is None else int(seed))
    nets = build_certificate_nets(system, cfg)
    if cfg.prior.lyapunov and cfg.prior.kind == "modal":
        apply_modal_prior(system, nets, cfg.prior.modal_slack, cfg.prior.modal_delta_floor, cfg.prior.phi_scale)
    elif cfg.prior.lyapunov:
        apply_lyapunov_prior(system, nets, cfg.prior.V_scale, cfg.prior.phi_scale, cfg.prior.marginal_scale)
    return nets


def with_fixed_levels(system, nets: CertificateNets, cfg: CertifyConfig) -> CertifyConfig:
    """``cfg`` with certificate.level_values filled in when certificate.levels is "fixed"
    and none are given: b from ``nets`` (the prior) by the "init" rule, then constant
    while the networks train (written to config.yaml, so the certificate reloads with
    them).  Otherwise ``cfg`` unchanged."""
    if cfg.certificate.levels != "fixed" or cfg.certificate.level_values is not None:
        return cfg
    from .certificate.levels import init_rule_levels
    b0 = init_rule_levels(system, nets, nets.Lambda.numpy(), nets.delta.numpy(), cfg.certificate.init_factor,
                          cfg.certificate.init_grid)
    return dataclasses.replace(cfg, certificate=dataclasses.replace(
        cfg.certificate, level_values=[float(v) for v in b0]))


def certify(system, config: CertifyConfig, out: Optional[Union[str, Path]] = None,
            nets: Optional[CertificateNets] = None, log: Optional[Callable[[str], None]] = None,
            verify_config=None, executor=None) -> Certificate:
    """Train (CEGIS) and verify a certificate for ``system``; write it to ``out``
    (if given; re-running with the same ``out`` resumes training from its last
    checkpoint).  The final verdicts come from verify() on the frozen modules
    (live=False): every query without a proof of the identical function is run
    again with train.final_timeout.

    executor (corwa_crown.verify.executor): the verifier calls of the rounds and the
    final pass fan out over its workers (the caller keeps it open and closes it);
    None: the one train.workers / backend / address ask for, made and closed here
    (none at all for the default, workers 1 and backend process: this process).
    Verdicts, box counts and trained nets are the same either way."""
    own = None
    if executor is None:
        executor = own = config.train.executor_settings().make()
    try:
        return _certify(system, config, out, nets, log, verify_config, executor)
    finally:
        if own is not None:
            own.close()


def _certify(system, config: CertifyConfig, out, nets, log, verify_config, executor) -> Certificate:
    t0 = time.monotonic()
    log = log or (lambda s: None)
    cfg = config
    torch.manual_seed(cfg.train.seed)
    if nets is None:
        nets = initial_nets(system, cfg)
    cfg = with_fixed_levels(system, nets, cfg)
    outp = Path(out) if out is not None else None
    if outp is not None:
        outp.mkdir(parents=True, exist_ok=True)
    cg = Cegis(system, nets, cfg.certificate, cfg.train, outp, verify_config=verify_config, log=log,
               executor=executor)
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
        "budgets": {"verify_max_boxes": cfg.train.verify_max_boxes, "final_max_boxes": cfg.train.final_max_boxes,
                    "deterministic": cfg.train.verify_max_boxes is not None and cfg.train.final_max_boxes is not None,
                    "wall_clock_caps_hit": sorted(set(cg.wall_caps))},
        "times": {"train_s": res.train_seconds, "cegis_verify_s": res.verify_seconds,
                  "cegis_s": t1 - t0, "final_verify_s": t2 - t1},
        # where the verifier calls ran (times depend on it, verdicts do not)
        "executor": executor.describe() if executor is not None else {"backend": "in-process", "workers": 1},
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
    full = _jsonable(certify_config_to_mapping(cert.config, cert.system))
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
    write_report(out, cert.report, summary_markdown(cert.report))


def _budget_line(b: dict) -> str:
    if not b:
        return "* verification budget: not recorded"
    caps = b.get("wall_clock_caps_hit") or []
    if b.get("deterministic"):
        head = (f"* verification budget: {b.get('verify_max_boxes')} boxes per query in the rounds, "
                f"{b.get('final_max_boxes')} in the final pass (verdicts do not depend on machine load)")
    else:
        head = "* verification budget: wall-clock timeouts only (verdicts may depend on machine load)"
    return head + (f"; wall-clock safety caps hit (verdicts of these depend on load): {', '.join(caps)}" if caps else "")


def summary_markdown(report: dict) -> str:
    q = report.get("queries", [])
    n_ok = sum(r["verdict"] == "unsat" for r in q)
    ch = report.get("checks", {})
    lines = ["# Certificate summary", "",
             f"* result: **{'CERTIFIED' if report.get('ok') else 'NOT certified'}** "
             f"({n_ok}/{len(q)} queries unsat; side conditions {'pass' if ch.get('ok') else 'FAIL'})",
             f"* cooperative couplings: {report.get('cooperative')}; seed {report.get('seed')}; "
             f"CEGIS rounds {report.get('rounds')}",
             f"* times [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in report.get("times", {}).items()),
             _budget_line(report.get("budgets") or {}), "",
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
        sim = report["simulation"]
        lines += ["", "## Simulation", "", str(sim.get("table_md", ""))]
        if sim.get("paper_table_md"):
            lines += ["", "### Beside the paper's Table 1", "", str(sim["paper_table_md"])]
    return "\n".join(lines) + "\n"


def load_certificate(path: Union[str, Path], system_factory: Optional[str] = None) -> Certificate:
    """Read a certificate directory back (config, weights, report).  The system is
    rebuilt from config.yaml's system section: its ``factory`` entry point if recorded
    (or ``system_factory``, which wins), else its registered ``name``."""
    path = Path(path)
    for need in ("config.yaml", "train.yaml", "nets.pt", "report.json"):
        if not (path / need).is_file():
            raise FileNotFoundError(f"{path}: not a certificate directory (missing {need})")
    data = {**load_yaml(path / "config.yaml"), **load_yaml(path / "train.yaml")}
    cfg = certify_config_from_mapping(data, str(path / "config.yaml"), system_factory=system_factory, validate=False)
    system = cfg.build_system()
    nets = build_certificate_nets(system, cfg)
    nets.load_state_dict(torch.load(path / "nets.pt", weights_only=True))
    report = json.loads((path / "report.json").read_text())
    return Certificate(system, nets, cfg, report, path)


def load_source(cert_dir: Union[str, Path], system_factory: Optional[str] = None):
    """A reuse source (:class:`corwa_crown.reuse.SourceCertificate`) from a certificate
    directory; errors name the file and the field."""
    from .reuse.source import source_from_certificate

    d = Path(cert_dir)
    return source_from_certificate(load_certificate(d, system_factory), d / "report.json")
