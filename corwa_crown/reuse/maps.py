"""Local-structure maps: which verified source agent each target agent copies.

A target agent k that copies source agent m = phi(k) (its nets V, h, pi, its
coupling row and its levels) has local queries that are the source's verified
queries of m *verbatim* iff everything those queries compute with is the same:

1. own data (exact equality): dynamics and period dt, control box U, operating
   box X (also a constant inside ``domain``), initial, goal, unsafe boxes, the
   equilibrium, state/obs dimensions;
2. neighbour roles (exact): the same number of neighbours, slot by slot the same
   kind (the exogenous leader, with the same dynamics, or a certified agent);
3. input boxes (target inside source suffices: a query proven on a box holds on
   every sub-box): W_k, W_{I,k}, and per neighbour slot its state box and its
   w box (certified) or its disturbance box (leader);
4. per certified neighbour slot s (m reads source agent j = nbr_s(m), k reads
   target agent p): the query of m contains j's nets (V_j, h_j, pi_j, j's
   dynamics) and j's level b_j in its guard.  So phi(p) must have the same
   net fingerprint and own data as j, and b_{phi(p)} <= b_j (a smaller level
   only enlarges the guard g = max(V - b), so max(out, g) > 0 still holds);
5. every query of m is ``unsat``.

1-3 and 5 are "local matches" (a candidate set per target agent); 4 couples
neighbouring target agents.  The map is found by arc consistency over the
candidate sets (bitmasks over source agents) followed by a greedy assignment
(backtrack-free on the chain, a tree).  Why interior agents matter: the map
k -> m -> m -> ... needs rule 4 with j = m-1, i.e. followers m-1 and m of the
source must carry identical nets and b_m <= b_{m-1}; with b = beta * c (c grows
along the chain) that fails, with explicit uniform levels it holds.

Agent indices are 0-based in code; messages use "follower k" (1-based).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..systems.base import Box, InterconnectedSystem
from .source import SourceCertificate

BoxT = Tuple[Tuple[float, ...], Tuple[float, ...]]
OWN_FIELDS = ("dynamics", "dt", "state_dim", "control_dim", "obs_dim", "control_box", "operating_box",
              "initial_box", "goal_box", "unsafe_boxes", "equilibrium")


def _box_tuple(b: Box) -> BoxT:
    return (tuple(b.lo.tolist()), tuple(b.hi.tolist()))


def _inside(inner: BoxT, outer: BoxT) -> bool:
    return len(inner[0]) == len(outer[0]) and all(
        a >= c and b_ <= d for a, b_, c, d in zip(inner[0], inner[1], outer[0], outer[1]))


def _fmt_box(b: BoxT) -> str:
    return "[" + ", ".join(f"{lo:g}..{hi:g}" for lo, hi in zip(b[0], b[1])) + "]"


def dynamics_id(system: InterconnectedSystem, i: int) -> str:
    """What identifies agent i's local dynamics besides dt: a system may say
    (``dynamics_id(i)``, e.g. every platoon class uses the same forward-Euler
    follower model); otherwise the class name."""
    fn = getattr(system, "dynamics_id", None)
    if callable(fn):
        return str(fn(i))
    return f"{type(system).__module__}.{type(system).__qualname__}"


def agent_dt(system: InterconnectedSystem, i: int) -> float:
    fn = getattr(system, "agent_dt", None)
    return float(fn(i)) if callable(fn) else float(system.dt)


@dataclass(frozen=True)
class AgentStructure:
    """Everything of agent i the local queries depend on (hashable).

    own: OWN_FIELDS values; roles: per neighbour slot ('leader', exo class, dt,
    state_dim, dist_dim) or ('agent',); boxes: (name, box) input boxes;
    nbrs: per slot the certified neighbour's index (-1 for exogenous)."""

    own: tuple
    roles: tuple
    boxes: tuple
    nbrs: tuple

    def key(self) -> tuple:
        return (self.own, self.roles, self.boxes)


def agent_structure(system: InterconnectedSystem, i: int, memo: Optional[dict] = None) -> AgentStructure:
    """The :class:`AgentStructure` of agent i (0-based).  ``memo`` (a dict kept
    across calls) caches box conversions by object identity; it holds the boxes
    themselves, so an id is never reused while the memo lives."""
    if memo is None:
        memo = {}

    def _bt(b: Box) -> BoxT:
        hit = memo.get(id(b))
        if hit is None:
            hit = memo[id(b)] = (b, _box_tuple(b))
        return hit[1]

    own = (dynamics_id(system, i), agent_dt(system, i), int(system.state_dim), int(system.control_dim),
           int(system.obs_dim(i)), _bt(system.control_box(i)), _bt(system.operating_box(i)),
           _bt(system.initial_box(i)), _bt(system.goal_box(i)),
           tuple(_bt(u) for u in system.unsafe_boxes(i)), tuple(np.asarray(system.equilibrium(i)).tolist()))
    roles, boxes, nbrs = [], [("W", _bt(system.observation_box(i))),
                              ("W_I", _bt(system.initial_observation_box(i)))], []
    for s, nb in enumerate(system.neighbours(i)):
        if nb.exogenous:
            a = system.exogenous_agents[nb.index]
            roles.append(("leader", f"{type(a).__module__}.{type(a).__qualname__}", float(getattr(a, "dt", 0.0)),
                          int(a.state_dim), int(a.disturbance_dim)))
            boxes += [(f"nbr{s}.state", _bt(a.state_box)), (f"nbr{s}.disturbance", _bt(a.disturbance_box)),
                      (f"nbr{s}.initial", _bt(a.initial_box))]
            nbrs.append(-1)
        else:
            roles.append(("agent",))
            boxes += [(f"nbr{s}.state", _bt(system.operating_box(nb.index))),
                      (f"nbr{s}.w", _bt(system.observation_box(nb.index)))]
            nbrs.append(int(nb.index))
    return AgentStructure(own, tuple(roles), tuple(boxes), tuple(nbrs))


def agent_structures(system: InterconnectedSystem) -> List[AgentStructure]:
    """Structures of all agents of ``system`` (one shared box memo)."""
    memo: dict = {}
    return [agent_structure(system, k, memo) for k in range(int(system.q))]


def _role_text(roles: tuple, nbrs: tuple) -> str:
    parts = [("leader" if r[0] == "leader" else f"follower {j + 1}") for r, j in zip(roles, nbrs)]
    return f"{len(parts)} neighbour(s) ({', '.join(parts)})"


def local_mismatch(t: AgentStructure, s: AgentStructure) -> List[str]:
    """Why target structure ``t`` cannot use source structure ``s`` (rules 1-3);
    empty if it can.  Messages name the field and both values."""
    out = []
    for name, a, b in zip(OWN_FIELDS, t.own, s.own):
        if a != b:
            if name.endswith("_box"):
                a, b = _fmt_box(a), _fmt_box(b)
            elif name == "unsafe_boxes":
                a, b = [_fmt_box(x) for x in a], [_fmt_box(x) for x in b]
            label = {"control_box": "control box U (u_max)"}.get(name, name)
            out.append(f"{label} differs: target {a} vs verified {b}")
    if t.roles != s.roles:
        out.append(f"neighbour roles differ: target reads {_role_text(t.roles, t.nbrs)}, "
                   f"verified agent reads {_role_text(s.roles, s.nbrs)}")
        return out
    sb = dict(s.boxes)
    for name, box in t.boxes:
        ref = sb.get(name)
        if ref is None:
            out.append(f"input {name} has no verified counterpart")
        elif not _inside(box, ref):
            out.append(f"domain {name} {_fmt_box(box)} is not inside the verified {_fmt_box(ref)}")
    return out


@dataclass
class MapResult:
    """phi (N,) int64 source agent per target agent (None if refused); reasons:
    grouped refusal messages; n_classes: number of distinct target structures;
    candidates_per_class: the locally matching source followers (1-based) per class."""

    phi: Optional[np.ndarray]
    reasons: List[str] = field(default_factory=list)
    n_classes: int = 0
    candidates_per_class: Dict[str, List[int]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.phi is not None and not self.reasons

    def counts(self) -> Dict[str, int]:
        """'follower m' (source) -> number of target agents mapped to it."""
        if self.phi is None:
            return {}
        vals, cnt = np.unique(self.phi, return_counts=True)
        return {f"follower {int(v) + 1}": int(c) for v, c in zip(vals, cnt)}

    def runs(self) -> List[List[int]]:
        """Run-length form [[first, last, source], ...] (1-based followers)."""
        if self.phi is None or self.phi.size == 0:
            return []
        cut = np.flatnonzero(np.diff(self.phi)) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut - 1, [self.phi.size - 1]])
        return [[int(a) + 1, int(b) + 1, int(self.phi[a]) + 1] for a, b in zip(starts, ends)]


class _Grouper:
    """Collects refusal messages, grouping identical texts over target agents."""

    def __init__(self) -> None:
        self.groups: Dict[str, List[int]] = {}
        self.totals: Dict[str, int] = {}

    def add(self, ks: Sequence[int], msg: str, total: Optional[int] = None) -> None:
        """Record ``msg`` for target agents ``ks`` (the first few are named);
        ``total``: how many agents it applies to in all (default len(ks))."""
        self.groups.setdefault(msg, []).extend(int(k) for k in ks[:5])
        self.totals[msg] = self.totals.get(msg, 0) + (len(ks) if total is None else int(total))

    def lines(self, limit: int = 20) -> List[str]:
        out = []
        for msg, ks in list(self.groups.items())[:limit]:
            n = self.totals[msg]
            who = ", ".join(str(k + 1) for k in ks[:5]) + (f", ... ({n} in all)" if n > len(ks[:5]) else "")
            out.append(f"target follower(s) {who}: {msg}")
        if len(self.groups) > limit:
            out.append(f"... and {len(self.groups) - limit} more distinct reasons")
        return out


def _bits(mask: int) -> List[int]:
    out, m = [], 0
    while mask:
        if mask & 1:
            out.append(m)
        mask >>= 1
        m += 1
    return out


def find_map(source: SourceCertificate, target: InterconnectedSystem,
             structures: Optional[List[AgentStructure]] = None) -> MapResult:
    """The map target agent -> verified source agent (module docstring), or
    the reasons why none exists.  O(N) in the number of target agents."""
    q, N = source.q, int(target.q)
    src = agent_structures(source.system)
    tgt = structures if structures is not None else agent_structures(target)
    unproven = {m: source.unproven(m) for m in range(q)}
    # -- rules 1-3 and 5 per distinct target structure ---------------------------
    class_of: Dict[tuple, int] = {}
    cls_idx = np.empty(N, dtype=np.int64)
    reps: List[int] = []
    for k, st in enumerate(tgt):
        c = class_of.setdefault(st.key(), len(reps))
        if c == len(reps):
            reps.append(k)
        cls_idx[k] = c
    cand_mask, why = [], []
    for k in reps:
        mask, msgs = 0, []
        for m in range(q):
            mm = local_mismatch(tgt[k], src[m])
            if unproven[m]:
                mm.append("source queries not unsat: " + "; ".join(unproven[m][:4]))
            if mm:
                msgs.append(f"vs source follower {m + 1}: " + "; ".join(mm))
            else:
                mask |= 1 << m
        cand_mask.append(mask)
        why.append(msgs)
    res = MapResult(None, n_classes=len(reps),
                    candidates_per_class={f"class of target follower {k + 1}": [m + 1 for m in _bits(cand_mask[c])]
                                          for c, k in enumerate(reps[:50])})
    bad = _Grouper()
    for c, k in enumerate(reps):
        if cand_mask[c] == 0:
            members = np.flatnonzero(cls_idx == c)
            bad.add(members[:5].tolist(), "no verified source agent with the same local structure (" + " | ".join(why[c]) + ")",
                    total=members.size)
    if bad.groups:
        res.reasons = bad.lines()
        return res
    # -- rule 4: compat[m][s] = mask of source agents a allowed in m's slot s ------
    vis = [(source.net_keys[a], src[a].own) for a in range(q)]
    compat: List[List[int]] = []
    for m in range(q):
        row = []
        for j in src[m].nbrs:
            mask = 0
            if j >= 0:
                for a in range(q):
                    if vis[a] == vis[j] and source.b[a] <= source.b[j]:
                        mask |= 1 << a
            row.append(mask)
        compat.append(row)
    D = [cand_mask[c] for c in cls_idx.tolist()]
    preds = [[(s, p) for s, p in enumerate(st.nbrs) if p >= 0] for st in tgt]
    succs: List[List[Tuple[int, int]]] = [[] for _ in range(N)]
    for k in range(N):
        for s, p in preds[k]:
            succs[p].append((k, s))
    empty = _arc_consistency(D, preds, succs, compat)
    if empty:
        for k in empty:
            bad.add([k], _rule4_reason(k, source, src, tgt, cand_mask[cls_idx[k]], cand_mask, cls_idx, preds, compat))
        res.reasons = bad.lines()
        return res
    phi = _assign(D, preds, succs, compat, q)
    if phi is None:
        res.reasons = ["the candidate sets are arc consistent but the greedy assignment found no consistent map "
                       "(cyclic graph); refusing rather than searching"]
        return res
    res.phi = phi
    return res


def _arc_consistency(D: List[int], preds, succs, compat) -> List[int]:
    """Shrink the candidate masks D in place until every value has support on
    every edge; returns the agents whose mask became empty (then stops)."""
    N = len(D)
    queue, inq = deque(range(N)), [True] * N
    empty: List[int] = []
    while queue:
        k = queue.popleft()
        inq[k] = False
        old = D[k]
        new = 0
        for m in _bits(old):
            if all(D[p] & compat[m][s] for s, p in preds[k]):
                new |= 1 << m
        for k2, s in succs[k]:  # a value of k must be usable by some value of each successor
            sup = 0
            for m2 in _bits(D[k2]):
                sup |= compat[m2][s]
            new &= sup
        if new != old:
            D[k] = new
            if new == 0:
                empty.append(k)
                return empty
            for _, p in preds[k]:
                if not inq[p]:
                    inq[p] = True
                    queue.append(p)
            for k2, _ in succs[k]:
                if not inq[k2]:
                    inq[k2] = True
                    queue.append(k2)
    return empty


def _order(preds, N: int) -> List[int]:
    """Predecessors first where the graph allows (Kahn), then the rest by index."""
    indeg = [len(p) for p in preds]
    succ: List[List[int]] = [[] for _ in range(N)]
    for k in range(N):
        for _, p in preds[k]:
            succ[p].append(k)
    order, dq = [], deque(k for k in range(N) if indeg[k] == 0)
    seen = [False] * N
    while dq:
        k = dq.popleft()
        seen[k] = True
        order.append(k)
        for k2 in succ[k]:
            indeg[k2] -= 1
            if indeg[k2] == 0:
                dq.append(k2)
    order += [k for k in range(N) if not seen[k]]
    return order


def _assign(D: List[int], preds, succs, compat, q: int) -> Optional[np.ndarray]:
    """Greedy: identity first (target follower k copies source follower k), then
    the highest-numbered (most interior) candidate consistent with every assigned
    neighbour.  None if some agent has no consistent value."""
    N = len(D)
    phi = np.full(N, -1, dtype=np.int64)
    for k in _order(preds, N):
        cands = _bits(D[k])
        cands.sort(key=lambda m: (m != k, -m))
        for m in cands:
            ok = all(phi[p] < 0 or (compat[m][s] >> int(phi[p])) & 1 for s, p in preds[k])
            ok = ok and all(phi[k2] < 0 or (compat[int(phi[k2])][s] >> m) & 1 for k2, s in succs[k])
            if ok:
                phi[k] = m
                break
        else:
            return None
    return phi


def _rule4_reason(k: int, source: SourceCertificate, src, tgt, own_mask: int, cand_mask, cls_idx, preds,
                  compat) -> str:
    """Explain why no locally matching source agent of k fits k's neighbours."""
    parts = []
    for m in _bits(own_mask)[:3]:
        for s, p in preds[k]:
            j = src[m].nbrs[s]
            for a in _bits(cand_mask[cls_idx[p]])[:3]:
                if (compat[m][s] >> a) & 1:
                    continue
                if source.net_keys[a] != source.net_keys[j]:
                    why = f"its nets differ from follower {j + 1}'s (fingerprints {source.net_keys[a][:8]} vs " \
                          f"{source.net_keys[j][:8]})"
                elif src[a].own != src[j].own:
                    why = f"its own data differ from follower {j + 1}'s"
                else:
                    why = f"its level b_{a + 1} = {source.b[a]:.6g} exceeds b_{j + 1} = {source.b[j]:.6g}"
                parts.append(f"copying source follower {m + 1} needs its neighbour slot {s} to behave as source "
                             f"follower {j + 1}; target follower {p + 1} can copy follower {a + 1}, but {why}")
    return "no consistent copy of the verified predecessor chain: " + " | ".join(parts[:4])
