#!/usr/bin/env python3
"""VNN-LIB parser speed on large files; prints JSON.

    python3 tools/bench_vnnlib.py [--repeat 3]

Cases: 10,000 bound asserts on 5,000 inputs (the ACAS Xu / VNN-COMP shape, scaled up)
and 1,000 mixed disjuncts with 2 x 3 output constraints each.  Goal: each under 1 s on
this 2-core machine (measured best of --repeat runs; say whether the machine was busy).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from corwa_crown.spec.spec import Case, Spec, Term
from corwa_crown.spec.vnnlib import format_vnnlib, parse_vnnlib


def _asserts(n: int = 5000) -> str:
    lines = [f"(declare-const X_{i} Real)" for i in range(n)] + ["(declare-const Y_0 Real)", "(declare-const Y_1 Real)"]
    for i in range(n):
        lines += [f"(assert (<= X_{i} {0.5 + i * 1e-4}))", f"(assert (>= X_{i} -0.5))"]
    lines.append("(assert (or (and (<= Y_0 Y_1)) (and (>= Y_1 1.5))))")
    return "\n".join(lines)


def _disjuncts(n: int = 1000) -> str:
    rng = np.random.default_rng(0)
    cases = [Case([float(k), 0.0], [k + 0.5, 1.0], [Term(rng.normal(size=(2, 3)), rng.normal(size=2))])
             for k in range(n)]
    return format_vnnlib(Spec(2, 3, cases))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per case; the best is reported (default 3)")
    a = ap.parse_args()
    out = {"load_average_1min": os.getloadavg()[0]}
    for name, text in (("asserts_10000", _asserts()), ("disjuncts_1000", _disjuncts())):
        best = float("inf")
        for _ in range(max(1, a.repeat)):
            t0 = time.perf_counter()
            parse_vnnlib(text)
            best = min(best, time.perf_counter() - t0)
        out[name] = {"seconds": round(best, 4), "goal_s": 1.0, "met": best < 1.0}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
