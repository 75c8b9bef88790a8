"""Certified learning for the platoon (issue 15): train on top of the modal prior
until every query is proven, and show that the learned weights decide verdicts.

The problem (configs/train_platoon_learned.yaml): the demo's platoon with the
leader's speed band widened to 13-17 m/s.  The modal design (the prior) then
proves 20 of 21 queries; its goal parallelogram of follower 3 leaves the goal box,
so goal_3 is refuted.  CEGIS trains every policy residual, every V's network
part phi and every barrier MLP on top of the prior (R, Lambda, delta and the
levels b stay at the design; see the config's header).

Functions:
  run_learned(out, ...)         certify() + the zeroed-weights verification, one JSON report

The generic parts live in corwa_crown.certificate.ablation (re-exported here):
zero_learned_parts (last layers zeroed: pi = clipped linear law, h = headway prior,
phi = 0, i.e. the prior), verify_from_onnx, learned_magnitudes.

Because R, Lambda, delta and b are fixed, zeroing the learned parts of the *final*
certificate gives the functions of round 0 (the prior), except the barrier-invariance
queries, which read the trained Upsilon: the ablation and the round-0 table agree on
every other query.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Iterable, Optional, Union

from ...certificate.ablation import (confirmed_refutations, learned_magnitudes, verify_from_onnx,  # noqa: F401
                                     zero_learned_parts)

CONFIG_NAME = "train_platoon_learned.yaml"


def default_config_path() -> Path:
    return Path(__file__).resolve().parents[3] / "configs" / CONFIG_NAME


def run_learned(out: Union[str, Path], config_path: Optional[Union[str, Path]] = None,
                ablation_timeout: float = 600.0, ablation_names: Optional[Iterable[str]] = None,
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
    # the final pass's box budget and search settings decide the zeroed verdicts (the same
    # on a quiet or a busy machine); ablation_timeout is the wall-clock safety cap
    zeroed = verify_from_onnx(system, zero_learned_parts(cert.nets), cert.config.certificate, out / "zeroed",
                              ablation_timeout, ablation_names, log=lambda s: log("zeroed " + s),
                              max_boxes=cfg.train.final_max_boxes, bab=cfg.train.bab)
    t2 = time.monotonic()
    refuted = confirmed_refutations(zeroed)
    report = {
        "config": str(config_path or default_config_path()) if config is None else "(given CertifyConfig)",
        "ok": bool(cert.ok), "all_unsat": bool(cert.all_unsat),
        "final": final, "final_queries": cert.report["queries"], "rounds": cert.report["rounds"],
        "history": cert.report["history"], "checks_ok": bool(cert.report["checks"]["ok"]),
        "zeroed": zeroed, "zeroed_refuted_confirmed_by_onnxruntime": refuted,
        "learned_weights_decide": bool(cert.all_unsat and refuted),
        "learned": learned_magnitudes(system, cert.nets),
        "zeroed_wall_clock_caps_hit": sorted(k for k, v in zeroed.items() if v.get("stopped_by") == "wall_cap"),
        "times": {"certify_s": t1 - t0, "zeroed_verify_s": t2 - t1, **cert.report.get("times", {})},
        "note": "zeroed = every learned network part's last layer set to 0 (the prior); with R, Lambda, "
                "delta and b fixed by the config this is also the round-0 certificate",
    }
    (out / "learned_report.json").write_text(json.dumps(report, indent=2, default=float))
    return report
