"""Reuse of a band-chain source (certificate/band.py) on an N-follower platoon.

    report = reuse_band(load_band_source(dir), target)     # target: a PlatoonTarget / PlatoonSystem

Steps (docs/theory.md section 6.2):

1. map: every target follower gets the source role it plays: ``lead`` (its
   predecessor is the leader) or ``follow``.  Its local queries are the source
   role's verified queries verbatim iff it has the source's dynamics and
   constants (dt, u_max, s*, v*, gains), no extra readings, an initial box inside
   the source's, an operating box and goal box containing the source's, s_min not
   above the source's, and the leader's speed range inside the band [L, H].
2. assemble Lambda (2N x 2N, components a_k, g_k), Upsilon (N x N), delta, z(0)
   sparsely; check Metzler, I + T Lambda >= 0, I + T Upsilon >= 0, Lambda Hurwitz
   (checks.py: the chain is acyclic, so signs of the diagonal; a ring needs the
   p-vector test, which fails: its speed-band loop has gain exactly 1).
3. levels: c_bar >= (-Lambda)^{-1} delta (Lambda c_bar + delta <= 0, rigorous), the
   trajectory bound b_bar >= sup_k z(k) of the comparison system (cascade bound
   below), and b_bar <= the verified box levels B, c_bar <= the goal levels c_hat.

Cascade bound (needs: a-rows without off-diagonal entries, every g-row's entries on
g-components summing (with the diagonal) to <= 0, i.e. row sums of P_gg <= 1):
with w = (z(0) - c_bar)_+ >= 0, z(k) <= c_bar + P^k w, (P^k w)_a = (1 - T lam_a)^k w_a
<= w_a, and M(k) = max_j (P^k w)_{g_j} obeys M(k+1) <= M(k) + T kappa_max W_a (1 - T
lam_min)^k, so M(k) <= M(0) + kappa_max W_a / lam_min for all k (W_a = max w_a).
The float64 arithmetic of b_bar is rounded outward by a relative 1e-12.
"""
from __future__ import annotations

import dataclasses
import time
import tracemalloc
from typing import Dict, List, Optional, Tuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .queries import KINDS, BandConstants
from .certify import BandSource
from ..platoon.system import PlatoonConfig, PlatoonSystem
from ...reuse.checks import affine_sign, check_hurwitz, check_metzler, check_order_preserving
from ..platoon.targets import PlatoonTarget
from ...reuse.transfer import ReuseReport, _rss_mib

_UP = 1.0 + 1e-12


def band_chain_target(source: BandSource, n_agents: int, topology: str = "chain") -> PlatoonTarget:
    """The N-follower platoon with the source's configuration."""
    if int(n_agents) < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    return PlatoonTarget(dataclasses.replace(source.platoon, n_followers=int(n_agents)), topology=topology)


def _inside(inner, outer) -> bool:
    return all(o[0] <= i[0] and i[1] <= o[1] for i, o in zip(inner, outer))


def _agent_mismatch(k: BandConstants, dt, u_max, s_min, operating, initial, goal) -> List[str]:
    """Why an agent with these parameters does not match the source constants."""
    out = []
    if float(dt) != k.dt:
        out.append(f"dt = {dt} differs from the source's {k.dt}")
    if float(u_max) != k.u_max:
        out.append(f"u_max = {u_max} differs from the source's {k.u_max}")
    if float(s_min) > k.s_min:
        out.append(f"s_min = {s_min} is above the source's {k.s_min} (safety was proven for s > {k.s_min})")
    box = lambda c: ((float(c.s[0]), float(c.s[1])), (float(c.v[0]), float(c.v[1])))
    if not _inside(box(initial), k.initial):
        out.append(f"initial box {box(initial)} is not inside the verified {k.initial} (band_init)")
    if not _inside(k.operating, box(operating)):
        out.append(f"operating box {box(operating)} does not contain the verified {k.operating} (band_domain)")
    if not _inside(k.goal, box(goal)):
        out.append(f"goal box {box(goal)} does not contain the verified {k.goal} (band_goal)")
    return out


def _global_mismatch(k: BandConstants, cfg: PlatoonConfig) -> List[str]:
    out = []
    for name, mine in (("s_star", cfg.s_star), ("v_star", cfg.v_star), ("nominal.k_s", cfg.nominal.k_s),
                       ("nominal.k_v", cfg.nominal.k_v), ("nominal.headway", cfg.nominal.headway)):
        theirs = getattr(k, name.split(".")[-1])
        if float(mine) != theirs:
            out.append(f"{name} = {mine} differs from the source's {theirs}")
    for name, rng in (("leader.speed_range", cfg.leader.speed_range),
                      ("leader.initial_speed_range", cfg.leader.initial_speed_range)):
        if not (k.band_lo <= rng[0] and rng[1] <= k.band_hi):
            out.append(f"{name} {list(rng)} is not inside the certified band [{k.band_lo}, {k.band_hi}]")
    return out


def map_roles(source: BandSource, target: PlatoonSystem) -> Tuple[Optional[np.ndarray], List[str], Dict]:
    """(role per target follower (N,) int8: 0 lead, 1 follow; reasons; summary)."""
    k, N = source.constants, int(target.q)
    cfg = target.cfg
    reasons = [f"all followers: {r}" for r in _global_mismatch(k, cfg)]
    base = _agent_mismatch(k, cfg.dt, cfg.u_max, cfg.s_min, cfg.operating, cfg.initial, cfg.goal)
    reasons += [f"all followers: {r}" for r in base]
    overrides = getattr(target, "overrides", {}) or {}
    for i in sorted(overrides):
        ov = overrides[i]
        get = lambda f: ov.get(f, getattr(cfg, f))
        for r in _agent_mismatch(k, get("dt"), get("u_max"), get("s_min"), get("operating"), get("initial"),
                                 get("goal")):
            reasons.append(f"follower {i + 1}: {r}")
    for i, js in sorted((getattr(target, "extra", {}) or {}).items()):
        reasons.append(f"follower {i + 1}: reads followers {[j + 1 for j in js]} besides its predecessor; "
                       "the verified policy and queries read the predecessor only (an extra neighbour)")
    ring = getattr(target, "topology", "chain") == "ring"
    roles = np.ones(N, dtype=np.int8)
    if not ring:
        roles[0] = 0
    summary = {"lead": int((roles == 0).sum()), "follow": int((roles == 1).sum())}
    proven = {}
    for r, name in ((0, "lead"), (1, "follow")):
        ok = [i for i in source.role_agents(name) if not source.unproven(i)]
        proven[name] = ok[0] if ok else None
        if summary[name] and proven[name] is None:
            cand = source.role_agents(name)
            why = "; ".join(source.unproven(cand[0])[:3]) if cand else f"the source has no follower in role {name!r}"
            reasons.append(f"{summary[name]} follower(s) need role {name!r}, which no source follower has "
                           f"fully proven ({why})")
    summary["source_agent"] = {n: proven[n] for n in proven}
    return (roles if not reasons else None), reasons, summary


def assemble_band(k: BandConstants, roles: np.ndarray, ring: bool) -> Dict[str, object]:
    """Sparse Lambda (2N, 2N), Upsilon (N, N), delta, z0, B, c_hat, dt per component."""
    N = roles.shape[0]
    r = k.rows()
    ia, ig = 2 * np.arange(N), 2 * np.arange(N) + 1
    pred = np.arange(N) - 1
    if ring:
        pred[0] = N - 1
    fol = np.flatnonzero(roles == 1)
    rows = np.concatenate([ia, ig, ig, ig[fol]])
    cols = np.concatenate([ia, ig, ia, ig[pred[fol]]])
    vals = np.concatenate([np.full(N, r["aa"]), np.full(N, r["gg"]), np.full(N, r["ga"]), np.full(fol.size, r["gp"])])
    Lam = sp.csr_matrix((vals, (rows, cols)), shape=(2 * N, 2 * N))
    Ups = sp.csr_matrix((np.full(N, r["upsilon"]), (np.arange(N), np.arange(N))), shape=(N, N))
    two = lambda x, y: np.tile(np.array([x, y], dtype=np.float64), N)
    return {"Lambda": Lam, "Upsilon": Ups, "delta": two(r["delta_a"], r["delta_g"]), "z0": two(k.init_a, k.init_g),
            "B": two(k.box_a, k.box_g), "c_hat": two(k.goal_a, k.goal_g), "dt": np.full(2 * N, k.dt)}


def trajectory_bound(Lam: sp.csr_matrix, delta: np.ndarray, z0: np.ndarray) -> Dict[str, object]:
    """c_bar and b_bar >= sup_k z(k) for z(k+1) = (I + T Lam) z(k) + T delta (module docstring).
    Components alternate a, g.  Returns ok False with a message if the structure is not the cascade."""
    n = Lam.shape[0]
    a, g = np.arange(0, n, 2), np.arange(1, n, 2)
    L = sp.csr_matrix(Lam)
    nnz = np.diff(L.indptr)
    if np.any(nnz[a] != 1) or np.any(L.diagonal()[a] >= 0):
        return {"ok": False, "message": "an a-row has off-diagonal entries or a non-negative rate: no cascade bound"}
    gmask = np.zeros(n, dtype=bool)
    gmask[g] = True
    coo = L.tocoo()
    on_g = gmask[coo.col]
    rowsum_g = np.bincount(coo.row[on_g], weights=coo.data[on_g], minlength=n)[g]
    kappa = np.bincount(coo.row[~on_g], weights=coo.data[~on_g], minlength=n)[g]
    if np.any(rowsum_g > 0):
        return {"ok": False, "message": f"a g-row of Lambda sums to {rowsum_g.max():.3g} > 0 over g-components "
                                        "(predecessor gain above the decay rate): no uniform cascade bound"}
    try:
        c = splu(sp.csc_matrix(-L)).solve(np.asarray(delta, dtype=np.float64))
    except RuntimeError as e:
        return {"ok": False, "message": f"sparse LU of -Lambda failed: {e}"}
    c_bar = np.maximum(c, 0.0) * (1.0 + 1e-6) + 1e-300
    res = affine_sign(L, c_bar, delta, strict=False)
    if not res["ok"]:
        return {"ok": False, "message": f"Lambda c_bar + delta <= 0 fails (max {res['max']:.3g})"}
    w = np.maximum(z0 - c_bar, 0.0)
    Wa, Mg0 = float(w[a].max()), float(w[g].max())
    lam_min = float(-L.diagonal()[a].max())
    kap = float(kappa.max()) if kappa.size else 0.0
    b_bar = np.empty(n)
    b_bar[a] = (c_bar[a] + w[a]) * _UP
    b_bar[g] = (c_bar[g] + Mg0 + kap * Wa / lam_min) * _UP * _UP
    return {"ok": True, "c_bar": c_bar, "b_bar": b_bar, "W_a": Wa, "M_g0": Mg0, "kappa_max": kap,
            "lam_min": lam_min, "c_bar_max": {"a": float(c_bar[a].max()), "g": float(c_bar[g].max())},
            "b_bar_max": {"a": float(b_bar[a].max()), "g": float(b_bar[g].max())}, "residual_max": res["max"]}


def reuse_band(source: BandSource, target: PlatoonSystem, trace_memory: bool = False) -> ReuseReport:
    """Certify ``target`` by reuse of a band-chain ``source`` (never raises for a
    target that does not transfer: the report says 'refused' with reasons)."""
    if trace_memory:
        tracemalloc.start()
    t0 = time.perf_counter()
    sec: Dict[str, float] = {}
    checks: Dict[str, object] = {}
    try:
        t = time.perf_counter()
        roles, reasons, summary = map_roles(source, target)
        sec["map"] = time.perf_counter() - t
        if roles is not None:
            t = time.perf_counter()
            ring = getattr(target, "topology", "chain") == "ring"
            asm = assemble_band(source.constants, roles, ring)
            sec["assemble"] = time.perf_counter() - t
            t = time.perf_counter()
            checks, more = band_checks(asm)
            reasons += more
            sec["checks"] = time.perf_counter() - t
        sec["total"] = time.perf_counter() - t0
    finally:
        mem = {"peak_rss_mib_process": _rss_mib()}
        if trace_memory:
            mem["traced_peak_mib"] = tracemalloc.get_traced_memory()[1] / 2 ** 20
            tracemalloc.stop()
    verdict = "certified" if roles is not None and not reasons else "refused"
    mapping = {"found": roles is not None, "counts": {k: v for k, v in summary.items() if k != "source_agent"},
               "source_agent_per_role": summary["source_agent"], "kind": "band_chain"}
    src = {"origin": source.origin, "q": source.n_followers, "source_seconds": source.source_seconds,
           "kind": "band_chain", "queries_per_role": list(KINDS)}
    return ReuseReport(verdict, int(target.q), reasons, mapping, checks, sec, mem, src, phi=roles, target=target)


def band_checks(asm: Dict[str, object]) -> Tuple[Dict[str, object], List[str]]:
    """(S1)-(S2) and the level conditions of theory 6.2 on the assembled target."""
    out: Dict[str, object] = {}
    reasons: List[str] = []
    N = asm["Upsilon"].shape[0]
    for name, M, dt in (("Lambda", asm["Lambda"], asm["dt"]), ("Upsilon", asm["Upsilon"], asm["dt"][::2])):
        c = check_metzler(M)
        c.update(check_order_preserving(M, dt))
        out[name] = c
        if not c["metzler"]:
            reasons.append(f"{name} is not Metzler (min off-diagonal {c['min_offdiag']:.6g})")
        if not c["order_preserving"]:
            reasons.append(f"I + T*{name} has a negative entry")
    hz = check_hurwitz(asm["Lambda"], out["Lambda"]["metzler"])
    out["Lambda"].update(hz)
    if not hz["hurwitz"]:
        reasons.append("assembled Lambda is not certified Hurwitz (" + hz["method"] + "): "
                       + str(hz.get("message", f"max diagonal {hz['diag_max']:.6g} >= 0")))
        return out, reasons
    tb = trajectory_bound(asm["Lambda"], asm["delta"], asm["z0"])
    if not tb["ok"]:
        reasons.append("no trajectory bound: " + tb["message"])
        out["levels"] = {"ok": False, "message": tb["message"]}
        return out, reasons
    B, ch = asm["B"], asm["c_hat"]
    over_box = np.flatnonzero(tb["b_bar"] > B)
    over_goal = np.flatnonzero(tb["c_bar"] > ch)
    lv = {k: v for k, v in tb.items() if k not in ("c_bar", "b_bar")}
    lv.update(box_ok=bool(over_box.size == 0), goal_ok=bool(over_goal.size == 0),
              B={"a": float(B[0]), "g": float(B[1])}, c_hat={"a": float(ch[0]), "g": float(ch[1])})
    lv["ok"] = bool(lv["box_ok"] and lv["goal_ok"])
    # followers the same constants would allow in a chain: c_bar_g grows by a fixed step per follower
    cg = tb["c_bar"][1::2]
    if N >= 2 and cg[-1] > cg[0]:
        step = (cg[-1] - cg[0]) / (N - 1)
        room = min(float(ch[1]), float(B[1]) - tb["M_g0"] - tb["kappa_max"] * tb["W_a"] / tb["lam_min"]) - float(cg[0])
        lv["chain_limit_estimate"] = {"followers": int(room / step) + 1, "per_follower_growth_g": step,
                                      "note": "estimate from the growth of c_bar along this chain; "
                                              "reuse decides each N exactly"}
    out["levels"] = lv
    names = lambda idx: ", ".join(f"follower {i // 2 + 1} ({'a' if i % 2 == 0 else 'g'})" for i in idx[:3])
    if over_box.size:
        reasons.append(f"the trajectory bound exceeds the verified box on {over_box.size} component(s), first "
                       f"{names(over_box)}: b_bar = {tb['b_bar'][over_box[0]]:.12g} > B = {B[over_box[0]]:.12g}")
    if over_goal.size:
        reasons.append(f"the goal level c_bar exceeds c_hat on {over_goal.size} component(s), first "
                       f"{names(over_goal)}: {tb['c_bar'][over_goal[0]]:.12g} > {ch[over_goal[0]]:.12g}")
    return out, reasons
