"""``corwa export CERT_DIR --out DIR``: a VNN-COMP benchmark folder from a certificate.

Writes DIR/onnx/, DIR/vnnlib/, DIR/instances.csv, DIR/README.md and (unless
--no-verify) DIR/expected.csv with our verifier's verdicts and times; see
corwa_crown.benchmark.  ``--memory`` uses untrained nets built in memory from
the seed instead of a certificate directory (both ReLU and tanh flavours).
Exit code 0 on success, 2 for unusable input (the message names the file).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import register


def _add_args(p: argparse.ArgumentParser) -> None:
    from ..benchmark import add_generation_args

    p.add_argument("cert_dir", nargs="?", default=None,
                   help="certificate directory (config.yaml, train.yaml, nets.pt, report.json)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=0, help="seed of the round-0 nets and test inputs (default 0)")
    p.add_argument("--memory", action="store_true",
                   help="no certificate: untrained ReLU and tanh nets built in memory from --seed")
    p.add_argument("--memory-system", default="platoon",
                   help="registered system whose nets --memory builds (default platoon)")
    add_generation_args(p)


def _run(args) -> int:
    import torch

    from ..benchmark import certificate_sources, config_from_args, generate, memory_sources
    from ..spec.onnx_error import OnnxError

    if (args.cert_dir is None) == (not args.memory):
        print("corwa export: error: give a certificate directory or --memory (not both)", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        cfg = config_from_args(args, args.seed)
        if args.memory:
            sources = memory_sources(args.seed, args.memory_system)
        else:
            d = Path(args.cert_dir)
            if not d.is_dir():
                raise FileNotFoundError(f"{d}: not a directory")
            sources = certificate_sources(d, args.seed)
        what = "--memory" if args.memory else Path(args.cert_dir).name
        cmd = f"corwa export {what} --out OUT --seed {args.seed} --split {args.split} --timeout {args.timeout:g}"
        if args.hole:
            cmd += f" --hole {args.hole!r}"
        if args.kinds:
            cmd += f" --kinds {args.kinds}"
        if getattr(args, "exclude", None):
            cmd += f" --exclude {args.exclude}"
        insts = generate(args.out, sources, cfg, command=cmd, log=lambda s: print(s, flush=True))
    except (OSError, ValueError, KeyError, OnnxError) as exc:
        print(f"corwa export: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(insts)} instances to {args.out}")
    return 0


register("export", "write a VNN-COMP benchmark folder (onnx/, vnnlib/, instances.csv) from a certificate",
         _add_args, _run)
