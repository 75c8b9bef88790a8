"""Certificate queries for the robot team (issue #6): barrier on the obstacles and
walls, Lyapunov decrease of the formation error, per role and per number of
present neighbours.

Every query is a torch module whose outputs must all be > 0 on its input boxes
(the same convention as :mod:`corwa_crown.certificate.conditions`); the margins
are subtracted inside, so "> 0" is exactly what the verifier proves.

This module holds the query modules, their boxes (:func:`build_queries`) and this
statement of what they prove.  The constants, the geometry and the shared nets are in
:mod:`corwa_crown.scenarios.robots.certificate`, the policy modules in
:mod:`corwa_crown.scenarios.robots.policy`, and plain-formula references for the tests in
:mod:`corwa_crown.scenarios.robots.reference`.

The sub-problem that is certified (read this before quoting a verdict)
-------------------------------------------------------------------------
**Plant.**  The queries are built on the forward-Euler robot model of
:mod:`corwa_crown.scenarios.robots.system` (no surrogate) and, by default, widened to cover the
continuous-time plant (next paragraph).  All robots (leader and followers) run the *same* policy
(:class:`~corwa_crown.scenarios.robots.policy.RobotPolicy`), which outputs a bounded
*world-frame* twist and turns it into wheel speeds u = W R(theta)^T (v, omega),
W = (J^T R_w^{-1}) the wheel map.
Then g_i(theta) u = R(theta) B W R(theta)^T (v, omega) = (v, omega) (B W = I,
R R^T = I; float64 round-off ~1e-15 m, checked in the tests), and because the
twist lies in the octagon |v_x|, |v_y| <= ``v_box`` = 0.72 m/s, |v_x| + |v_y| <= ``v_sum``
= 1.0 m/s (||v|| <= 0.773 m/s) and |omega| <= ``omega_max`` = 0.1 rad/s, the wheel
speeds stay <= (||v|| + L |omega|) / r = 39.6 < u_max = 40 rad/s and
||v|| < v_max = 1 m/s: neither the wheel saturation nor the speed clip
ever acts.  So, exactly, p_i+ = p_i + T (v_i + f_i), f_i the interaction drift.
The heading never enters the position dynamics under this policy, so the
certificates are over positions only.

**Continuous-time plant** (``plant_model: sampled``, the default).  With the wheel
speeds held over each period the twist rotates with the heading and f_i varies;
the period-mean velocity is v_i + fbar_i + r_i with fbar_i in D_K (convexity) and
|r_i| <= eta = T omega_max ||v||_max / 2 (1.9e-3 m/s), a bound
(:func:`~corwa_crown.scenarios.robots.margins.sampled_data_bound`).  Every drift
input below is therefore widened by eta (the followers' w by 2 eta: theirs and the
leader's), and ``barrier_unsafe`` is posed on the unsafe set grown by one period's
reach T (||v||_max + K gain) (0.043 m), so that h >= 0 at a sample keeps the
robot out of the unsafe set until the next one.  ``plant_model: euler`` drops both
(eta = 0, no growth): the forward-Euler model only.  The paper's Theorem 3 margins
e^V, e^h (cfg.e_V, e_h, subtracted below) are not needed by either reading; their
constants are computed and reported by :mod:`corwa_crown.scenarios.robots.theorem3`.

**Policy** (:class:`~corwa_crown.scenarios.robots.policy.TwistCore`), role scale s
(``leader_scale`` for the leader, 1 else):

    a = clamp(v_box tanh(gate(p) enc(feat) - (1 - gate(p)) k_prior e^ / v_box) + agent_push(r_1..r_k), +-v_box)
    v = twist_clamp(push(p) + s a)     (the octagon above; :func:`~corwa_crown.scenarios.robots.policy.twist_clamp`)

s = 1 for followers; for the leader s = leader_scale in Q, rising with the gate to 1 outside
(``leader_gated``), so it lies in [leader_scale, 1];
push: fixed obstacle / wall push (:class:`~corwa_crown.scenarios.robots.policy.SafetyPush`:
radial from each obstacle disc, per axis from each wall);
agent_push: fixed neighbour repulsion (:class:`~corwa_crown.scenarios.robots.policy.AgentPush`,
zero at L-inf distance >= agent_band); enc: the learned encoder (MLP / DeepSets / GNN);
gate(p) = 0 on the region Q (``gate``, free of every push) and 1 at distance >= gate_ramp
from it.

**Sound over-approximations inside the queries** (each makes a query harder,
never easier):
* interaction drift f_i: ||f_i|| < k_i * gain, so f_i is replaced by a free input
  d in [-k gain, k gain]^2 (k = number of present neighbours);
* barrier: the whole learned term s a is a free input in [-v_box, v_box]^2
  (policy-agnostic), and the coupling T mu_c sum_j h(p + r_j) is replaced by
  T mu_c k H with H >= h on X proven by ``barrier_hmax``; the k = K query then
  covers every k (D_k in D_K, k H <= K H), so there is one query ``barrier_decrease``;
* followers' Lyapunov: the leader's velocity v_0 = s_0 a_0 + f_0 is free in
  [-(s_0 v_box + K gain), +..]^2, valid because the follower's box P_i is chosen so
  that the leader (at p_i - o_i - e_i) lies in Q, where its push is 0 (checked:
  :meth:`~corwa_crown.scenarios.robots.certificate.RobotGeometry.push_free`;
  otherwise the bound v_box + K gain is used).

**Exact reductions** (same function on the query's boxes, cheaper to bound): in
the Lyapunov queries p lies in Q (gate = 0: encoder term off; push = 0) and every
present neighbour at L-inf distance >= lyap_min_sep >= agent_band (neighbour push
0), so the twist is v = clamp(s v_box tanh(-k_prior e / v_box)) and the queries are
posed over (e, d) (leader) or (e, w = d - v_0) (followers) only; p and the
neighbours' positions range over their boxes implicitly.  The test suite
evaluates the *full* policy (encoder, gate, pushes) at random p in P and r in the
ring and checks it against the reduced modules.

**Queries** (n = number of present neighbours, 0..K with K = M-1 slots):

| name | inputs | boxes | output > 0 |
|---|---|---|---|
| ``barrier_decrease`` (guarded) | p, a, d | X x A x D_K | h(p+) - (1 - T a_h) h(p) - T mu_c K H, p+ = p + T (clamp(push(p) + a) + d) |
| ``barrier_hmax`` | p | X | H - h(p) |
| ``barrier_unsafe`` | p | bounding squares of the discs, wall strips (in X), grown by the reach | max(-h(p) - m_unsafe, outside(p)) |
| ``barrier_safe`` | p | boxes covering S_0 (see below) | h(p) - eps0 |
| ``lyap_leader_n{k}`` (guarded) | e, d | E_L x D_k | (1 - T a_V) V(e) + T delta - V(e+), e+ = e + T (v + d) |
| ``lyap_follower{i}_n{k}`` (guarded) | e, w | E_L x W_k | same, e+ = e + T (v + w), W_k = D_k - V_0 |
| ``lyap_level`` | e | ring E_big minus int E_L | V(e) - b |
| ``lyap_goal`` | e | E_L minus int G_e | V(e) - c,  c = delta / a_V |
| ``lyap_reach_n{k}`` (guarded) | e, d | E_R x D_k | V(e) - V(e+) - T reach_rate, e+ as for the leader |
| ``lyap_reach_level`` | e | ring E_big' minus int E_R | V(e) - reach_level |

(``agnostic_barrier=False`` instead gives ``barrier_n{k}`` over (p, e^, r_1..r_k, d, s)
through the trained encoder.)  "Guarded": barrier: max(out, -h(p)), so the
inequality is claimed where h(p) >= 0; Lyapunov: max(out, V(e) - b), claimed on
{V <= b}; reach: max(out, b - V(e)), claimed where V(e) >= b.  E_R = [-reach_box,
reach_box]^2 (target + E_R lies in Q, so the reduction holds there too); E_big' =
[-reach_level/eps_V, reach_level/eps_V]^2.  X: the operating box (x, y); X_in: X shrunk by ``wall``; unsafe set U =
the obstacle discs u (X minus X_in); outside(p) > 0 iff p is off U grown by the reach (so
``barrier_unsafe`` claims h < -m_unsafe exactly on the grown U, its boxes covering it);
h = min(wall distance - h_margin, (|p - c|^2 - (R + h_margin)^2) / (2 (R + h_margin)) per disc)
(the Euclidean distance to the grown disc near its rim); S_0 =
positions at L-inf distance >= ``safe_margin`` from every disc's bounding square and from the
boundary of X_in (initial positions must lie there; a subset of the Euclidean one).  P_L (leader): the arrival
box; P_i (follower i): (Q shrunk by e_box) + o_i, cut to Q; E_L = [-e_box, e_box]^2;
G_e = [-goal, goal]^2; E_big = [-b/eps_V, b/eps_V]^2 (V(e) >= eps_V |e|_1 by
construction of LyapunovNet, so {V <= b} lies inside E_big anyway).

**What an all-unsat set proves** (shared nets, any team size, any neighbourhood
sequence, Lambda = diag(-a_V) plus any lam_c >= 0 off the diagonal, Upsilon =
diag(-a_h) plus mu_c on every present neighbour, with 0 <= T a_h, T a_V <= 1):
1. Safety: if every robot starts in S_0, then h(p_i(k)) >= 0 for every robot and
   every k, hence no robot ever enters an obstacle disc or leaves
   X_in.  Induction: all h >= 0 at k puts every p_i in X_in (barrier_unsafe), so
   robot i's step is covered by barrier_decrease (its learned term lies in A, its
   drift, plus the sampled-data deviation, in D_K widened by eta); with barrier_hmax,
   h_i(k+1) >= (1 - T a_h) h_i(k) + T mu_c sum_j h_j(k) >= 0.  p_i(k+1) stays in X
   because one step moves at most the reach 0.043 m < ``wall``, and (sampled) p_i(s)
   between samples lies within the reach of p_i(k), outside the unsafe set because
   p_i(k) is outside its grown copy.  This holds for every encoder.
2. Formation (reach to a level set, conditional): whenever robot i is in its box
   (P_L / P_i) with V(e_i) <= b, V(e_i+) <= (1 - T a_V) V(e_i) + T delta <= b
   (coupling terms lam_c V_j >= 0 only enlarge the right-hand side); by
   lyap_level, e_i+ stays in E_L.  So if robot i stays in its box from step k0 on
   with V(e_i(k0)) <= b, then V(e_i(k)) <= c + (1 - T a_V)^(k - k0) (b - c) and, by
   lyap_goal, e_i(k) enters G_e.  Both need every present neighbour at L-inf
   distance >= lyap_min_sep.  Inside Q the policy is the fixed prior, so these
   verdicts hold for every encoder too.
3. Leader reach (``lyap_reach_*``): if the leader has V(e) <= reach_level (which puts
   e in E_R, by lyap_reach_level, so p in Q) and every present neighbour is at L-inf
   distance >= lyap_min_sep, then V drops by at least T reach_rate per step while
   V > b, so V(e) <= b within (reach_level - b) / (T reach_rate) steps (3280 with the
   defaults, 164 s), and 2. applies from then on (target + E_L lies in P_L, checked in
   the tests).  This extends the leader's proven region of attraction from
   {V <= b} (|e| <= ~0.9 m) to {V <= reach_level} (|e| up to ~3 m).
   **Not proven**: that the robots reach
   their boxes and stay there (observed in simulation only; for the leader, reaching
   the reach region through the obstacle field), anything about
   inter-robot collisions beyond what the pair queries of
   :mod:`corwa_crown.scenarios.robots.pair_barrier` (issue #16, on by default, through the learned
   neighbour push) prove under their measured assumptions A1-A3, and anything while a
   robot is outside its box.
A single sat / timeout / unknown query means the corresponding statement is not
proven; barrier and Lyapunov statements are independent of each other.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from .policy import _max, _min
from ...systems.base import Box
from .system import RobotTeamSystem
from .margins import sampled_data_bound
from .certificate import RobotCertificate


# -- query modules -------------------------------------------------------------------------------------
def _slot_feat(p: torch.Tensor, e: torch.Tensor, rs: List[torch.Tensor], K: int) -> torch.Tensor:
    """feat with the k = len(rs) present slots first, constant zeros / mask 0 after."""
    zero = p[:, 0:1] * 0.0
    one = zero + 1.0
    parts = [p, e] + list(rs) + [zero, zero] * (K - len(rs)) + [one] * len(rs) + [zero] * (K - len(rs))
    return torch.cat(parts, dim=1)


def prior_twist(core, e: torch.Tensor, scale: float, v_box: float, K: int) -> torch.Tensor:
    """The policy's twist (N, 2) where the reduced Lyapunov / reach queries live (p in the
    push-free gate region Q, every neighbour at L-inf distance >= agent_band): there the
    encoder, the pushes and the neighbours drop out, v = clamp(s a(e)), which depends on the
    formation error e (N, 2) only."""
    zero = e * 0.0
    feat = _slot_feat(zero, e, [], K)
    return core.clamp(scale * core.learned(feat, False, False))


class _Query(nn.Module):
    n_out = 1

    def __init__(self, cert: RobotCertificate, k: int = 0) -> None:
        super().__init__()
        self.core, self.V, self.h = cert.core, cert.V, cert.h
        self.cfg, self.K, self.k = cert.cfg, cert.K, int(k)
        self.T = float(cert.system.dt)
        self.blind = cert.blind

    #: True when the output does not depend on the learned policy weights (only on h,
    #: the fixed push and the constants), so a verdict can be shared between encoders
    policy_free = False
    #: False for modules that never evaluate core.enc / core.agent (their weights then stay out
    #: of the fingerprint, so e.g. every encoder variant shares one verdict)
    reads_encoder = True

    def rs(self, z: torch.Tensor, a: int) -> List[torch.Tensor]:
        return [z[:, a + 2 * j:a + 2 * j + 2] for j in range(self.k)]

    use_enc = True
    use_agent = True

    def twist(self, p, e, rs, scale=1.0):
        return self.core(_slot_feat(p, e, [] if self.blind else rs, self.K), scale, self.use_enc, self.use_agent)


class BarrierQuery(_Query):
    """agnostic: z = (p, a, d); else z = (p, e^, r_1..r_k, d, s) ->
    max(h(p+) - (1 - T a_h) h(p) - T mu_c k H - T e_h, -h(p)),  p+ = p + T (v + d).

    H is the bound H >= h proven by ``barrier_hmax`` (so T mu_c k H >= T mu_c sum_j h(p + r_j)
    for every present neighbour: the coupled condition follows, and the query does not
    need the neighbours' positions).  agnostic=True: the second input pair is not e^ but a
    free a in [-v_box, v_box]^2 standing for the whole learned term s * a(feat) (which lies
    in that box whatever the weights, the role scale and the neighbours), so
    v = clamp(push(p) + a): a proof then holds for *every* policy of this form, whatever
    its encoder, and for both roles.  Not agnostic: v = core(feat, s), s in
    [leader_scale, 1]."""

    def __init__(self, cert: RobotCertificate, k: int = 0, agnostic: bool = False, h_max: float = 0.0) -> None:
        super().__init__(cert, k)
        self.agnostic = bool(agnostic)
        self.h_max = float(h_max)
        self.policy_free = self.agnostic

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        c, T, k = self.cfg, self.T, self.k
        p = z[:, 0:2]
        if self.agnostic:
            d = z[:, 4:6]
            v = self.core.clamp(self.core.push(p) + z[:, 2:4])
        else:
            e, rs = z[:, 2:4], self.rs(z, 4)
            d, s = z[:, 4 + 2 * k:6 + 2 * k], z[:, 6 + 2 * k:7 + 2 * k]
            v = self.twist(p, e, rs, s)
        hp = self.h(p)
        out = self.h(p + T * (v + d)) - (1.0 - T * c.a_h) * hp - T * (c.mu_c * k * self.h_max + c.e_h)
        return _max(out, -hp)


class LyapunovQuery(_Query):
    """Leader: z = (p, e, r_1..r_k, d); follower: z = (p, e, r_1..r_k, d, v_0) ->
    max((1 - T a_V) V(e) + T delta - T e_V - V(e+), V(e) - b),
    e+ = e + T (v + d) (leader, v = core(feat, leader_scale)) or e + T (v + d - v_0)."""

    def __init__(self, cert: RobotCertificate, k: int, leader: bool, p_box: Optional[Box] = None) -> None:
        super().__init__(cert, k)
        self.leader = bool(leader)
        c = self.cfg
        # Exact simplifications on this query's boxes (the same function there, cheaper to bound):
        # the gated encoder term is exactly 0 while p is in Q, and the neighbour push is exactly
        # 0 when every present neighbour is at L-inf distance >= lyap_min_sep >= agent_band.
        if c.gate is not None and p_box is not None:
            Q = Box(np.array([c.gate[0], c.gate[2]]), np.array([c.gate[1], c.gate[3]]))
            self.use_enc = not Q.contains_box(p_box)
        self.use_agent = not (c.lyap_min_sep >= c.agent_band)
        # reduced: on the query's boxes the output does not depend on p or the neighbours at
        # all (encoder gated off, neighbour push off, obstacle / wall push exactly 0 on p_box),
        # so the query is posed over z = (e, d) (leader) or z = (e, w) with w = d - v_0 (follower;
        # d and v_0 only enter through d - v_0, and the difference of two independent boxes
        # ranges over exactly the box with summed half-widths); p and r_j enter as constants
        # (p_box's centre, r_j = 0), which give the same twist as every p in p_box, r_j in the ring.
        self.reduced = bool(p_box is not None and not self.use_enc and not self.use_agent
                            and cert.geom.push_free(p_box, c.push_band))
        self.p_ref = tuple(float(v) for v in p_box.centre) if p_box is not None else (0.0, 0.0)
        self.p_box = p_box
        self.sensing_radius = float(cert.system.cfg.sensing_radius)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        c, T, k = self.cfg, self.T, self.k
        s0 = c.leader_scale if self.leader else 1.0   # the role's scale in Q, where reduced queries live
        if self.reduced:   # push(p) = 0 on p_box: v = clamp(s a), a without encoder / neighbour push
            e, d = z[:, 0:2], z[:, 2:4]
            v0 = None if self.leader else d * 0.0   # follower: d already holds w = d - v_0
            v = prior_twist(self.core, e, s0, c.v_box, self.K)
        else:
            p, e = z[:, 0:2], z[:, 2:4]
            rs = self.rs(z, 4)
            d = z[:, 4 + 2 * k:6 + 2 * k]
            v0 = None if self.leader else z[:, 6 + 2 * k:8 + 2 * k]
            # the role's scale at p: the gated leader's is leader_scale only inside Q
            v = self.twist(p, e, rs, self.core.role_scale(p, self.leader))
        e_next = e + T * (v + d) if self.leader else e + T * (v + d - v0)
        return self.condition(self.V(e), self.V(e_next))

    def condition(self, ve: torch.Tensor, ve_next: torch.Tensor) -> torch.Tensor:
        c, T = self.cfg, self.T
        out = (1.0 - T * c.a_V) * ve + (T * c.delta - T * c.e_V) - ve_next
        return _max(out, ve - c.b)


class ReachQuery(LyapunovQuery):
    """The leader's reach from E_R into {V <= b}: same inputs and step as the leader's
    LyapunovQuery, output max(V(e) - V(e+) - T reach_rate - T e_V, b - V(e)): V drops
    by at least T reach_rate per step wherever V > b."""

    def __init__(self, cert: RobotCertificate, k: int, p_box: Box) -> None:
        super().__init__(cert, k, True, p_box)

    def condition(self, ve: torch.Tensor, ve_next: torch.Tensor) -> torch.Tensor:
        c, T = self.cfg, self.T
        return _max(ve - ve_next - (T * c.reach_rate + T * c.e_V), c.b - ve)


class BarrierMaxQuery(_Query):
    """H - h(p) on X: the upper bound of h that the barrier queries use for the coupling."""
    policy_free = True

    def __init__(self, cert: RobotCertificate, h_max: float) -> None:
        super().__init__(cert)
        self.h_max = float(h_max)

    def forward(self, z):
        return self.h_max - self.h(z)


class BarrierUnsafeQuery(_Query):
    """z = p (N, 2) -> max(-h(p) - m_unsafe, outside(p)) (N, 1), where outside(p) > 0 iff p is
    outside the unsafe set grown by ``grow``: min(min over discs of |p - c|^2 - (R + grow)^2,
    distance of p inside X_in shrunk by grow).  So "> 0 on a box" says exactly "h < -m_unsafe at
    every point of the box that lies in the grown unsafe set", and the boxes (the discs'
    bounding squares and the wall strips, :meth:`RobotGeometry.unsafe_boxes`) cover that set:
    the squares' corners outside the discs are dropped by the module, not by the boxes."""
    policy_free = True

    def __init__(self, cert: RobotCertificate, grow: float = 0.0) -> None:
        super().__init__(cert)
        self.grow = float(grow)
        g = cert.geom
        self.discs = [(float(cx), float(cy), float(r)) for cx, cy, r in g.discs]
        self.inner = (g.X_in.lo + self.grow, g.X_in.hi - self.grow)

    def forward(self, z):
        x, y = z[:, 0:1], z[:, 1:2]
        lo, hi = self.inner
        out = _min(_min(x - float(lo[0]), float(hi[0]) - x), _min(y - float(lo[1]), float(hi[1]) - y))
        for cx, cy, r in self.discs:
            dx, dy = x - cx, y - cy
            out = _min(out, dx * dx + dy * dy - (r + self.grow) ** 2)
        return _max(-self.h(z) - self.cfg.unsafe_margin, out)


class BarrierSafeQuery(_Query):
    policy_free = True

    def forward(self, z):
        return self.h(z) - self.cfg.eps0


class LevelQuery(_Query):
    """V(e) - level (level = b for lyap_level, c for lyap_goal, reach_level)."""
    policy_free = True

    def __init__(self, cert: RobotCertificate, level: float) -> None:
        super().__init__(cert)
        self.level = float(level)

    def forward(self, z):
        return self.V(z) - self.level


@dataclass
class RobotQuery:
    """One local query: name, kind, neighbour count k (None where it does not apply),
    module (outputs must be > 0), boxes [(lo, hi)], input names."""

    name: str
    kind: str
    k: Optional[int]
    module: nn.Module
    boxes: List[Tuple[np.ndarray, np.ndarray]]
    input_names: List[str]

    @property
    def n_in(self) -> int:
        return len(self.input_names)

    def sample(self, n: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        from ...certificate.domains import sample_boxes
        return sample_boxes([Box(lo, hi) for lo, hi in self.boxes], n, generator, torch.float32)

    n_out = 1

    @property
    def tags(self) -> dict:
        return {"k": self.k}

    def spec(self):
        from ...certificate.query import query_spec
        return query_spec(self)

    def fingerprint_material(self) -> bytes:
        """What the query's output depends on, for the one query fingerprint
        (corwa_crown.certificate.query): module class and flags, every constant of the
        certificate config, the obstacle geometry, the neighbour count and the module's
        parameters and buffers (the encoder's weights left out only for modules that never
        evaluate it, the h net's for reduced and level queries, and the dead layers of
        zeroed MLPs).  It names no team size, so the queries of a larger team with the
        same constants and nets are, by fingerprint, the smaller team's."""
        import hashlib

        from ...certificate.query import dead_prefixes

        m = self.module
        reduced = bool(getattr(m, "reduced", False))
        skip_enc = bool(getattr(m, "policy_free", False) or reduced or not getattr(m, "reads_encoder", True))
        # the learned neighbour push: read only by modules that run the twist with use_agent, and
        # by the pair modules (which are not policy_free while the push is learned)
        skip_agent = bool(getattr(m, "policy_free", False) or reduced or not getattr(m, "use_agent", True))
        skip_h = reduced or self.kind in ("lyap_level", "lyap_goal", "lyap_reach_level")
        hsh = hashlib.sha256()
        flags = {k: getattr(m, k, None) for k in ("agnostic", "leader", "reduced", "use_enc", "use_agent", "blind",
                                                  "h_max", "level", "k", "K", "T", "grow")}
        if not reduced:
            flags["p_ref"] = getattr(m, "p_ref", None)
        # every constant of the config, also for reduced queries: a hand-picked subset would
        # let two queries that differ in a constant the subset forgot share one verdict
        hsh.update(repr((type(m).__name__, self.kind, self.k, flags, repr(m.cfg), repr(m.core.push.geom.squares),
                         repr(m.core.push.geom.X), repr(m.core.push.geom.X_in))).encode())
        dead = dead_prefixes(m)
        for name, t in sorted(m.state_dict().items()):
            if (skip_enc and name.startswith("core.enc.")) or (skip_h and name.startswith("h.")) or \
                    (skip_agent and name.startswith("core.agent.")):
                continue
            if any(name.startswith(d) for d in dead):
                continue
            hsh.update(name.encode())
            t = t.detach().cpu().contiguous()
            if t.is_floating_point():
                t = t + 0.0   # -0.0 -> +0.0: equal values, equal bytes (a zeroed layer keeps its signs)
            hsh.update(t.numpy().tobytes())
        return hsh.digest()


def _cat_boxes(parts: Sequence[Tuple[Sequence[float], Sequence[float]]]) -> Tuple[np.ndarray, np.ndarray]:
    return (np.concatenate([np.asarray(a, np.float64) for a, _ in parts]),
            np.concatenate([np.asarray(b, np.float64) for _, b in parts]))


def h_upper_bound(cert: RobotCertificate, n: int = 401) -> float:
    """A candidate H >= h on X from a grid (plus 0.05 and rounding up to 0.01): an
    *estimate*, which the ``barrier_hmax`` query then proves (or refutes)."""
    X = cert.geom.X
    gx, gy = np.meshgrid(np.linspace(X.lo[0], X.hi[0], n), np.linspace(X.lo[1], X.hi[1], max(3, n // 2)))
    pts = torch.tensor(np.stack([gx.ravel(), gy.ravel()], 1), dtype=torch.float32)
    with torch.no_grad():
        hm = float(cert.h(pts).max())
    return float(np.ceil((hm + 0.05) * 100.0) / 100.0)


def follower_regions(cert: RobotCertificate) -> List[Tuple[int, Box, float]]:
    """(i, P_i, v0) per follower: the position box of its Lyapunov queries and the bound
    on the leader's velocity components there.

    With a gate region Q: P_i = (Q shrunk by e_box, shifted by the offset o_i) cap Q, so
    that the leader, at p_i - o_i - e_i with |e_i| <= e_box, lies in Q.  If Q is free of
    every push (checked), the leader's velocity there is s_0 a + d_0, so
    v0 = leader_scale v_box + K gain; otherwise (or without Q: P_i = the arrival box)
    v0 = v_box + K gain, which holds everywhere."""
    c, sysm, g = cert.cfg, cert.system, cert.geom
    Kg = cert.K * float(sysm.cfg.interaction_gain)
    out = []
    for i in range(1, sysm.q):
        o = np.asarray(sysm.cfg.formation_offsets[i - 1], dtype=np.float64)
        if c.gate is not None:
            Q = Box(np.array([c.gate[0], c.gate[2]]), np.array([c.gate[1], c.gate[3]]))
            P = Box(Q.lo + c.e_box + o, Q.hi - c.e_box + o).intersect(Q)
            if P is None or not np.all(P.width > 0):
                raise ValueError(f"follower {i}: the gate region is too small for e_box = {c.e_box}")
        else:
            P = Box(np.array([c.arrival[0], c.arrival[2]]), np.array([c.arrival[1], c.arrival[3]]))
        lead = Box(P.lo - o - c.e_box, P.hi - o + c.e_box)
        fast = not g.push_free(lead, c.push_band)
        out.append((i, P, (c.v_box if fast else c.leader_scale * c.v_box) + Kg))
    return out


def build_queries(cert: RobotCertificate, kinds: Optional[Sequence[str]] = None,
                  agnostic_barrier: bool = False) -> List[RobotQuery]:
    """Every query of the robot certificate (see the module docstring), in a fixed order.
    kinds: subset of ('barrier', 'barrier_hmax', 'barrier_unsafe', 'barrier_safe',
    'lyap_leader', 'lyap_follower', 'lyap_level', 'lyap_goal', 'lyap_reach', 'lyap_reach_level')."""
    c, sysm, g = cert.cfg, cert.system, cert.geom
    K, Rc, gain = cert.K, float(sysm.cfg.sensing_radius), float(sysm.cfg.interaction_gain)
    want = set(kinds) if kinds is not None else None
    ok = lambda kind: want is None or kind in want  # noqa: E731
    X = (g.X.lo, g.X.hi)
    Ec = ([-c.e_clamp] * 2, [c.e_clamp] * 2)
    EL = ([-c.e_box] * 2, [c.e_box] * 2)
    PL = ([c.arrival[0], c.arrival[2]], [c.arrival[1], c.arrival[3]])
    R = ([-Rc] * 2, [Rc] * 2)
    ring = Box(np.full(2, -Rc), np.full(2, Rc)).minus_interior(Box(np.full(2, -c.lyap_min_sep), np.full(2, c.lyap_min_sep)))
    ring = [(b.lo, b.hi) for b in ring]
    fol = follower_regions(cert) if ok("lyap_follower") else []
    # continuous plant: every drift input widened by eta, the unsafe set grown by one period's reach
    sd = sampled_data_bound(sysm, c) if c.plant_model == "sampled" else None
    eta, reach = (sd.eta, sd.step_reach) if sd is not None else (0.0, 0.0)
    h_max = h_upper_bound(cert) if c.mu_c > 0 and (ok("barrier") or ok("barrier_hmax")) else 0.0
    out: List[RobotQuery] = []
    rn = lambda k: [f"r{j}_{a}" for j in range(k) for a in "xy"]  # noqa: E731
    if ok("barrier") and agnostic_barrier:
        # one query for every neighbour count: D_k lies in D_K and T mu_c k H <= T mu_c K H,
        # so the k = K inequality implies the k < K ones (same p, a, d)
        A = ([-c.v_box] * 2, [c.v_box] * 2)
        D = ([-(K * gain + eta)] * 2, [K * gain + eta] * 2)
        out.append(RobotQuery("barrier_decrease", "barrier", K, BarrierQuery(cert, K, True, h_max),
                              [_cat_boxes([X, A, D])], ["p_x", "p_y", "a_x", "a_y", "d_x", "d_y"]))
    for k in range(K + 1):
        D = ([-(k * gain + eta)] * 2, [k * gain + eta] * 2)
        if ok("barrier") and not agnostic_barrier:
            bx = _cat_boxes([X, Ec] + [R] * k + [D, ([c.leader_scale], [1.0])])
            names = ["p_x", "p_y", "e_x", "e_y"] + rn(k) + ["d_x", "d_y", "s"]
            out.append(RobotQuery(f"barrier_n{k}", "barrier", k, BarrierQuery(cert, k, False, h_max), [bx], names))
        combos = list(itertools.product(ring, repeat=k))
        if ok("lyap_leader"):
            m = LyapunovQuery(cert, k, True, Box(np.asarray(PL[0], float), np.asarray(PL[1], float)))
            if m.reduced:
                bx, names = [_cat_boxes([EL, D])], ["e_x", "e_y", "d_x", "d_y"]
            else:
                bx = [_cat_boxes([PL, EL] + list(cb) + [D]) for cb in combos]
                names = ["p_x", "p_y", "e_x", "e_y"] + rn(k) + ["d_x", "d_y"]
            out.append(RobotQuery(f"lyap_leader_n{k}", "lyap_leader", k, m, bx, names))
        if ok("lyap_reach") and c.reach_box > 0:
            PR = Box(np.asarray(sysm.cfg.target, float) - c.reach_box, np.asarray(sysm.cfg.target, float) + c.reach_box)
            m = ReachQuery(cert, k, PR)
            ER = ([-c.reach_box] * 2, [c.reach_box] * 2)
            if m.reduced:
                bx, names = [_cat_boxes([ER, D])], ["e_x", "e_y", "d_x", "d_y"]
            else:
                bx = [_cat_boxes([(PR.lo, PR.hi), ER] + list(cb) + [D]) for cb in combos]
                names = ["p_x", "p_y", "e_x", "e_y"] + rn(k) + ["d_x", "d_y"]
            out.append(RobotQuery(f"lyap_reach_n{k}", "lyap_reach", k, m, bx, names))
        for i, P, v0 in fol:
            v0 = v0 + eta   # the leader's own period-mean deviation
            V0 = ([-v0] * 2, [v0] * 2)
            m = LyapunovQuery(cert, k, False, P)
            if m.reduced:
                w = k * gain + eta + v0
                bx, names = [_cat_boxes([EL, ([-w] * 2, [w] * 2)])], ["e_x", "e_y", "w_x", "w_y"]
            else:
                bx = [_cat_boxes([(P.lo, P.hi), EL] + list(cb) + [D, V0]) for cb in combos]
                names = ["p_x", "p_y", "e_x", "e_y"] + rn(k) + ["d_x", "d_y", "v0_x", "v0_y"]
            out.append(RobotQuery(f"lyap_follower{i}_n{k}", "lyap_follower", k, m, bx, names))
    if ok("barrier_hmax") and c.mu_c > 0:
        out.append(RobotQuery("barrier_hmax", "barrier_hmax", None, BarrierMaxQuery(cert, h_max), [X], ["p_x", "p_y"]))
    if ok("barrier_unsafe"):
        out.append(RobotQuery("barrier_unsafe", "barrier_unsafe", None, BarrierUnsafeQuery(cert, reach),
                              [(b.lo, b.hi) for b in g.unsafe_boxes(reach)], ["p_x", "p_y"]))
    if ok("barrier_safe"):
        out.append(RobotQuery("barrier_safe", "barrier_safe", None, BarrierSafeQuery(cert),
                              [(b.lo, b.hi) for b in g.safe_boxes(c.safe_margin)], ["p_x", "p_y"]))
    if ok("lyap_level"):
        big = max(c.b / cert.V.eps, c.e_box) * 1.0
        ring = Box(np.full(2, -big), np.full(2, big)).minus_interior(Box(np.full(2, -c.e_box), np.full(2, c.e_box)))
        ring = [b for b in ring if np.all(b.width > 0)] or [Box(np.full(2, c.e_box), np.full(2, c.e_box))]
        out.append(RobotQuery("lyap_level", "lyap_level", None, LevelQuery(cert, c.b),
                              [(b.lo, b.hi) for b in ring], ["e_x", "e_y"]))
    if ok("lyap_reach_level") and c.reach_box > 0:
        big = max(c.reach_level / cert.V.eps, c.reach_box)
        ring = Box(np.full(2, -big), np.full(2, big)).minus_interior(Box(np.full(2, -c.reach_box),
                                                                         np.full(2, c.reach_box)))
        out.append(RobotQuery("lyap_reach_level", "lyap_reach_level", None, LevelQuery(cert, c.reach_level),
                              [(b.lo, b.hi) for b in ring if np.all(b.width > 0)], ["e_x", "e_y"]))
    if ok("lyap_goal"):
        rest = Box(np.full(2, -c.e_box), np.full(2, c.e_box)).minus_interior(Box(np.full(2, -c.goal), np.full(2, c.goal)))
        out.append(RobotQuery("lyap_goal", "lyap_goal", None, LevelQuery(cert, c.c),
                              [(b.lo, b.hi) for b in rest], ["e_x", "e_y"]))
    return out


def initial_positions_safe(system: RobotTeamSystem, cert: RobotCertificate) -> bool:
    """Do all initial boxes (positions) lie inside the union of the barrier_safe boxes?
    (Checked on each initial box's corners and a lattice; the boxes are axis-aligned
    and S_0's boxes are a grid decomposition, so a lattice with the box edges suffices.)"""
    boxes = cert.geom.safe_boxes(cert.cfg.safe_margin)
    for i in range(system.q):
        ib = system.initial_box(i)
        xs = np.linspace(ib.lo[0], ib.hi[0], 5)
        ys = np.linspace(ib.lo[1], ib.hi[1], 5)
        pts = np.array([[a, b] for a in xs for b in ys])
        inside = np.zeros(len(pts), dtype=bool)
        for b in boxes:
            inside |= b.contains(pts)
        if not inside.all():
            return False
    return True


def query_table(queries: Sequence[RobotQuery]) -> Dict[str, dict]:
    """name -> {kind, k, n_in, n_boxes} (for reports)."""
    return {q.name: {"kind": q.kind, "k": q.k, "n_in": q.n_in, "n_boxes": len(q.boxes)} for q in queries}
