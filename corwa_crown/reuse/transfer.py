"""Top-level reuse ("RedVer"): certify an N-agent target from a verified source.

    report = reuse_certificate(source, n_agents=300)          # the N-follower chain
    report = reuse_certificate(source, target=PlatoonTarget(...))   # any target
    report.verdict in ("certified", "refused"); report.write(out_dir)

Steps (each timed): build the target system, extract every target agent's local
structure, find the local-structure map (maps.py; every local query then holds
verbatim), assemble Lambda, Upsilon, delta, b, c_hat sparsely (assemble.py),
and check (S1)-(S3) of docs/theory.md on the assembled target (checks.py):
Lambda and Upsilon Metzler, I + T Lambda >= 0, I + T Upsilon >= 0, Lambda
Hurwitz, delta >= 0, b >= 0, Lambda b + delta <= 0 and c_hat >= (-Lambda)^{-1}
delta.  (S4) holds for a PlatoonSystem target by construction (its w boxes are
the predecessors' v-ranges); a non-platoon target must ensure it itself.
"""
from __future__ import annotations

import resource
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..report import write_report
from ..systems.base import InterconnectedSystem
from .assemble import Assembled, assemble, edge_arrays
from .checks import check_goal_level, check_hurwitz, check_levels, check_metzler, check_order_preserving
from .maps import agent_structures, find_map
from .source import SourceCertificate


@dataclass
class ReuseReport:
    """Outcome of one reuse.  verdict: 'certified' | 'refused'; reasons: why
    refused (empty if certified); mapping: counts per source agent, run-length
    runs (first 50), n_classes; checks: nested dicts of booleans and numbers;
    seconds: per step and total; memory: peak RSS of the process [MiB] and, if
    traced, the tracemalloc peak of this call [MiB]."""

    verdict: str
    n_agents: int
    reasons: List[str]
    mapping: Dict[str, object]
    checks: Dict[str, object]
    seconds: Dict[str, float]
    memory: Dict[str, float]
    source: Dict[str, object]
    phi: Optional[np.ndarray] = field(default=None, repr=False)
    assembled: Optional[Assembled] = field(default=None, repr=False)
    target: Optional[InterconnectedSystem] = field(default=None, repr=False)

    @property
    def certified(self) -> bool:
        return self.verdict == "certified"

    def to_dict(self) -> dict:
        return {"verdict": self.verdict, "n_agents": self.n_agents, "reasons": self.reasons,
                "mapping": self.mapping, "checks": self.checks, "seconds": self.seconds,
                "memory": self.memory, "source": self.source}

    def write(self, out_dir) -> Path:
        """Write report.json (and mapping.npy, the source agent of each target
        agent, 0-based) into ``out_dir``; returns the report path."""
        d = Path(out_dir)
        p = write_report(d, self.to_dict())
        if self.phi is not None:
            np.save(d / "mapping.npy", self.phi)
        return p


def chain_target(source: SourceCertificate, n_agents: int) -> InterconnectedSystem:
    """The source's system grown to ``n_agents`` agents with the same configuration
    (``system.with_agents(n)``; a system that cannot say how needs ``target=``)."""
    if int(n_agents) < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    grow = getattr(source.system, "with_agents", None)
    if not callable(grow):
        raise TypeError(f"n_agents alone needs a source system with with_agents(n), got "
                        f"{type(source.system).__name__}; pass target= instead")
    return grow(int(n_agents))


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def reuse_certificate(source: SourceCertificate, n_agents: Optional[int] = None,
                      target: Optional[InterconnectedSystem] = None, trace_memory: bool = False) -> ReuseReport:
    """Certify ``target`` (or the ``n_agents``-follower chain) by reuse of ``source``.

    Never raises for a certificate that does not transfer: the report says
    'refused' with reasons.  Raises ValueError/TypeError for unusable arguments."""
    if (n_agents is None) == (target is None):
        raise ValueError("give exactly one of n_agents and target")
    if trace_memory:
        tracemalloc.start()
    t0 = time.perf_counter()
    sec: Dict[str, float] = {}
    try:
        t = time.perf_counter()
        tgt = target if target is not None else chain_target(source, int(n_agents))
        sec["build_target"] = time.perf_counter() - t
        t = time.perf_counter()
        structures = agent_structures(tgt)
        sec["structure"] = time.perf_counter() - t
        t = time.perf_counter()
        mres = find_map(source, tgt, structures)
        sec["map"] = time.perf_counter() - t
        reasons = list(mres.reasons)
        checks: Dict[str, object] = {}
        asm = None
        if mres.ok:
            t = time.perf_counter()
            asm = assemble(source, mres.phi, *edge_arrays([st.nbrs for st in structures]))
            sec["assemble"] = time.perf_counter() - t
            t = time.perf_counter()
            dt = np.array([st.own[1] for st in structures], dtype=np.float64)
            checks = run_checks(asm, dt)
            sec["checks"] = time.perf_counter() - t
            reasons += check_reasons(checks)
        sec["total"] = time.perf_counter() - t0
    finally:
        mem = {"peak_rss_mib_process": _rss_mib()}
        if trace_memory:
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            mem["traced_peak_mib"] = peak / 2 ** 20
    mapping = {"found": bool(mres.ok), "counts": mres.counts(), "runs": mres.runs()[:50],
               "n_runs": len(mres.runs()), "n_structure_classes": mres.n_classes,
               "candidates": mres.candidates_per_class}
    verdict = "certified" if mres.ok and not reasons else "refused"
    src = {"origin": source.origin, "q": source.q, "source_seconds": source.source_seconds,
           "info": {k: v for k, v in source.info.items() if isinstance(v, (bool, int, float, str, list, type(None)))}}
    return ReuseReport(verdict, int(tgt.q), reasons, mapping, checks, sec, mem, src,
                       phi=mres.phi, assembled=asm, target=tgt)


def run_checks(asm: Assembled, dt: np.ndarray) -> Dict[str, object]:
    """(S1)-(S3) on the assembled target; every entry has booleans and numbers."""
    out: Dict[str, object] = {}
    for name, M in (("Lambda", asm.Lambda), ("Upsilon", asm.Upsilon)):
        c = check_metzler(M)
        c.update(check_order_preserving(M, dt))
        out[name] = c
    hz = check_hurwitz(asm.Lambda, out["Lambda"]["metzler"], p_hint=asm.b)
    out["Lambda"].update(hz)
    out["levels"] = check_levels(asm.Lambda, asm.delta, asm.b)
    out["goal_level"] = check_goal_level(asm.Lambda, asm.delta, asm.c_hat,
                                         bool(out["Lambda"]["metzler"] and hz["hurwitz"]))
    return out


def check_reasons(checks: Dict[str, object]) -> List[str]:
    """Refusal messages for every failed check."""
    out = []
    for name in ("Lambda", "Upsilon"):
        c = checks[name]
        if not c["metzler"]:
            out.append(f"{name} is not Metzler: min off-diagonal {c['min_offdiag']:.6g} < 0")
        if not c["order_preserving"]:
            out.append(f"I + T*{name} has a negative entry (min diagonal 1 + T m_ii = {c['min_I_plus_TM_diag']:.6g})")
    L = checks["Lambda"]
    if not L["hurwitz"]:
        out.append("assembled Lambda is not certified Hurwitz (" + L["method"] + "): "
                   + str(L.get("message", f"max diagonal {L['diag_max']:.6g} >= 0")))
    lv = checks["levels"]
    if not lv["delta_nonneg"]:
        out.append("delta has a negative entry")
    if not lv["b_nonneg"]:
        out.append("a level b_i is negative")
    if not lv["levels_invariant"]:
        out.append(f"Lambda b + delta <= 0 fails (max residual {lv['residual_max']:.6g})")
    g = checks["goal_level"]
    if not g["ok"]:
        out.append("goal level c_hat >= (-Lambda)^{-1} delta not shown (" + g["method"] + ")"
                   + (f": {g['message']}" if "message" in g else ""))
    return out
