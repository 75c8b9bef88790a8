"""Certified learning for the platoon (issue 15): train on top of the modal prior
until every query is proven, and show that the learned weights decide verdicts.

The problem (configs/train_platoon_learned.yaml): the demo's platoon with the
leader's speed band widened to 13-17 m/s.  The modal design (the prior) then
proves 20 of 21 queries; its goal parallelogram of follower 3 leaves the goal box,
so goal_3 is refuted.  CEGIS trains every policy residual, every V's network
part phi and every barrier MLP on top of the prior (R, Lambda, delta and the
levels b stay at the design; see the config's header).

Functions:
  zero_learned_parts(nets)      copy with every learned network part switched off
                                (last layers zeroed: pi = clipped linear law, h = headway
                                prior, phi = 0), i.e. the prior: round 0 and the ablation
  verify_from_onnx(...)         export each query to ONNX + VNN-LIB and verify the files;
                                a ``sat`` is re-evaluated with onnxruntime
  learned_magnitudes(...)       how far the learned parts move pi, V, h (sampled maxima)
  run_learned(out, ...)         certify() + the zeroed-weights verification, one JSON report

Because R, Lambda, delta and b are fixed, zeroing the learned parts of the *final*
certificate gives exactly the functions of round 0 (the prior): the ablation and the
round-0 table are the same verification.
"""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path
from typing import Callable, Dict, Iterable, Optional, Union

import numpy as np
import torch

CONFIG_NAME = "train_platoon_learned.yaml"


def default_config_path() -> Path:
    return Path(__file__).resolve().parents[3] / "configs" / CONFIG_NAME


@torch.no_grad()
def zero_learned_parts(nets):
    """Deep copy of ``nets`` with every trained network part's output identically 0:
    the last layer (weights and bias) of each policy residual pi_i.net and barrier
    MLP h_i.net, and the last layer of each V_i.phi.  The designed parts (modal rows
    R, Lambda, Upsilon, delta, the priors inside pi and h) are kept."""
    z = copy.deepcopy(nets)
    for i in range(z.q):
        for lin in (z.pi[i].net.body[-1], z.h[i].net.body[-1], z.V[i].phi.body[-1]):
            lin.weight.zero_()
            if lin.bias is not None:
                lin.bias.zero_()
    return z


@torch.no_grad()
def learned_magnitudes(system, nets, n: int = 20000, seed: int = 0) -> dict:
    """Per agent (1-based keys), maxima over n uniform samples (sampled, not bounds):
    max |pi_i - clip(nominal_i)| on X_I,i x W_I,i [m/s^2], max |phi_i|_1 on X_I,i and on X_i
    (V units), max |h_i - h_i(zeroed)| on X_i x W_i, and the largest weight of each last layer."""
    from ...systems.base import Box

    g = torch.Generator().manual_seed(seed)
    zero = zero_learned_parts(nets)
    out = {}
    for i in range(system.q):
        yi = Box.product([system.initial_box(i), system.initial_observation_box(i)]).sample(n, g)
        yo = Box.product([system.operating_box(i), system.observation_box(i)]).sample(n, g)
        dpi = (nets.pi[i](yi) - zero.pi[i](yi)).abs().max()
        V, V0 = nets.V[i], zero.V[i]
        out[str(i + 1)] = {
            "max_abs_pi_minus_nominal_on_initial": float(dpi),
            "max_abs_pi_minus_nominal_on_operating": float((nets.pi[i](yo) - zero.pi[i](yo)).abs().max()),
            "max_phi_on_initial": float((V(yi[:, :2]) - V0(yi[:, :2])).sum(dim=1).max()),
            "max_phi_on_operating": float((V(yo[:, :2]) - V0(yo[:, :2])).sum(dim=1).max()),
            "max_abs_h_net_on_operating": float((nets.h[i](yo) - zero.h[i](yo)).abs().max()),
            "last_layer_max_abs": {"pi": float(nets.pi[i].net.body[-1].weight.abs().max()),
                                   "phi": float(V.phi.body[-1].weight.abs().max()),
                                   "h": float(nets.h[i].net.body[-1].weight.abs().max())},
            "sampled": True,
        }
    return out


def verify_from_onnx(system, nets, cert_cfg, out: Union[str, Path], timeout: float,
                     names: Optional[Iterable[str]] = None, log: Optional[Callable[[str], None]] = None) -> Dict[str, dict]:
    """Export every (or each named) frozen query of (system, nets) to out/onnx, out/vnnlib
    and verify the files (``verify(path, spec)``: a ``sat`` needs onnxruntime to
    reproduce the violation).  Each counterexample is evaluated once more with
    onnxruntime here and recorded with its outputs.  Returns name -> {verdict, seconds,
    boxes, certified_fraction, counterexample: {x, y_onnxruntime, confirmed} or None}."""
    from ...certificate.conditions import build_conditions, condition_spec
    from ...spec.onnx_export import export_onnx
    from ...spec.ort import run_onnx
    from ...spec.vnnlib import write_vnnlib
    from ...verify.api import verify

    log = log or (lambda s: None)
    out = Path(out)
    (out / "onnx").mkdir(parents=True, exist_ok=True)
    (out / "vnnlib").mkdir(parents=True, exist_ok=True)
    wanted = None if names is None else set(names)
    res: Dict[str, dict] = {}
    for c in build_conditions(system, nets, cert_cfg, live=False):
        if wanted is not None and c.name not in wanted:
            continue
        onnx_p, vnn_p = out / "onnx" / f"{c.name}.onnx", out / "vnnlib" / f"{c.name}.vnnlib"
        export_onnx(c.module, c.n_in, onnx_p)
        spec = condition_spec(c)
        write_vnnlib(spec, vnn_p, comment=f"{c.name}: holds iff every output > 0")
        t0 = time.monotonic()
        r = verify(str(onnx_p), spec, timeout=timeout)
        entry = {"verdict": r.verdict, "seconds": time.monotonic() - t0, "boxes": int(r.boxes),
                 "certified_fraction": float(r.certified_fraction), "counterexample": None,
                 "onnx": str(onnx_p), "vnnlib": str(vnn_p)}
        if r.counterexamples:
            x = np.asarray(r.counterexamples[0].x, dtype=np.float64)
            y = run_onnx(str(onnx_p), x[None, :].astype(np.float32))[0]
            entry["counterexample"] = {"x": x.tolist(), "inputs": list(c.input_names),
                                       "y_onnxruntime": np.asarray(y, dtype=np.float64).tolist(),
                                       "confirmed": bool(np.min(y) <= 0.0), "checked_by": r.counterexamples[0].checked_by}
        res[c.name] = entry
        log(f"{c.name}: {r.verdict} ({entry['seconds']:.1f} s, {entry['boxes']} boxes)")
    return res


def run_learned(out: Union[str, Path], config_path: Optional[Union[str, Path]] = None,
                ablation_timeout: float = 60.0, ablation_names: Optional[Iterable[str]] = None,
                log: Optional[Callable[[str], None]] = None, config=None) -> dict:
    """certify() the learned config into out/certificate, then verify the zeroed-weights
    copy (= round 0, the prior) from ONNX files into out/zeroed; writes and returns
    out/learned_report.json: final verdicts, zeroed verdicts with counterexamples,
    learned magnitudes, times.  ``config`` (a CertifyConfig) overrides config_path."""
    from ...certify import certify, load_certify_config
    from ...systems.registry import make

    log = log or (lambda s: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config if config is not None else load_certify_config(config_path or default_config_path())
    system = make(cfg.system_name, config=cfg.system)
    t0 = time.monotonic()
    cert = certify(system, cfg, out=out / "certificate", log=log)
    t1 = time.monotonic()
    final = {q["name"]: q["verdict"] for q in cert.report["queries"]}
    log(f"final: {sum(v == 'unsat' for v in final.values())}/{len(final)} unsat")
    zeroed = verify_from_onnx(system, zero_learned_parts(cert.nets), cert.config.certificate, out / "zeroed",
                              ablation_timeout, ablation_names, log=lambda s: log("zeroed " + s))
    t2 = time.monotonic()
    refuted = sorted(k for k, v in zeroed.items() if v["verdict"] == "sat" and v["counterexample"]
                     and v["counterexample"]["confirmed"])
    report = {
        "config": str(config_path or default_config_path()) if config is None else "(given CertifyConfig)",
        "ok": bool(cert.ok), "all_unsat": bool(cert.all_unsat),
        "final": final, "final_queries": cert.report["queries"], "rounds": cert.report["rounds"],
        "history": cert.report["history"], "checks_ok": bool(cert.report["checks"]["ok"]),
        "zeroed": zeroed, "zeroed_refuted_confirmed_by_onnxruntime": refuted,
        "learned_weights_decide": bool(cert.all_unsat and refuted),
        "learned": learned_magnitudes(system, cert.nets),
        "times": {"certify_s": t1 - t0, "zeroed_verify_s": t2 - t1, **cert.report.get("times", {})},
        "note": "zeroed = every learned network part's last layer set to 0 (the prior); with R, Lambda, "
                "delta and b fixed by the config this is also the round-0 certificate",
    }
    (out / "learned_report.json").write_text(json.dumps(report, indent=2, default=float))
    return report
