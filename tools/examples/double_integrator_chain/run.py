"""Certify a user-defined system from Python: three chained double integrators.

    python tools/examples/double_integrator_chain/run.py [--out DIR]

Registers the system, loads config.yaml, runs corwa_crown.certify (CEGIS + verification),
writes the certificate directory (ONNX + VNN-LIB queries, report.json, summary.md) and
simulates the certified controllers; exits 0 iff every query is unsat and every side
check passes.  Afterwards the CLI works on the directory too, with this folder on
PYTHONPATH (the certificate records the factory chain:chain_factory):

    PYTHONPATH=tools/examples/double_integrator_chain corwa simulate --cert-dir DIR --runs 20
    PYTHONPATH=tools/examples/double_integrator_chain corwa reuse DIR --agents 3 --out DIR/reuse
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # so that the recorded factory "chain:chain_factory" imports

import corwa_crown as cc  # noqa: E402
from corwa_crown.sim import closed_loop, policy_controller, reach_avoid_metrics  # noqa: E402
from chain import chain_factory  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="chain_certificate", help="certificate directory (default chain_certificate)")
    args = ap.parse_args(argv)
    cc.register("chain", chain_factory, overwrite=True)
    cfg = cc.load_certify_config(HERE / "config.yaml")
    system = cfg.build_system()
    t0 = time.monotonic()
    cert = cc.certify(system, cfg, out=args.out, log=lambda s: print(s, file=sys.stderr, flush=True))
    verdicts = {q["name"]: q["verdict"] for q in cert.report["queries"]}
    run = closed_loop(system, policy_controller(system, cert.nets.pi), n_steps=300, n_runs=200, seed=0)
    print(json.dumps({"certified": cert.ok, "unsat": sum(v == "unsat" for v in verdicts.values()),
                      "queries": len(verdicts), "side_checks_ok": cert.report["checks"]["ok"],
                      "seconds": round(time.monotonic() - t0, 1), "simulation": reach_avoid_metrics(system, run),
                      "verdicts": verdicts, "out": args.out}, indent=2))
    return 0 if cert.ok else 1


if __name__ == "__main__":
    sys.exit(main())
