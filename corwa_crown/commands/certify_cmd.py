"""``corwa certify --config X.yaml --out DIR [--system package.module:factory]``:
train (CEGIS) and verify a certificate for any registered or importable system.

The config has the sections of corwa_crown.certify.CertifyConfig (system, nets,
certificate, train, prior, export); ``system.name`` names a registered system, or
``system.factory`` / ``--system`` an importable factory.  DIR records the system's
parameters and its factory, so ``corwa simulate``, ``corwa export`` and
``corwa reuse`` work on it.  Exit code 0 if every query is unsat and every side
check passes, 1 otherwise, 2 for unusable input (the message names file and field).
"""
from __future__ import annotations

import argparse
import sys
import time

from . import register
from ..verify.executor import ExecutorError
from ..verify.executor_options import SettingsError, add_executor_arguments


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="certify config YAML (sections system, nets, certificate, "
                   "train, prior, export)")
    p.add_argument("--system", default=None, metavar="MODULE:FACTORY",
                   help="system factory to import (overrides the config's system.name / system.factory)")
    p.add_argument("--out", required=True, help="certificate directory to write (re-running resumes)")
    p.add_argument("--seed", type=int, default=None, help="override train.seed")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config entry, VALUE read as YAML (repeatable), e.g. --set nets.act=relu")
    add_executor_arguments(p, "the verifier calls (override train.workers / backend / address)")


def _run(args) -> int:
    import dataclasses

    from ..certify import apply_executor_flags, certify, load_certify_config, validate_config

    cfg = load_certify_config(args.config, system_factory=args.system, overrides=args.set)
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=int(args.seed)))
    try:
        cfg = apply_executor_flags(cfg, args)
    except SettingsError as e:   # e.g. --address without --backend ray
        print(f"corwa certify: error: {e}", file=sys.stderr)
        return 2
    system = cfg.build_system()
    validate_config(cfg, args.config, system)
    try:
        executor = cfg.train.executor_settings().make()
    except ExecutorError as e:   # Ray missing (the message says how to install it), cluster unreachable
        print(f"corwa certify: error: {e}", file=sys.stderr)
        return 2
    t0 = time.monotonic()

    def log(msg: str) -> None:
        print(f"[{time.monotonic() - t0:7.1f}s] {msg}", file=sys.stderr, flush=True)

    try:
        cert = certify(system, cfg, out=args.out, log=log, executor=executor)
    finally:
        if executor is not None:
            executor.close()
    rep = cert.report
    n_ok = sum(q["verdict"] == "unsat" for q in rep["queries"])
    print(f"{'CERTIFIED' if rep['ok'] else 'NOT certified'}: {n_ok}/{len(rep['queries'])} queries unsat, side "
          f"checks {'pass' if rep['checks']['ok'] else 'FAIL'}, {rep['rounds']} CEGIS rounds, "
          f"{rep['times'].get('total_s', 0.0):.1f} s; {args.out}/summary.md")
    return 0 if rep["ok"] else 1


register("certify", "train and verify a certificate for any registered or importable system", _add, _run)
