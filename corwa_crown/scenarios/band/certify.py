"""Verify the speed-band chain certificate of a q-follower source and store it.

    src = certify_band("configs/platoon_band.yaml", out="runs/band")   # verifies, writes
    src = load_band_source("runs/band")                                 # reads it back

The directory holds config.yaml (a copy of the input: system + band sections),
report.json (kind "band_chain", one record per query with verdict, seconds, boxes,
the query module's fingerprint and, for a query identical to one verified before,
``reused_from``), and with ``export=True`` every query as ONNX + VNN-LIB under
queries/.  ``load_band_source`` rebuilds every query module from config.yaml and
refuses a report whose fingerprints do not match: a verdict is only ever attached
to the module that was verified.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple, Union

import numpy as np
import yaml

from ...report import write_report
from ...systems.configio import from_mapping, load_yaml
from ..platoon.system import PlatoonConfig
from .queries import KINDS, ROLES, BandConfig, BandConstants, BandQuery, build_band_queries

KIND = "band_chain"


def load_band_config(path: Union[str, Path]) -> Tuple[PlatoonConfig, BandConfig, dict]:
    """(PlatoonConfig, BandConfig, raw mapping) from a YAML file with sections
    ``system`` and ``band``; errors name the file and the field."""
    data = load_yaml(path)
    where = str(path)
    for sec in ("system", "band"):
        if not isinstance(data.get(sec), dict):
            raise ValueError(f"{where}: section '{sec}' missing or not a mapping")
    sysd = {k: v for k, v in data["system"].items() if k != "name"}
    if data["system"].get("name", "platoon") != "platoon":
        raise ValueError(f"{where}: system.name must be 'platoon' for the band certificate")
    p = from_mapping(PlatoonConfig, sysd, where=f"{where}: system")
    b = from_mapping(BandConfig, data["band"], where=f"{where}: band")
    return p, b, data


@dataclass
class BandSource:
    """A verified band-chain source: constants, length, verdicts and fingerprints
    per query name (``band_<kind>_<follower>``), and where it came from."""

    constants: BandConstants
    platoon: PlatoonConfig
    n_followers: int
    verdicts: Dict[str, str]
    fingerprints: Dict[str, str]
    origin: str = "in-memory"
    source_seconds: Optional[float] = None
    records: List[dict] = field(default_factory=list)

    def role_agents(self, role: str) -> List[int]:
        """1-based source followers in ``role``."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        return [1] if role == "lead" else list(range(2, self.n_followers + 1))

    def unproven(self, follower: int) -> List[str]:
        """'name: verdict' for each of the follower's queries that is not unsat."""
        out = []
        for kd in KINDS:
            n = f"{kd}_{follower}"
            v = self.verdicts.get(n)
            if v != "unsat":
                out.append(f"{n}: {'missing' if v is None else repr(v)}")
        return out

    @property
    def all_unsat(self) -> bool:
        return all(not self.unproven(i) for i in range(1, self.n_followers + 1))


def _fingerprint(q: BandQuery) -> str:
    from ...certificate.query import query_fingerprint
    return query_fingerprint(q)


BAND_MAX_BOXES = 400_000   # per query; the source's hardest query (band_lyapunov_2) needs about 41,000


def band_verify_config(threads: int = 1, max_boxes: Optional[int] = BAND_MAX_BOXES):
    """Verifier settings for the band queries: float64 search (margins of 1e-8),
    up to 4 extra split levels per bound call and sampling attacks every 8 batches.
    Measured on band_lyapunov_2: 22.9 s with the plain float64 search, 5.5 s with
    max_multi_split 4 alone, 4.9 s with both settings in a source run (the searches
    are mostly small boxes near isolated tight points, so fewer, larger bound calls pay).
    max_boxes: the work budget per query (deterministic verdicts; None: unbudgeted)."""
    from ...verify.api import VerifyConfig
    from ...verify.bab import BabConfig

    return VerifyConfig(threads=threads, bab=BabConfig(search_float64=True, max_multi_split=4, attack_every=8,
                                                       max_boxes=max_boxes))


def verify_band_queries(queries: List[BandQuery], timeout: float = 900.0, threads: int = 1,
                        progress: bool = True, log: Optional[Callable[[str], None]] = None,
                        max_boxes: Optional[int] = BAND_MAX_BOXES, executor=None) -> List[dict]:
    """Verify every query (float64 search, see BabConfig.search_float64) through the
    one verify-queries loop (corwa_crown.certificate.query); a query whose module and
    boxes are identical to an earlier one gets that verdict, marked ``reused_from``.
    Returns one report record per query."""
    from ...certificate.query import verify_queries

    results = verify_queries(queries, timeout, config=band_verify_config(threads, max_boxes), progress=progress,
                             desc="band queries", log=log, executor=executor)
    out = []
    for q, r in zip(queries, results):
        rec = {"name": q.name, "kind": q.kind, "follower": q.follower, "role": q.role, "inputs": list(q.labels),
               "n_boxes": len(q.boxes), "fingerprint": r.fingerprint or _fingerprint(q), "verdict": r.verdict,
               "time_s": round(r.seconds, 3), "bab_boxes": r.boxes, "min_lower_bound": r.min_lower_bound,
               "certified_fraction": round(r.certified_fraction, 6), "stopped_by": r.stopped_by}
        if r.reused_from:
            rec["reused_from"] = r.reused_from
        else:
            rec["message"] = r.message
        if r.counterexample is not None:  # the same module and boxes: the same violation
            rec["counterexample"] = {"x": r.counterexample["x"], "y": r.counterexample["y"]}
        out.append(rec)
    return out


def _export(queries: List[BandQuery], out: Path, timeout: float) -> None:
    """float64 ONNX: the Lyapunov margins (T delta = 1e-8) are below float32
    resolution, and a float32 copy of the graph violates them by rounding (its
    outputs at e = 0 on the band's edge come out about -6e-8).  Verify the files
    with ``corwa verify --float64-search``; the folder's abcrown.yaml sets
    α-β-CROWN's double_fp for the same reason (expected.csv: write_expected_rows)."""
    import sys

    import torch

    from ...spec.abcrown_config import write_config
    from ...spec.onnx_export import export_onnx
    from ...spec.precision import float32_margin_check
    from ...spec.vnnlib import write_vnnlib

    d = out / "queries"
    d.mkdir(parents=True, exist_ok=True)
    rows = []
    for q in queries:
        export_onnx(q.module, q.n_in, d / f"{q.name}.onnx", dtype=torch.float64, tol=1e-12)
        rows.append(f"{q.name}.onnx,{q.name}.vnnlib,{timeout:g}")
        write_vnnlib(q.spec(), d / f"{q.name}.vnnlib",
                     comment=f"{q.name}: violation of the band-chain query (inputs {', '.join(q.labels)})")
        chk = float32_margin_check(q.module, q.boxes)
        if chk.tight:
            print(f"warning: {chk.message(q.name)}", file=sys.stderr)
    # VNN-COMP layout: corwa batch queries/instances.csv --float64-search
    (d / "instances.csv").write_text("\n".join(rows) + "\n")
    write_config(d, double_fp=True, why_double="the ONNX files are float64 and the Lyapunov margins "
                 "(1e-8) are below float32 resolution")


def write_expected_rows(d: Path, queries: List[BandQuery], recs: List[dict]) -> None:
    """expected.csv (VNN-COMP columns) from the verification records of the queries: the
    query modules verified in float64, every sat re-evaluated by onnxruntime on the file."""
    from ...spec.benchmark_folder import write_expected_csv

    write_expected_csv(d, [{"onnx": f"{q.name}.onnx", "vnnlib": f"{q.name}.vnnlib", "result": r["verdict"],
                            "time_s": f"{r['time_s']:.3f}", "boxes": str(r["bab_boxes"]),
                            "certified_fraction": f"{r.get('certified_fraction', 0.0):.6f}"}
                           for q, r in zip(queries, recs)])


def _confirm_onnx(queries: List[BandQuery], recs: List[dict], out: Optional[Path]) -> None:
    """Re-evaluate every counterexample with onnxruntime: on the exported file
    under ``out``/queries, or on a float64 export in a temporary directory.  A
    ``sat`` that onnxruntime does not reproduce becomes ``unknown``."""
    import tempfile

    import torch

    from ...spec.onnx_export import export_onnx
    from ...spec.ort import run_onnx

    with tempfile.TemporaryDirectory() as tmp:
        for q, r in zip(queries, recs):
            cex = r.get("counterexample")
            if cex is None:
                continue
            path = out / "queries" / f"{q.name}.onnx" if out is not None else Path(tmp) / f"{q.name}.onnx"
            if not path.is_file():
                export_onnx(q.module, q.n_in, path, dtype=torch.float64, tol=1e-12)
            x = np.asarray(cex["x"], dtype=np.float64).reshape(1, -1)
            y = run_onnx(str(path), x)
            cex["onnxruntime_y"] = y[0].tolist()
            # the query's own reading decides (outputs >= 0: an output of exactly 0 holds)
            cex["confirmed_by_onnxruntime"] = bool(q.spec().is_violation(x, y)[0])
            if r["verdict"] == "sat" and not cex["confirmed_by_onnxruntime"]:
                r["verdict"] = "unknown"
                r["message"] = "counterexample not reproduced by onnxruntime"


def certify_band(config: Union[str, Path], out: Optional[Union[str, Path]] = None, timeout: float = 900.0,
                 export: bool = False, progress: bool = True,
                 log: Optional[Callable[[str], None]] = None,
                 max_boxes: Optional[int] = BAND_MAX_BOXES, executor=None) -> BandSource:
    """Verify every query of the config's q-follower source; write ``out`` if given.
    max_boxes: the box budget per query that decides the verdicts (the same on a quiet
    or a busy machine); timeout: a wall-clock safety cap per query [s], reported when hit;
    executor (corwa_crown.verify.executor): fan the queries out over its workers (a process
    pool or a Ray cluster; same verdicts)."""
    if not (isinstance(timeout, (int, float)) and timeout > 0):
        raise ValueError(f"timeout must be a number of seconds > 0, got {timeout!r}")
    t0 = time.perf_counter()
    p, b, raw = load_band_config(config)
    k = BandConstants.make(p, b)
    queries = build_band_queries(k, p.n_followers)
    recs = verify_band_queries(queries, timeout=timeout, progress=progress, log=log, max_boxes=max_boxes,
                               executor=executor)
    if out is not None and export:
        _export(queries, Path(out), timeout)
    _confirm_onnx(queries, recs, Path(out) if out is not None and export else None)
    if out is not None and export:  # a sat that onnxruntime refuted is now unknown there too
        write_expected_rows(Path(out) / "queries", queries, recs)
    total = time.perf_counter() - t0
    src = BandSource(k, p, p.n_followers, {r["name"]: r["verdict"] for r in recs},
                     {r["name"]: r["fingerprint"] for r in recs}, origin=str(out) if out else "in-memory",
                     source_seconds=total, records=recs)
    if out is not None:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "config.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
        rep = {"kind": KIND, "n_followers": p.n_followers, "all_unsat": src.all_unsat, "constants": asdict(k),
               "queries": recs, "times": {"total_s": round(total, 3)},
               "verifier": {"search_float64": True, "max_boxes": max_boxes, "wall_clock_cap_s": timeout,
                            "deterministic": max_boxes is not None,
                            "wall_clock_caps_hit": [r["name"] for r in recs if r.get("stopped_by") == "wall_cap"]}}
        write_report(d, rep)
    return src


def is_band_dir(cert_dir: Union[str, Path]) -> bool:
    """True if ``cert_dir``/report.json says kind band_chain."""
    p = Path(cert_dir) / "report.json"
    try:
        return json.loads(p.read_text()).get("kind") == KIND
    except (OSError, ValueError, AttributeError):
        return False


def load_band_source(cert_dir: Union[str, Path]) -> BandSource:
    """Read a directory written by :func:`certify_band`; errors name file and field."""
    d = Path(cert_dir)
    where = d / "report.json"
    try:
        rep = json.loads(where.read_text())
    except OSError as e:
        raise ValueError(f"{where}: cannot read ({e.strerror})") from None
    except ValueError as e:
        raise ValueError(f"{where}: not valid JSON ({e})") from None
    if rep.get("kind") != KIND:
        raise ValueError(f"{where}: field 'kind' must be {KIND!r}, got {rep.get('kind')!r}")
    p, b, _ = load_band_config(d / "config.yaml")
    k = BandConstants.make(p, b)
    queries = {q.name: q for q in build_band_queries(k, p.n_followers)}
    recs = rep.get("queries")
    if not isinstance(recs, list):
        raise ValueError(f"{where}: field 'queries' must be a list")
    verdicts, fps = {}, {}
    for n, r in enumerate(recs):
        if not isinstance(r, dict) or not {"name", "verdict", "fingerprint"} <= set(r):
            raise ValueError(f"{where}: queries[{n}] needs 'name', 'verdict' and 'fingerprint'")
        name = str(r["name"])
        if name not in queries:
            raise ValueError(f"{where}: queries[{n}].name {name!r} is not a query of this config")
        mine = _fingerprint(queries[name])
        if r["fingerprint"] != mine:
            raise ValueError(f"{where}: queries[{n}].fingerprint does not match the query rebuilt from "
                             f"config.yaml ({name}): the verdict belongs to another module")
        verdicts[name], fps[name] = str(r["verdict"]), mine
    return BandSource(k, p, p.n_followers, verdicts, fps, origin=str(d),
                      source_seconds=(rep.get("times") or {}).get("total_s"), records=recs)
