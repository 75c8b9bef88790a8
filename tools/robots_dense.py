#!/usr/bin/env python3
"""Dense sampling of every certified robot condition (issue 16): load the certificates that
`corwa demo robots` saved (certificate_<variant>.pt in its --out folder), rebuild the queries
the demo verified (the default RobotCegisConfig query forms, as the demo uses), evaluate each
condition module in float64 at many points of its query boxes, and print JSON: per query the
samples, the smallest output, where it is, and how many points violate (output <= 0).

    python3 tools/robots_dense.py --run out/robots --samples 1000000

The points: uniform over the union of the query's boxes (box picked by volume), and a quarter
of them with each coordinate snapped to a face of its box with probability 1/4 (faces and
corners are where a verifier's counterexamples usually lie).  The masks and neighbour slots
are inputs of the queries, so random points are random neighbourhoods (one query per mask
prefix).  This is sampling, not a proof: the proofs are the demo's verdicts; a violation here
would contradict one of them.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def snap_to_faces(x, lo, hi, gen, p: float = 0.25):
    """x (N, n) inside boxes lo, hi (N, n): each coordinate moved to lo or hi with probability p."""
    import torch
    pick = torch.rand(x.shape, generator=gen, dtype=torch.float64) < p
    side = torch.rand(x.shape, generator=gen, dtype=torch.float64) < 0.5
    return torch.where(pick, torch.where(side, lo, hi), x)


def sample_query(q, n: int, gen):
    """(n, n_in) float64 points of query ``q``'s boxes: 3/4 uniform, 1/4 with snapped faces."""
    import torch
    boxes = [(torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64))
             for lo, hi in q.boxes]
    vol = torch.tensor([float(torch.clamp(h - l, min=1e-12).log().sum()) for l, h in boxes])
    w = torch.softmax(vol, 0)  # box picked in proportion to its volume (log-sum-exp: no underflow)
    idx = torch.multinomial(w, n, replacement=True, generator=gen)
    lo = torch.stack([b[0] for b in boxes])[idx]
    hi = torch.stack([b[1] for b in boxes])[idx]
    x = lo + torch.rand(lo.shape, generator=gen, dtype=torch.float64) * (hi - lo)
    k = n // 4
    x[:k] = snap_to_faces(x[:k], lo[:k], hi[:k], gen)
    return x


def check_query(q, n: int, seed: int, chunk: int = 50000) -> dict:
    """Evaluate ``q.module`` in float64 on n points of its boxes."""
    import copy

    import torch
    gen = torch.Generator().manual_seed(seed)
    x = sample_query(q, n, gen)
    m = copy.deepcopy(q.module).double().eval()
    ys = []
    with torch.no_grad():
        for i in range(0, n, chunk):
            ys.append(m(x[i:i + chunk]).reshape(-1))
    y = torch.cat(ys)
    j = int(torch.argmin(y))
    return {"query": q.name, "kind": q.kind, "n_in": q.n_in, "samples": n, "min_output": float(y[j]),
            "argmin": {name: float(v) for name, v in zip(q.input_names, x[j])},
            "violations": int((y <= 0).sum())}


def main(argv=None) -> int:
    from corwa_crown.verify.executor_options import positive_int
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="output folder of `corwa demo robots`")
    ap.add_argument("--variants", default="", help="comma-separated variants (default: every certificate_*.pt)")
    ap.add_argument("--samples", type=positive_int, default=1_000_000, help="points per query")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinds", default="", help="comma-separated query kinds only (e.g. pair_barrier)")
    ap.add_argument("--out", default=None, help="write the JSON here as well")
    a = ap.parse_args(argv)
    run = Path(a.run)
    files = sorted(run.glob("certificate_*.pt"))
    if a.variants:
        files = [run / f"certificate_{v.strip()}.pt" for v in a.variants.split(",") if v.strip()]
    missing = [str(f) for f in files if not f.is_file()]
    if not files or missing:
        ap.error(f"{', '.join(missing) or run}: no certificate_<variant>.pt "
                 f"(run `corwa demo robots --out {run}` first)")
    import torch

    from corwa_crown.scenarios.robots.cegis import RobotCegisConfig, robot_queries
    from corwa_crown.scenarios.robots.demo import load_certificate
    from corwa_crown.report import print_json
    from corwa_crown.scenarios.robots.system import RobotTeamSystem
    torch.set_num_threads(1)
    kinds = {k.strip() for k in a.kinds.split(",") if k.strip()}
    system = RobotTeamSystem()
    t0 = time.monotonic()
    seen_kinds = set()
    rep = {"run": str(run), "samples_per_query": a.samples, "seed": a.seed, "dtype": "float64",
           "note": "sampling, not a proof", "variants": {}}
    for f in files:
        variant = f.stem[len("certificate_"):]
        cert = load_certificate(f, system)
        cfg = RobotCegisConfig(encoder=cert.core.encoder_name, blind=cert.blind, cert=cert.cfg)
        queries = robot_queries(cert, cfg)
        seen_kinds |= {q.kind for q in queries}
        rows = []
        for qi, q in enumerate(queries):
            if kinds and q.kind not in kinds:
                continue
            rows.append(check_query(q, a.samples, a.seed + qi))
            print(f"{variant} {q.name}: min {rows[-1]['min_output']:.4g}, "
                  f"{rows[-1]['violations']} violations", file=sys.stderr, flush=True)
        rep["variants"][variant] = {"queries": len(rows), "violations": sum(r["violations"] for r in rows),
                                    "min_output": min((r["min_output"] for r in rows), default=None),
                                    "rows": rows}
    rep["violations"] = sum(v["violations"] for v in rep["variants"].values())
    rep["seconds"] = round(time.monotonic() - t0, 1)
    print_json(rep, a.out)
    if kinds - seen_kinds:
        print(f"robots_dense: --kinds {sorted(kinds - seen_kinds)}: no such query kind "
              f"(the runs have {sorted(seen_kinds)})", file=sys.stderr)
        return 2
    return 1 if rep["violations"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
