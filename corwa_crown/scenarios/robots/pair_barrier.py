"""Inter-robot safety through the learned policy (issue #16): a DL-VCBF over the padded
Top-(M-1) neighbour slots, split into one local query per robot and mask pattern.

The barrier (one component per potential-communication pair {i, j}, r = p_j - p_i [m]):

    h_ij(r) = |r|^2 - d^2,        d = ``pair_distance`` (centre distance, m),

convex in r, so with r+ = r + T Delta (Delta = relative period-mean velocity)

    h_ij(r+) = h_ij(r) + 2 T r.Delta + T^2 |Delta|^2  >=  h_ij(r) + 2 T r.Delta.

**Local query** (robot i, k present slots, neighbour j in slot l, r_l = p_j - p_i), through the
full shared policy v_i = core(feat_i, s) (learned encoder, gate, obstacle push, neighbour push):

    c_il = -2 r_l.v_i - 2 D_k |r_l|_1 + (a_pair / 2) h(r_l) > 0     wherever h(r_l) >= 0

(guarded: output max(c_il, -GUARD h(r_l))), D_k = (k - 1) gain + eta the per-axis bound of the
part of robot i's interaction drift that can push it towards neighbour l, plus the
sampled-data deviation (:func:`pair_drift`; -2 r.w >= -2 D_k |r|_1 for every |w|_inf <= D_k,
the exact worst case, which removes w from the inputs).  Inputs z = (p (2), e^ (2), r_1..r_k (2k), s (1)); outputs
(N, k), one per present slot.  The padded slots enter as the constants the observation
gives them (r = 0, mask 0), and the mask pattern is fixed per query: the Top-(M-1) rule
sorts present slots first, so the patterns the slots allow are the k prefixes, k = 1..K
(k = 0 has no pair to protect); the test suite checks that the system only produces
prefix patterns.

**Assembly (Upsilon over the potential-communication graph).**  For a pair that is present
in both robots' slots, c_il(r) + c_jm(-r) > 0 gives (|w_i|, |w_j| <= D per axis)

    2 r.Delta >= 2 r.(v_j - v_i) - 4 D |r|_1 > -a_pair h_ij,   so  h_ij(r+) >= (1 - T a_pair) h_ij(r),

(D is each robot's own D_k, the argument goes through with the two different values), i.e.
the vector barrier (h_ij) over the pairs of the potential-communication graph has
Upsilon_pair = -a_pair I (no off-diagonal coupling; a pair's condition is split evenly
between its two robots).  :func:`pair_coupling_report` checks 0 <= T a_pair <= 1 and that every
potential edge is mutual (a one-way edge cannot be split: it is reported, and such a pair
is not covered).

**Forms.**  Through the whole policy (``agnostic=False``): inputs (p, e^, r_1..r_k, s), v the
deployed twist with the learned encoder (the gated leader, whose scale rises from leader_scale in
Q to 1 outside it, takes s in [leader_scale, 1]).  Agnostic (``agnostic=True``, the default of
RobotCegisConfig; p in the push-free boxes): inputs (r_1..r_k, t),
t = v_box tanh(gate enc + (1 - gate) prior) free in [-v_box, v_box]^2, which covers every encoder;
the neighbour push is evaluated, so with the learned push (``agent_learned``) the proof rests on
its trained weights, and the gated leader is covered by corner queries (:func:`agnostic_forms`).
``pair_far``: every |r| >= rho_free (:func:`pair_free_radius`, 0.41 m by default), where the
condition holds for every twist in the envelope (its minimum is at one of the envelope's
vertices).  ``pair_crowd`` (k >= 2): the other present slots are split into "apart"
(|r|_inf >= pair_crowd; with pair_crowd >= agent_band the agnostic query reduces exactly to slot l
alone with D_k) and ``_crowded{m}`` queries for the rest, reported separately.

**What an all-unsat set of pair queries proves** (forward-Euler plant, or the continuous plant at
the samples when plant_model is 'sampled'): if every pair starts with |r| >= d, then every pair
keeps |r| >= d at every sample step, provided that
(A1) no robot whose obstacle / wall push acts has another robot at distance < rho_free (the
agnostic queries are the policy's twist wherever push(p) = 0, and ``pair_far`` holds for every
twist beyond rho_free; the full-policy form needs the robot inside its p boxes, by default the
push-free boxes).  Nothing proven implies it: the obstacle barrier only keeps a robot in X_in, and
inside a push band the even split fails when the push drives the robot towards its neighbour.
(A2) every pair at distance < d + 2 step_reach is in both robots' Top-(M-1) slots (a pair farther
apart cannot reach distance < d in one step).  It follows from A3 when
d + 2 step_reach <= rho_free <= pair_crowd, as with the defaults (:func:`pair_coupling_report`).
(A3, only with pair_crowd and the crowded queries left unproven) no robot has a neighbour closer
than rho_free and another robot at L-inf distance < pair_crowd.
A1-A3 are *measured* on rollouts by :func:`pair_assumption_stats`, not proven.  Between samples (sampled
plant) the distance is >= d - 2 step_reach.

**Status.**  By default (``RobotCegisConfig.pair_agnostic``) the queries take the agnostic form
over (r, t) through the *learned* neighbour push (``agent_learned``: a ReLU net inside a designed
envelope, :class:`~corwa_crown.scenarios.robots.policy.AgentPush`), so the trained push net decides
them: zeroed or freshly initialised it gets them refuted.  The gated leader is covered by three
corner queries (:func:`agnostic_forms`).  The '_crowded' queries are refuted for every policy under
the even split and are not emitted by default (A3).  The form through the whole policy (7-9 inputs
with the bilinear r.v through the encoder) is kept as an option; the verifier does not finish it in
the default budgets.  docs/theory.md 5.14 has the argument, the README the measured box counts.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import numpy as np
import torch

from .certificate import RobotCertificate
from .margins import sampled_data_bound
from .policy import _absd, _clamp, _max, _min, twist_norm_bound
from .queries import RobotQuery, _Query, _cat_boxes
from ...systems.base import Box


#: guard scale lambda: the output is max(c, -lambda h), positive iff c > 0 wherever h >= 0 (any
#: lambda > 0).  A steep guard keeps the output's minimum just inside the circle |r| = d away from 0
#: (with lambda = 1 it was ~0.01, which the search needed minutes to certify; 50 gives ~0.1)
GUARD = 50.0


class PairBarrierQuery(_Query):
    """z = (p, e^, r_1..r_k, s) (N, 5 + 2k) -> (N, 1) for the slot ``slot`` (0-based) of k present:
    max(-2 r_l.v - 2 D |r_l|_1 + (a_pair / 2)(|r_l|^2 - d^2), GUARD (d^2 - |r_l|^2)),
    v = core(feat(p, e^, r_1..r_k, mask = prefix k), s) the full shared policy."""

    def __init__(self, cert: RobotCertificate, k: int, slot: int, drift: float) -> None:
        if not 0 <= slot < k:
            raise ValueError(f"slot must be in 0..{k - 1}, got {slot}")
        super().__init__(cert, k)
        self.slot, self.drift = int(slot), float(drift)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        c, k = self.cfg, self.k
        p, e = z[:, 0:2], z[:, 2:4]
        rs = self.rs(z, 4)
        s = z[:, 4 + 2 * k:5 + 2 * k]
        v = self.twist(p, e, rs, s)
        r = rs[self.slot]
        rx, ry = r[:, 0:1], r[:, 1:2]
        h = rx * rx + ry * ry - float(c.pair_distance) ** 2
        l1 = _absd(rx, 0.0) + _absd(ry, 0.0)
        cond = (-2.0) * (rx * v[:, 0:1] + ry * v[:, 1:2]) - (2.0 * self.drift) * l1 + (0.5 * c.a_pair) * h
        return _max(cond, (-GUARD) * h)


class PairAgnosticQuery(_Query):
    """Policy-agnostic form of :class:`PairBarrierQuery` for p in the push-free boxes:
    z = (r_1..r_k, t[, s]) (N, 2k + 2 [+ 1]) -> (N, 1), the same output with
    v = twist_clamp(s clamp(t + agent_push(r))) (s the role scale, a constant; ``clip=False`` drops
    the octagon: v = s clamp(t + agent_push(r)))
    and t a free input in [-v_box, v_box]^2 standing for v_box tanh(gate enc + (1 - gate) prior),
    which lies there whatever the encoder weights, p and e^ (push(p) = 0 on those boxes, so this
    is the policy's twist exactly).  A proof holds for every encoder; with the learned neighbour
    push (``agent_learned``, the default) it holds for the trained push net, which then decides
    the verdict (the query is not policy-free: it reads core.agent, never core.enc)."""
    reads_encoder = False

    @property
    def policy_free(self) -> bool:
        return not self.core.agent.learned

    def __init__(self, cert: RobotCertificate, k: int, slot: int, drift: float, scale: float,
                 clip: bool = True) -> None:
        super().__init__(cert, k)
        self.slot, self.drift, self.scale = int(slot), float(drift), float(scale)
        # clip False: v = s a without the octagon (one corner of the gated leader's path, see
        # build_pair_queries)
        self.clip = bool(clip)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        c, k = self.cfg, self.k
        rs = self.rs(z, 0)
        t = z[:, 2 * k:2 * k + 2]
        ap = self.core.agent([] if self.blind else rs)
        a = t if ap is None else _clamp(t + ap, -c.v_box, c.v_box)
        v = self.core.clamp(self.scale * a) if self.clip else self.scale * a
        r = rs[self.slot]
        rx, ry = r[:, 0:1], r[:, 1:2]
        h = rx * rx + ry * ry - float(c.pair_distance) ** 2
        l1 = _absd(rx, 0.0) + _absd(ry, 0.0)
        cond = (-2.0) * (rx * v[:, 0:1] + ry * v[:, 1:2]) - (2.0 * self.drift) * l1 + (0.5 * c.a_pair) * h
        return _max(cond, (-GUARD) * h)


class PairFarQuery(_Query):
    """z = r (N, 2) -> (N, 1): the local condition for *every* twist the policy can give, where the
    pair is far enough apart (policy-free):

        max( min_k [-2 r.v_k] - 2 D_K |r|_1 + (a_pair / 2)(|r|^2 - d^2),  GUARD (rho_free^2 - |r|^2) ),

    v_k the vertices of the twist envelope (:func:`twist_envelope_vertices`; the condition is affine
    in v, so its minimum over the envelope is at a vertex).  Positive on the boxes iff the condition
    holds for every twist wherever |r| >= rho_free (:func:`pair_free_radius`); inside that circle
    the guard is positive.  Every twist of the policy lies in the envelope (twist_clamp), the
    obstacle push included, so this part of the proof needs nothing of the policy."""
    policy_free = True

    def __init__(self, cert: RobotCertificate, drift: float, radius: float) -> None:
        super().__init__(cert, 0)
        self.drift, self.radius = float(drift), float(radius)
        self.vertices = [tuple(map(float, v)) for v in twist_envelope_vertices(cert)]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        rx, ry = z[:, 0:1], z[:, 1:2]
        rv = None
        for vx, vy in self.vertices:
            t = rx * (-2.0 * vx) + ry * (-2.0 * vy)
            rv = t if rv is None else _min(rv, t)
        h = rx * rx + ry * ry - float(c.pair_distance) ** 2
        l1 = _absd(rx, 0.0) + _absd(ry, 0.0)
        cond = rv - (2.0 * self.drift) * l1 + (0.5 * c.a_pair) * h
        return _max(cond, (-GUARD) * (rx * rx + ry * ry - self.radius ** 2))


@dataclass
class PairQuery(RobotQuery):
    """A pair-barrier query; tags carry the mask pattern and the slot."""

    @property
    def tags(self) -> dict:
        m = self.module
        if isinstance(m, (PairBarrierQuery, PairAgnosticQuery)):
            return {"k": self.k, "slot": getattr(m, "origin_slot", m.slot),
                    "mask": [1] * int(self.k) + [0] * (m.K - int(self.k))}
        return {"k": None}

    def fingerprint_material(self) -> bytes:
        """RobotQuery's material plus what only these modules hold: the slot, the drift bound, the
        role scale (a zero-width box input elsewhere, a module constant in the agnostic form) and
        the guard scale."""
        import hashlib
        m = self.module
        extra = repr((type(m).__name__, getattr(m, "slot", None), getattr(m, "drift", None),
                      getattr(m, "scale", None), getattr(m, "clip", None), GUARD))
        return hashlib.sha256(super().fingerprint_material() + extra.encode()).digest()


def twist_envelope_vertices(cert: RobotCertificate) -> np.ndarray:
    """(m, 2) [m/s] vertices of the policy's twist envelope (:func:`twist_clamp`): the octagon
    |v_x|, |v_y| <= v_box, |v_x| + |v_y| <= v_sum (8 vertices), or the box (4) without v_sum."""
    vb, vs = float(cert.cfg.v_box), cert.cfg.v_sum
    if vs is None or float(vs) >= 2.0 * vb:
        return np.array([[vb, vb], [-vb, vb], [-vb, -vb], [vb, -vb]])
    w = float(vs) - vb
    return np.array([[vb, w], [w, vb], [-w, vb], [-vb, w], [-vb, -w], [-w, -vb], [w, -vb], [vb, -w]])


def pair_free_radius(cert: RobotCertificate, margin: float = 0.002) -> float:
    """rho_free [m]: a Euclidean radius beyond which the local condition holds for every twist in
    the envelope (:func:`twist_envelope_vertices`): the largest root over directions u of
    -2 rho max_k u.v_k - 2 D_K rho |u|_1 + (a_pair / 2)(rho^2 - d^2) (a quadratic in rho, computed
    on 0.1 degree of direction), plus ``margin``, rounded up to 1 mm (0.41 m with the defaults: the
    root is 0.4076 m; the margin keeps the query's minimum on the circle at about 0.01).  The
    ``pair_far`` query proves it (35,501 boxes with the defaults); this only picks the radius."""
    c = cert.cfg
    D, A, d = pair_drift(cert, cert.K), 0.5 * float(c.a_pair), float(c.pair_distance)
    ang = np.linspace(0.0, 2.0 * np.pi, 3601)
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    b = 2.0 * (u @ twist_envelope_vertices(cert).T).max(axis=1) + 2.0 * D * np.abs(u).sum(axis=1)
    root = (b + np.sqrt(b * b + 4.0 * A * A * d * d)) / (2.0 * A)
    return float(np.ceil((root.max() + margin) * 1000.0 - 1e-9) / 1000.0)


def pair_ring(cert: RobotCertificate, radius: Optional[float] = None) -> List[Box]:
    """Boxes of slot l's r in the through-the-policy queries: [-radius, radius]^2 minus the open
    square of half-width d / sqrt(2) (inside the disc |r| < d, where the guard holds anyway).
    radius None: rho_free (:func:`pair_free_radius`), so the square holds the disc |r| < rho_free,
    the only part ``pair_far`` leaves to the policy; a larger radius (training samples) holds it too."""
    hole = float(cert.cfg.pair_distance) / np.sqrt(2.0) * 0.999
    rho = pair_free_radius(cert)
    outer = rho if radius is None else float(radius)
    if outer < rho:
        raise ValueError(f"pair_ring: radius {outer} below rho_free {rho} leaves pairs unproven")
    if hole >= outer:
        return []
    ob = Box(np.full(2, -outer), np.full(2, outer))
    return [b for b in ob.minus_interior(Box(np.full(2, -hole), np.full(2, hole))) if np.all(b.width > 0)]


def pair_drift(cert: RobotCertificate, k: int) -> float:
    """D_k [m/s] = (k - 1) gain + eta: per-axis bound of the part of robot i's interaction drift
    that can push it towards the neighbour in slot l, plus (sampled plant) the period-mean
    deviation eta.  The paper's f_i = gain sum_j (p_i - p_j) / (|p_i - p_j| + eps) is repulsive:
    slot l's own term f_l = -gain r_l / (|r_l| + eps) gives -2 r_l.f_l >= 0, so it only helps and
    is dropped; the other k - 1 terms are bounded by gain each.  On the continuous plant the
    selection is held over the period (continuous.py), so slot l's term acts throughout it, with
    r_l(t) within 2 step_reach (0.08 m) of r_l, and r_l.r_l(t) > 0 wherever the claim is made
    (|r_l| >= d > 2 step_reach, checked by :func:`pair_coupling_report`), so its period mean
    still has r_l.fbar_l <= 0."""
    c, sysm = cert.cfg, cert.system
    eta = sampled_data_bound(sysm, c).eta if c.plant_model == "sampled" else 0.0
    return (k - 1) * float(sysm.cfg.interaction_gain) + eta


def pair_p_boxes(cert: RobotCertificate) -> List[Box]:
    """The p boxes of the pair queries.  ``pair_region``: 'push_free' (default): the boxes
    where every obstacle and wall push is exactly 0 (X_in shrunk by push_band minus every square
    grown by push_band, i.e. RobotGeometry.safe_boxes(push_band)); 'X': the operating box;
    or boxes [[x_lo, x_hi, y_lo, y_hi], ...].  (A1) needs the robots inside them."""
    reg = cert.cfg.pair_region
    if reg is None or reg == "push_free":
        return cert.geom.safe_boxes(cert.cfg.push_band)
    if reg == "X":
        return [cert.geom.X]
    return [Box(np.array([b[0], b[2]], float), np.array([b[1], b[3]], float)) for b in reg]


def agnostic_forms(role: str, s_lo: float, s_hi: float) -> List[tuple]:
    """[(name suffix, scale, clip)]: the agnostic queries that cover one role.  A fixed scale s is
    one query.  The gated leader's scale s ranges over [s_lo, s_hi = 1] (TwistCore.role_scale), and
    instead of an input s (a product s a; measured after 1500 training steps: 118,413 boxes with s as an input, against 61,467 + 7,190 for the two corner queries after a comparable run; not the same nets, so only indicative) it is
    covered by corners: for fixed (r, a), s -> twist_clamp(s a) runs along the ray s a until the
    octagon's slanted face (s = s*) and then affinely to twist_clamp(a) (twist_clamp's face map is
    affine in s for a fixed sign pattern), so the path is [s_lo a, s* a] u [s* a, twist_clamp(a)]
    with s* a in [s_lo a, a]; the condition c is affine in v for fixed r, so c > 0 at s_lo a (the
    ``_leader`` query, clipped), at a (``_leader_unclipped``) and at twist_clamp(a) (the followers'
    query, s = 1) give c > 0 on the whole path.  The followers' query must therefore be in the set
    whenever a gated leader is (build_pair_queries emits both roles)."""
    if s_hi == s_lo:
        return [("", s_lo, True)]
    if s_hi != 1.0:
        raise ValueError(f"the gated leader's scale must rise to 1, got {s_hi}")
    return [("", s_lo, True), ("_unclipped", 1.0, False)]


def build_pair_queries(cert: RobotCertificate, ks: Optional[Sequence[int]] = None,
                       agnostic: bool = False, inner_radius: Optional[float] = None) -> List[PairQuery]:
    """Per mask pattern (prefix k = 1..K present slots), present slot l and role:
    ``pair_n{k}_s{l}_{leader|follower}``
    through the policy, slot l's r in the square of :func:`pair_ring` (``inner_radius``, default
    rho_free; CEGIS trains on a larger one), the other present slots on the sensing
    square minus the hole |r|_inf < d / sqrt(2); and one policy-free ``pair_far`` for |r| >= rho_free (any k: D_K >= D_k)."""
    import itertools

    c, K = cert.cfg, cert.K
    Rc = float(cert.system.cfg.sensing_radius)
    Ec = ([-c.e_clamp] * 2, [c.e_clamp] * 2)
    # one query per role: s is the leader's scale or the followers' 1 (a zero-width input, so the
    # product s a is exact in the bounds instead of a bilinear relaxation)
    roles = [("leader", c.leader_scale), ("follower", 1.0)] if c.leader_scale != 1.0 else [("all", 1.0)]
    # the gated leader's scale rises from leader_scale (in Q) to 1 (TwistCore.role_scale); the pair
    # boxes reach outside Q, so its query takes s in [leader_scale, 1] (an input; sound, looser)
    s_lo = {role: sv for role, sv in roles}
    s_hi = {role: (1.0 if role == "leader" and c.leader_gated and c.gate is not None else sv) for role, sv in roles}
    inner = [(b.lo, b.hi) for b in pair_ring(cert, inner_radius)]
    # the other present slots: anywhere in the sensing square outside the hole |r|_inf < d / sqrt(2)
    # (under the induction every pair has |r| >= d, so those states are unreachable)
    hole = float(c.pair_distance) / np.sqrt(2.0) * 0.999
    full = [(b.lo, b.hi) for b in Box(np.full(2, -Rc), np.full(2, Rc)).minus_interior(
        Box(np.full(2, -hole), np.full(2, hole))) if np.all(b.width > 0)]
    ring_of = lambda a, b: [(x.lo, x.hi) for x in Box(np.full(2, -b), np.full(2, b)).minus_interior(  # noqa: E731
        Box(np.full(2, -a), np.full(2, a))) if np.all(x.width > 0)]
    crowd = c.pair_crowd
    if crowd is not None and not hole < crowd < Rc:
        raise ValueError(f"pair_crowd must lie in ({hole:.3f}, {Rc}), got {crowd}")
    P = [(b.lo, b.hi) for b in pair_p_boxes(cert)]
    if agnostic and not (c.pair_region is None or c.pair_region == "push_free"):
        raise ValueError("agnostic pair queries need pair_region 'push_free' (push(p) = 0 there)")
    out: List[PairQuery] = []
    for k in (ks if ks is not None else range(1, K + 1)):
        if not 1 <= k <= K:
            raise ValueError(f"k must be in 1..{K}, got {k}")
        names = ["p_x", "p_y", "e_x", "e_y"] + [f"r{j}_{a}" for j in range(k) for a in "xy"] + ["s"]
        for l in range(k):
            # slot combinations: [(suffix, [per-slot box lists])]; with pair_crowd the other slots are
            # split into 'apart' (|r|_inf >= crowd) and, as separate '_crowded' queries, the rest
            if crowd is None or k == 1:
                parts = [("", [inner if j == l else full for j in range(k)])]
            else:
                apart, near = ring_of(crowd, Rc), ring_of(hole, crowd)
                others = [j for j in range(k) if j != l]
                parts = [("", [inner if j == l else apart for j in range(k)])]
                for m in others if c.pair_crowded_queries else []:   # slot m near, before m apart, after m any
                    parts.append((f"_crowded{m}", [inner if j == l else near if j == m else
                                                   apart if j < m else full for j in range(k)]))
            for suffix, slots in parts:
                for role, sv in roles:
                    if agnostic:
                        T = ([-c.v_box] * 2, [c.v_box] * 2)
                        # exact reduction: every other slot at L-inf distance >= crowd >= agent_band
                        # has neighbour push exactly 0, and the agnostic form sees the other slots
                        # only through that push, so the query is slot l's alone (with D_k)
                        alone = suffix == "" and k > 1 and crowd is not None and crowd >= c.agent_band
                        kk, ll = (1, 0) if alone else (k, l)
                        boxes = [_cat_boxes([rb, T]) for rb in inner] if alone else \
                            [_cat_boxes(list(rb) + [T]) for rb in itertools.product(*slots)]
                        nm = ["r_x", "r_y"] if alone else [f"r{j}_{a}" for j in range(k) for a in "xy"]
                        for tail, scale, clip in agnostic_forms(role, sv, s_hi[role]):
                            m = PairAgnosticQuery(cert, kk, ll, pair_drift(cert, k), scale, clip)
                            m.origin_slot = l
                            out.append(PairQuery(f"pair_n{k}_s{l}_{role}{suffix}{tail}", "pair_barrier", k, m,
                                                 boxes, nm + ["t_x", "t_y"]))
                        continue
                    boxes = [_cat_boxes([pb, Ec] + list(rb) + [([s_lo[role]], [s_hi[role]])]) for pb in P
                             for rb in itertools.product(*slots)]
                    out.append(PairQuery(f"pair_n{k}_s{l}_{role}{suffix}", "pair_barrier", k,
                                         PairBarrierQuery(cert, k, l, pair_drift(cert, k)), boxes, names))
    # every twist, |r| >= rho_free: the whole sensing square minus the hole (the guard covers the
    # disc |r| < rho_free, which the inner square holds)
    rho = pair_free_radius(cert)
    square = Box(np.full(2, -Rc), np.full(2, Rc)).minus_interior(Box(np.full(2, -hole), np.full(2, hole)))
    out.append(PairQuery("pair_far", "pair_far", None, PairFarQuery(cert, pair_drift(cert, K), rho),
                         [(b.lo, b.hi) for b in square if np.all(b.width > 0)], ["r_x", "r_y"]))
    return out


def pair_coupling_report(cert: RobotCertificate) -> dict:
    """Upsilon_pair = -a_pair I over the potential-communication pairs: T a_pair in [0, 1], and
    the one-way potential edges (a pair's condition is split between its two robots, so a pair
    that only one of them can see is not covered)."""
    sysm, c = cert.system, cert.cfg
    comm = sysm.comm.numpy().astype(bool) & ~np.eye(sysm.q, dtype=bool)
    pairs = [(i, j) for i in range(sysm.q) for j in range(i + 1, sysm.q) if comm[i, j] and comm[j, i]]
    one_way = [(i, j) for i in range(sysm.q) for j in range(sysm.q) if i != j and comm[i, j] and not comm[j, i]]
    Ta = sysm.dt * c.a_pair
    sd = sampled_data_bound(sysm, c) if c.plant_model == "sampled" else None
    reach = sd.step_reach if sd is not None else sysm.dt * (twist_norm_bound(c.v_box, c.v_sum) +
                                                             cert.K * sysm.cfg.interaction_gain)
    slot_d, rho = c.pair_distance + 2 * reach, pair_free_radius(cert)
    # A2 from A3: a pair closer than slot_d missing from robot i's nearest-first slots means every
    # slot holds a robot at most that close, so i has two robots closer than rho_free (<= pair_crowd)
    a2_from_a3 = bool(c.pair_crowd is not None and slot_d <= rho <= c.pair_crowd)
    return {"pairs": len(pairs), "one_way_edges": one_way, "T_a_pair": Ta, "Upsilon_pair_diag": -c.a_pair,
            "pair_distance": c.pair_distance, "between_samples_distance": c.pair_distance - 2 * reach,
            "slot_assumption_distance": slot_d, "pair_free_radius": rho, "A2_implied_by_A3": a2_from_a3,
            "ok": bool(0.0 <= Ta <= 1.0 and not one_way and c.pair_distance > 2 * reach)}


def pair_condition_reference(v: np.ndarray, r: np.ndarray, d: float, a_pair: float, drift: float) -> np.ndarray:
    """Plain-numpy c(r, v) (N,) of one slot, unguarded: -2 r.v - 2 D |r|_1 + (a/2)(|r|^2 - d^2)."""
    h = np.sum(r * r, axis=1) - d * d
    return -2.0 * np.sum(r * v, axis=1) - 2.0 * drift * np.abs(r).sum(axis=1) + 0.5 * a_pair * h


def pair_assumption_stats(system, states: np.ndarray, cert: RobotCertificate, chunk: int = 50) -> dict:
    """:func:`_pair_assumption_stats` over chunks of ``chunk`` runs (memory), merged."""
    parts = [_pair_assumption_stats(system, states[i:i + chunk], cert) for i in range(0, len(states), chunk)]
    out = dict(parts[0])
    out["runs"] = sum(p["runs"] for p in parts)
    out["min_pair_distance"] = min(p["min_pair_distance"] for p in parts)
    for k in ("pair_steps_below_d", "A2_violations", "A1_robot_steps_outside_pair_region",
              "A1_pushed_robot_steps", "A1_violations", "robot_steps"):
        out[k] = sum(p[k] for p in parts)
    out["crowded_robot_steps"] = None if parts[0]["crowded_robot_steps"] is None else \
        sum(p["crowded_robot_steps"] for p in parts)
    return out


def _pair_assumption_stats(system, states: np.ndarray, cert: RobotCertificate) -> dict:
    """What the pair certificate assumes, measured on a rollout states (B, T+1, q, 3) [m, rad]:
    min centre distance; crowded_robot_steps: the (run, step, robot) with a neighbour closer than
    rho_free and another robot at L-inf distance < pair_crowd (the neighbourhoods the split leaves
    unproven, A3; None: not split); (A2) violations: a pair closer than d + 2 step_reach that is
    not in both robots' slots; (A1):
    robot-steps with p outside the push-free boxes (the coarse count: the boxes the full-policy form
    takes p in); A1_pushed_robot_steps: robot-steps where the obstacle / wall push is not zero;
    A1_violations: of those, the ones with another robot at distance < rho_free
    (:func:`pair_free_radius`).  The last is what the default (agnostic) form needs: its queries take
    v = twist_clamp(s a), the policy's twist wherever push(p) = 0, whatever p is, and ``pair_far``
    holds for every twist in the envelope, the push included, wherever |r| >= rho_free."""
    x = torch.as_tensor(states, dtype=torch.float64)
    B, T1, q, _ = x.shape
    flat = x.reshape(B * T1, q, 3)
    p = flat[..., :2]
    diff = p.unsqueeze(1) - p.unsqueeze(2)                       # (N, q, q, 2)
    dist = diff.norm(dim=-1) + torch.eye(q, dtype=x.dtype) * 1e9
    linf = diff.abs().amax(-1) + torch.eye(q, dtype=x.dtype) * 1e9
    rep = pair_coupling_report(cert)
    near = dist < rep["slot_assumption_distance"]
    idx = system.neighbourhood(flat).index                       # (N, q, K)
    seen = torch.zeros((B * T1, q, q), dtype=torch.bool)
    for s in range(idx.shape[-1]):
        j = idx[..., s]
        ok = j >= 0
        seen |= torch.nn.functional.one_hot(j.clamp(min=0), q).bool() & ok.unsqueeze(-1)
    mutual = seen & seen.transpose(1, 2)
    a2 = int((near & ~mutual).triu(1).sum())
    crowd = cert.cfg.pair_crowd
    # the pair proof goes through the policy only for a neighbour at |r| < rho_free (pair_far covers
    # the rest for every twist)
    close = dist < pair_free_radius(cert)                        # (N, q, q)
    # crowded: a close neighbour and another robot within pair_crowd (L-inf) beside it
    crowded = None if crowd is None else int((close.any(-1) & ((linf < crowd) | close).sum(-1).ge(2)).sum())
    boxes = pair_p_boxes(cert)
    inside = torch.zeros(p.shape[:2], dtype=torch.bool)
    for b in boxes:
        lo, hi = torch.as_tensor(b.lo), torch.as_tensor(b.hi)
        inside |= ((p >= lo) & (p <= hi)).all(-1)
    with torch.no_grad():
        w = cert.core.push(p.reshape(-1, 2)).reshape(p.shape)
    pushed = (w != 0).any(-1)                                    # (N, q)
    near_inner = close.any(-1)                                   # a neighbour the policy must handle
    return {"runs": B, "steps": T1 - 1, "min_pair_distance": float(dist.min()),
            "A1_pushed_robot_steps": int(pushed.sum()), "A1_violations": int((pushed & near_inner).sum()),
            "pair_steps_below_d": int((dist < cert.cfg.pair_distance).triu(1).sum()),
            "crowded_robot_steps": crowded, "A2_violations": a2,
            "A1_robot_steps_outside_pair_region": int((~inside).sum()), "robot_steps": int(B * T1 * q)}
