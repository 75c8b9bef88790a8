"""Certificate queries for the robot team (issue #6): barrier on the obstacles and
walls, Lyapunov decrease of the formation error, per role and per number of
present neighbours.

Every query is a torch module whose outputs must all be > 0 on its input boxes
(the same convention as :mod:`corwa_crown.certificate.conditions`); the margins
are subtracted inside, so "> 0" is exactly what the verifier proves.

The sub-problem that is certified (read this before quoting a verdict)
-------------------------------------------------------------------------
**Plant.**  The exact forward-Euler robot plant of :mod:`corwa_crown.systems.robots`
(no surrogate).  All robots (leader and followers) run the *same* policy
(:class:`RobotPolicy`), which outputs a bounded *world-frame* twist and turns it
into wheel speeds u = W R(theta)^T (v, omega), W = (J^T R_w^{-1}) the wheel map.
Then g_i(theta) u = R(theta) B W R(theta)^T (v, omega) = (v, omega) (B W = I,
R R^T = I; float64 round-off ~1e-15 m, checked in the tests), and because
|v_x|, |v_y| <= ``v_box`` = 0.5 m/s and |omega| <= ``omega_max`` = 0.4 rad/s the
wheel speeds stay <= (||v|| + L |omega|) / r = 39.4 < u_max = 40 rad/s and
||v|| <= 0.71 < v_max = 1 m/s: neither the wheel saturation nor the speed clip
ever acts.  So, exactly, p_i+ = p_i + T (v_i + f_i), f_i the interaction drift.
e^V = e^h = 0: no surrogate error margin is needed, because the certified model
*is* the plant.  (train/surrogate.py's eps-hat is a grid maximum: an *estimate*,
not a bound; it is therefore not used for any verdict.)  The heading never
enters the position dynamics under this policy, so the certificates are over
positions only.

**Policy** (:class:`TwistCore`), role scale s (``leader_scale`` for the leader, 1 else):

    a = clamp(v_box tanh(gate(p) enc(feat) - (1 - gate(p)) k_prior e^ / v_box) + agent_push(r_1..r_k), +-v_box)
    v = clamp(push(p) + s a, +-v_box)

push: fixed obstacle / wall push (:class:`SafetyPush`); agent_push: fixed
neighbour repulsion (:class:`AgentPush`, zero at L-inf distance >= agent_band);
enc: the learned encoder (MLP / DeepSets / GNN); gate(p) = 0 on the region Q
(``gate``, free of every push) and 1 at distance >= gate_ramp from it.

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
  :meth:`RobotGeometry.push_free`; otherwise the bound v_box + K gain is used).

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
| ``barrier_unsafe`` | p | obstacle squares, wall strips (in X) | -h(p) - m_unsafe |
| ``barrier_safe`` | p | boxes covering S_0 (see below) | h(p) - eps0 |
| ``lyap_leader_n{k}`` (guarded) | e, d | E_L x D_k | (1 - T a_V) V(e) + T delta - V(e+), e+ = e + T (v + d) |
| ``lyap_follower{i}_n{k}`` (guarded) | e, w | E_L x W_k | same, e+ = e + T (v + w), W_k = D_k - V_0 |
| ``lyap_level`` | e | ring E_big minus int E_L | V(e) - b |
| ``lyap_goal`` | e | E_L minus int G_e | V(e) - c,  c = delta / a_V |

(``agnostic_barrier=False`` instead gives ``barrier_n{k}`` over (p, e^, r_1..r_k, d, s)
through the trained encoder.)  "Guarded": barrier: max(out, -h(p)), so the
inequality is claimed where h(p) >= 0; Lyapunov: max(out, V(e) - b), claimed on
{V <= b}.  X: the operating box (x, y); X_in: X shrunk by ``wall``; unsafe set U =
obstacle bounding squares (they cover the discs) u (X minus X_in); S_0 =
positions at L-inf distance >= ``safe_margin`` from every square and from the
boundary of X_in (initial positions must lie there).  P_L (leader): the arrival
box; P_i (follower i): (Q shrunk by e_box) + o_i, cut to Q; E_L = [-e_box, e_box]^2;
G_e = [-goal, goal]^2; E_big = [-b/eps_V, b/eps_V]^2 (V(e) >= eps_V |e|_1 by
construction of LyapunovNet, so {V <= b} lies inside E_big anyway).

**What an all-unsat set proves** (shared nets, any team size, any neighbourhood
sequence, Lambda = diag(-a_V) plus any lam_c >= 0 off the diagonal, Upsilon =
diag(-a_h) plus mu_c on every present neighbour, with 0 <= T a_h, T a_V <= 1):
1. Safety: if every robot starts in S_0, then h(p_i(k)) >= 0 for every robot and
   every k, hence no robot ever enters an obstacle's bounding square or leaves
   X_in.  Induction: all h >= 0 at k puts every p_i in X_in (barrier_unsafe), so
   robot i's step is covered by barrier_decrease (its learned term lies in A, its
   drift in D_K); with barrier_hmax, h_i(k+1) >= (1 - T a_h) h_i(k) +
   T mu_c sum_j h_j(k) >= 0.  p_i(k+1) stays in X because one step moves at
   most T (v_box + K gain) = 0.03 m < ``wall``.  This holds for every encoder.
2. Formation (reach to a level set, conditional): whenever robot i is in its box
   (P_L / P_i) with V(e_i) <= b, V(e_i+) <= (1 - T a_V) V(e_i) + T delta <= b
   (coupling terms lam_c V_j >= 0 only enlarge the right-hand side); by
   lyap_level, e_i+ stays in E_L.  So if robot i stays in its box from step k0 on
   with V(e_i(k0)) <= b, then V(e_i(k)) <= c + (1 - T a_V)^(k - k0) (b - c) and, by
   lyap_goal, e_i(k) enters G_e.  Both need every present neighbour at L-inf
   distance >= lyap_min_sep.  Inside Q the policy is the fixed prior, so these
   verdicts hold for every encoder too.  **Not proven**: that the robots reach
   their boxes and stay there (observed in simulation only), anything about
   inter-robot collisions (the neighbour push keeps them apart in simulation; a
   pair distance is not a box in one agent's coordinates), and anything while a
   robot is outside its box.
A single sat / timeout / unknown query means the corresponding statement is not
proven; barrier and Lyapunov statements are independent of each other.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ..nets.barrier import BarrierNet
from ..nets.encoders import SlotLayout, make_encoder
from ..nets.lyapunov import LyapunovNet
from ..systems.base import Box
from ..systems.robots import RobotTeamSystem, wheels_from_body


# -- relu-only primitives (CROWN-friendly) ---------------------------------------------
def _absd(v: torch.Tensor, c: float) -> torch.Tensor:
    """|v - c| as relu(v - c) + relu(c - v).  Written with the constant on both sides on
    purpose: auto_LiRPA 0.3 bounds relu(-(v + a)) (a Neg node) much more loosely than
    relu(-v - a) (measured: max(|x - 10|, |y + 1.5|) on a small box, CROWN lower bound
    -0.05 with the Neg form vs the exact 1.7)."""
    c = float(c)
    return torch.relu(v - c) + torch.relu(c - v)


def _min(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a - torch.relu(a - b)


def _max(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return b + torch.relu(a - b)


def _clamp(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """clip(x, lo, hi), nested so that interval bounds stay inside [lo, hi]."""
    return hi - torch.relu((hi - lo) - torch.relu(x - lo))


# -- configuration ------------------------------------------------------------------------
@dataclass
class RobotCertConfig:
    """Constants of the robot certificate (units m, s, rad).

    v_box: |v_x|, |v_y| bound of the policy twist [m/s]; omega_max [rad/s];
    k_heading [1/s]: omega = -omega_max tanh(k_heading wrap(theta) / omega_max);
    leader_scale: the leader's twist is leader_scale * v (leaves followers authority);
    e_clamp: E_c, policy input clamp of the formation error [m];
    push_gain [1/s], push_band [m]: safety push G relu(band - |face distance|) near
    each face / wall; wall [m]: width of the unsafe strips inside X; h_margin [m]:
    the h prior is (L-inf distance to the unsafe set) - h_margin; safe_margin [m]:
    S_0 distance; eps0: h > eps0 on S_0; a_h [1/s]: barrier decay; mu_c [1/s]:
    shared barrier coupling weight (0: non-cooperative); a_V [1/s], delta, b:
    Lyapunov decay, slack and domain level; lam_c: shared Lyapunov coupling
    weight (only enlarges the right-hand side, see the module docstring);
    e_box, goal [m]: E_L and G_e half-widths; arrival: P_L as [x_lo, x_hi, y_lo, y_hi];
    lyap_min_sep [m]: the Lyapunov queries take every present neighbour at L-inf
    distance >= this (closer neighbours are not covered); v_eps: LyapunovNet eps;
    unsafe_margin: h < -unsafe_margin on U.
    agent_band [m], agent_gain [1/s], agent_slope [1/m]: neighbour repulsion
    (:class:`AgentPush`) inside the learned term's clamp: away from every present
    neighbour at L-inf distance < agent_band, magnitude gain * min(band - |r|_inf,
    slope |r_x|) per axis (it is zero at r = 0, i.e. for padded slots);
    k_prior [1/s]: formation prior inside the tanh,
    v_box tanh(gate(p) enc - (1 - gate(p)) k_prior e / v_box) (0: none); gate: Q =
    [x_lo, x_hi, y_lo, y_hi] [m], gate(p) = clip(L-inf distance outside Q / gate_ramp, 0, 1):
    inside Q the fixed prior acts, at distance >= gate_ramp from Q the encoder alone
    (None: no gate, enc + prior everywhere).  Q must be free of obstacle / wall pushes; it is also
    the region where the followers' Lyapunov queries take the leader to be (the
    leader's speed there is at most leader_scale v_box + K gain)."""

    v_box: float = 0.5
    omega_max: float = 0.4
    k_heading: float = 1.0
    leader_scale: float = 0.4
    e_clamp: float = 3.0
    push_gain: float = 10.0
    push_band: float = 0.6
    wall: float = 0.3
    h_margin: float = 0.2
    safe_margin: float = 0.5
    eps0: float = 0.01
    a_h: float = 18.0
    mu_c: float = 0.005
    a_V: float = 0.25
    delta: float = 0.12
    b: float = 0.8
    lam_c: float = 0.0
    e_box: float = 1.0
    goal: float = 0.75
    arrival: List[float] = field(default_factory=lambda: [18.0, 23.0, -3.0, 3.0])
    lyap_min_sep: float = 0.5
    v_eps: float = 0.02
    unsafe_margin: float = 0.0
    e_V: float = 0.0   # exact plant: no surrogate margin
    e_h: float = 0.0
    agent_band: float = 0.5
    agent_gain: float = 4.0
    agent_slope: float = 10.0
    k_prior: float = 5.0
    gate: Optional[List[float]] = field(default_factory=lambda: [16.0, 23.0, -4.0, 4.0])
    gate_ramp: float = 1.0

    def __post_init__(self) -> None:
        for k in ("v_box", "omega_max", "leader_scale", "e_clamp", "push_gain", "push_band", "wall",
                  "a_V", "b", "e_box", "goal"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        for k in ("mu_c", "lam_c", "delta", "a_h", "eps0", "h_margin", "safe_margin", "unsafe_margin", "e_V", "e_h"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if self.leader_scale > 1.0:
            raise ValueError(f"leader_scale must be <= 1, got {self.leader_scale}")
        if self.e_box > self.e_clamp:
            raise ValueError("e_box must be <= e_clamp (the Lyapunov box must see the unclamped error)")
        if self.delta > self.a_V * self.b:
            raise ValueError("need delta <= a_V * b so that {V <= b} is invariant")
        for k in ("agent_band", "agent_gain", "agent_slope", "k_prior", "gate_ramp"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if self.gate is not None and (len(self.gate) != 4 or not (self.gate[0] < self.gate[1] and
                                                                  self.gate[2] < self.gate[3])):
            raise ValueError(f"gate must be [x_lo, x_hi, y_lo, y_hi] with lo < hi, got {self.gate}")
        if self.gate is not None and not self.gate_ramp > 0:
            raise ValueError("gate_ramp must be > 0")

    @property
    def c(self) -> float:
        """Ultimate level c = delta / a_V."""
        return self.delta / self.a_V


# -- geometry -------------------------------------------------------------------------------
@dataclass
class RobotGeometry:
    """Squares (centre (2,), half-width) covering the obstacle discs, the operating box
    X (x, y) and the inner box X_in (X shrunk by ``wall``)."""

    squares: List[Tuple[float, float, float]]
    X: Box
    X_in: Box

    @classmethod
    def from_system(cls, system: RobotTeamSystem, cfg: RobotCertConfig) -> "RobotGeometry":
        op = system.operating_box(0)
        X = Box(op.lo[:2], op.hi[:2])
        X_in = Box(X.lo + cfg.wall, X.hi - cfg.wall)
        sq = [(float(c[0]), float(c[1]), float(r)) for c, r in zip(system.obstacle_centres, system.obstacle_radii)]
        return cls(squares=sq, X=X, X_in=X_in)

    def unsafe_boxes(self) -> List[Box]:
        """Obstacle squares clipped to X, and the four wall strips X minus int X_in."""
        out = []
        for cx, cy, r in self.squares:
            b = self.X.intersect(Box(np.array([cx - r, cy - r]), np.array([cx + r, cy + r])))
            if b is not None:
                out.append(b)
        return out + self.X.minus_interior(self.X_in)

    def linf_to_unsafe(self, p: np.ndarray) -> np.ndarray:
        """(N,) min over squares of (L-inf distance - half-width) and over walls of the
        distance to X_in's boundary (negative outside X_in): the h prior plus h_margin."""
        p = np.atleast_2d(p)
        d = np.stack([p[:, 0] - self.X_in.lo[0], self.X_in.hi[0] - p[:, 0],
                      p[:, 1] - self.X_in.lo[1], self.X_in.hi[1] - p[:, 1]], axis=1).min(axis=1)
        for cx, cy, r in self.squares:
            d = np.minimum(d, np.maximum(np.abs(p[:, 0] - cx), np.abs(p[:, 1] - cy)) - r)
        return d

    def safe_boxes(self, margin: float) -> List[Box]:
        """Boxes covering S_0: X_in shrunk by ``margin`` minus every square inflated by
        ``margin`` (grid cells on all square edges, merged along x)."""
        outer = Box(self.X_in.lo + margin, self.X_in.hi - margin)
        holes = [Box(np.array([cx - r - margin, cy - r - margin]), np.array([cx + r + margin, cy + r + margin]))
                 for cx, cy, r in self.squares]
        xs = sorted({float(outer.lo[0]), float(outer.hi[0])} |
                    {float(np.clip(v, outer.lo[0], outer.hi[0])) for h in holes for v in (h.lo[0], h.hi[0])})
        ys = sorted({float(outer.lo[1]), float(outer.hi[1])} |
                    {float(np.clip(v, outer.lo[1], outer.hi[1])) for h in holes for v in (h.lo[1], h.hi[1])})
        out = []
        for y0, y1 in zip(ys[:-1], ys[1:]):
            if y1 <= y0:
                continue
            run = None
            for x0, x1 in zip(xs[:-1], xs[1:]):
                if x1 <= x0:
                    continue
                cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
                free = not any(h.lo[0] < cx < h.hi[0] and h.lo[1] < cy < h.hi[1] for h in holes)
                if free:
                    run = [x0, x1] if run is None else [run[0], x1]
                elif run is not None:
                    out.append(Box(np.array([run[0], y0]), np.array([run[1], y1])))
                    run = None
            if run is not None:
                out.append(Box(np.array([run[0], y0]), np.array([run[1], y1])))
        return out

    def push_regions(self, band: float) -> List[Box]:
        """Where each square face's push is non-zero (for the overlap check)."""
        out = []
        for cx, cy, r in self.squares:
            w = r + band
            out += [Box(np.array([cx + r - band, cy - w]), np.array([cx + r + band, cy + w])),
                    Box(np.array([cx - r - band, cy - w]), np.array([cx - r + band, cy + w])),
                    Box(np.array([cx - w, cy + r - band]), np.array([cx + w, cy + r + band])),
                    Box(np.array([cx - w, cy - r - band]), np.array([cx + w, cy - r + band]))]
        return out

    def wall_push_regions(self, band: float) -> List[Box]:
        """Where each wall push of X_in is non-zero (strips of half-width band, unbounded along the wall)."""
        lo, hi, Xl, Xh = self.X_in.lo, self.X_in.hi, np.full(2, -1e12), np.full(2, 1e12)
        return [Box(np.array([lo[0] - band, Xl[1]]), np.array([lo[0] + band, Xh[1]])),
                Box(np.array([hi[0] - band, Xl[1]]), np.array([hi[0] + band, Xh[1]])),
                Box(np.array([Xl[0], lo[1] - band]), np.array([Xh[0], lo[1] + band])),
                Box(np.array([Xl[0], hi[1] - band]), np.array([Xh[0], hi[1] + band]))]

    def push_free(self, box: Box, band: float) -> bool:
        """True iff every obstacle and wall push is exactly zero on the closed box (each
        push is non-zero only in the open interior of its region)."""
        for r in self.push_regions(band) + self.wall_push_regions(band):
            if np.all(box.lo < r.hi) and np.all(box.hi > r.lo):   # closed box meets the open region
                return False
        return True

    def check_pushes_separate(self, band: float) -> None:
        """Raise unless the push regions of different squares are disjoint (so no two
        obstacles' pushes can cancel)."""
        regs = self.push_regions(band)
        for a in range(len(self.squares)):
            for b in range(a + 1, len(self.squares)):
                for ra in regs[4 * a:4 * a + 4]:
                    for rb in regs[4 * b:4 * b + 4]:
                        lo, hi = np.maximum(ra.lo, rb.lo), np.minimum(ra.hi, rb.hi)
                        if np.all(lo < hi):
                            raise ValueError(f"push regions of obstacles {a} and {b} overlap; use a smaller push_band")


# -- fixed modules ----------------------------------------------------------------------------
class SafetyPush(nn.Module):
    """Piecewise-linear push (N, 2) [m/s] away from squares and walls.

    Per square face: G relu(min(band - |distance to the face plane|, r + band -
    |tangential offset|)) along the outward normal; per wall of X_in:
    G relu(band - |distance to the wall|) inwards.  Every push increases |dx| or |dy|
    of its square (or the wall distance) while band < r, so it never reduces the
    L-inf distance it is responsible for."""

    def __init__(self, geom: RobotGeometry, gain: float, band: float) -> None:
        super().__init__()
        self.geom, self.gain, self.band = geom, float(gain), float(band)
        if any(band >= r for _, _, r in geom.squares):
            raise ValueError("push_band must be smaller than every square half-width")

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        x, y = p[:, 0:1], p[:, 1:2]
        B = self.band
        px = None
        py = None
        for cx, cy, r in self.geom.squares:
            gy = (r + B) - _absd(y, cy)
            gx = (r + B) - _absd(x, cx)
            right = torch.relu(_min(B - _absd(x, cx + r), gy))
            left = torch.relu(_min(B - _absd(x, cx - r), gy))
            top = torch.relu(_min(B - _absd(y, cy + r), gx))
            bottom = torch.relu(_min(B - _absd(y, cy - r), gx))
            tx, ty = right - left, top - bottom
            px = tx if px is None else px + tx
            py = ty if py is None else py + ty
        lo, hi = self.geom.X_in.lo, self.geom.X_in.hi
        wx = torch.relu(B - _absd(x, lo[0])) - torch.relu(B - _absd(x, hi[0]))
        wy = torch.relu(B - _absd(y, lo[1])) - torch.relu(B - _absd(y, hi[1]))
        px = wx if px is None else px + wx
        py = wy if py is None else py + wy
        return torch.cat([px, py], dim=1) * self.gain


class UnsafeDistancePrior(nn.Module):
    """h prior (N, 1): min(walls of X_in, L-inf distance to each square) - h_margin [m];
    < 0 on every square and outside X_in."""

    def __init__(self, geom: RobotGeometry, margin: float) -> None:
        super().__init__()
        self.geom, self.margin = geom, float(margin)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        x, y = p[:, 0:1], p[:, 1:2]
        lo, hi = self.geom.X_in.lo, self.geom.X_in.hi
        d = _min(_min(x - float(lo[0]), float(hi[0]) - x), _min(y - float(lo[1]), float(hi[1]) - y))
        for cx, cy, r in self.geom.squares:
            d = _min(d, _max(_absd(x, cx), _absd(y, cy)) - r)
        return d - self.margin


class AgentPush(nn.Module):
    """Piecewise-linear repulsion (N, 2) [m/s] from the neighbours at relative positions
    r_j = p_j - p_i: per neighbour and axis a,

        -gain * (relu(min(P_j, slope r_ja)) - relu(min(P_j, -slope r_ja))),  P_j = band - |r_j|_inf,

    i.e. away from the neighbour along each axis, zero once |r_j|_inf >= band, and zero
    at r_j = 0 (so a padded slot, whose r is 0, contributes nothing)."""

    def __init__(self, gain: float, band: float, slope: float) -> None:
        super().__init__()
        self.gain, self.band, self.slope = float(gain), float(band), float(slope)

    def forward(self, rs: Sequence[torch.Tensor]) -> Optional[torch.Tensor]:
        if not rs or self.gain == 0.0 or self.band == 0.0:
            return None
        tot = None
        for r in rs:
            rx, ry = r[:, 0:1], r[:, 1:2]
            pyr = self.band - _max(_absd(rx, 0.0), _absd(ry, 0.0))
            px = torch.relu(_min(pyr, self.slope * rx)) - torch.relu(_min(pyr, (-self.slope) * rx))
            py = torch.relu(_min(pyr, self.slope * ry)) - torch.relu(_min(pyr, (-self.slope) * ry))
            t = torch.cat([px, py], dim=1)
            tot = t if tot is None else tot + t
        return tot * (-self.gain)


class RegionGate(nn.Module):
    """gate(p) (N, 1) = clip(L-inf distance of p outside the box Q / ramp, 0, 1): exactly 0
    on Q, 1 at L-inf distance >= ramp from it."""

    def __init__(self, region: Sequence[float], ramp: float) -> None:
        super().__init__()
        self.region, self.ramp = [float(v) for v in region], float(ramp)

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        x, y = p[:, 0:1], p[:, 1:2]
        xl, xh, yl, yh = self.region
        out = _max(_max(xl - x, x - xh), _max(yl - y, y - yh))
        return _clamp(out * (1.0 / self.ramp), 0.0, 1.0)


# -- the shared policy ---------------------------------------------------------------------------
class TwistCore(nn.Module):
    """feat = (p (2), e^ (2), r_1..r_K (2K), mask (K)), role scale s -> bounded world twist v (N, 2):

        a = clamp(v_box tanh(g enc(feat) - (1 - g) k_prior e^ / v_box) + agent_push(r), -v_box, v_box),
        g = gate(p)
        v = clamp(push(p) + s a, -v_box, v_box)                                   componentwise.

    |a| <= v_box whatever the weights (the policy-agnostic barrier queries use only
    that); the obstacle / wall push is not scaled by s (the leader, s = leader_scale,
    is slow in free space but escapes as fast as a follower)."""

    def __init__(self, geom: RobotGeometry, cfg: RobotCertConfig, n_slots: int, sensing_radius: float,
                 encoder: str = "deepsets", hidden: Sequence[int] = (32, 32), **enc_kwargs) -> None:
        super().__init__()
        self.K, self.v_box, self.encoder_name = int(n_slots), float(cfg.v_box), encoder
        self.layout = SlotLayout(self_dim=4, slot_dim=2, n_slots=self.K, ctx_dim=0)
        X = geom.X
        norm = self.layout.normalisation(self_centre=np.r_[X.centre, 0.0, 0.0],
                                         self_scale=np.r_[0.5 * X.width, cfg.e_clamp, cfg.e_clamp],
                                         slot_centre=np.zeros(2), slot_scale=np.full(2, sensing_radius))
        self.enc = make_encoder(encoder, self.layout, 2, hidden=hidden, norm=norm, **enc_kwargs)
        self.push = SafetyPush(geom, cfg.push_gain, cfg.push_band)
        self.agent = AgentPush(cfg.agent_gain, cfg.agent_band, cfg.agent_slope)
        self.k_prior = float(cfg.k_prior)
        self.gate = RegionGate(cfg.gate, cfg.gate_ramp) if cfg.gate is not None else None

    def learned(self, feat: torch.Tensor, use_enc: bool = True, use_agent: bool = True) -> torch.Tensor:
        """a (N, 2), |a| <= v_box: the encoder term with the formation prior and the neighbour push.

        use_enc / use_agent = False drop the gated encoder term / the neighbour push: only for
        inputs where that term is *exactly* zero (p in the gate region Q; every neighbour at
        L-inf distance >= agent_band), where the result is the same function."""
        # pre = gate enc + (1 - gate) prior = prior + gate (enc - prior): the prior inside Q,
        # the encoder alone at distance >= gate_ramp outside it
        pr = feat[:, 2:4] * (-self.k_prior / self.v_box) if self.k_prior else None
        pre = pr
        if use_enc:
            en = self.enc(feat)
            if self.gate is None:
                pre = en if pr is None else en + pr
            else:
                g = self.gate(feat[:, 0:2])
                pre = g * en if pr is None else pr + g * (en - pr)
        a = self.v_box * torch.tanh(pre) if pre is not None else feat[:, 2:4] * 0.0
        ap = self.agent([feat[:, 4 + 2 * j:6 + 2 * j] for j in range(self.K)]) if use_agent else None
        if ap is not None:
            a = _clamp(a + ap, -self.v_box, self.v_box)
        return a

    def forward(self, feat: torch.Tensor, scale=1.0, use_enc: bool = True, use_agent: bool = True) -> torch.Tensor:
        raw = self.push(feat[:, 0:2]) + scale * self.learned(feat, use_enc, use_agent)
        return _clamp(raw, -self.v_box, self.v_box)


class RobotPolicy(nn.Module):
    """The team policy pi(y) for robot i on the system observation y = (x_i, w_i):
    wheel speeds u = W R(theta)^T (v, omega) (N, 3), with v = core(feat_i, s_i),
    omega = -omega_max tanh(k_heading wrap(theta) / omega_max).  One instance per
    robot (they share ``core``); ``blind`` drops the neighbour slots (masks 0)."""

    def __init__(self, system: RobotTeamSystem, i: int, core: TwistCore, cfg: RobotCertConfig,
                 blind: bool = False) -> None:
        super().__init__()
        self.system, self.i, self.core, self.cfg, self.blind = system, int(i), core, cfg, bool(blind)
        self.scale = cfg.leader_scale if i == 0 else 1.0
        W = wheels_from_body(system.cfg.wheel_radius, system.cfg.wheel_distance)
        self.register_buffer("W", torch.as_tensor(W, dtype=torch.float64), persistent=False)

    def features(self, y: torch.Tensor) -> torch.Tensor:
        return robot_features(self.system, self.i, y, self.cfg, blind=self.blind)

    def twist(self, y: torch.Tensor) -> torch.Tensor:
        """World twist (N, 3) the policy asks for: (v, omega)."""
        dt = next(self.core.parameters()).dtype
        v = self.core(self.features(y).to(dt), self.scale).to(y.dtype)
        th = torch.atan2(torch.sin(y[:, 2]), torch.cos(y[:, 2]))
        om = -self.cfg.omega_max * torch.tanh(self.cfg.k_heading * th / self.cfg.omega_max)
        return torch.cat([v, om.unsqueeze(1)], dim=1)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        tw = self.twist(y)
        th = y[:, 2]
        c, s = torch.cos(th), torch.sin(th)
        body = torch.stack([c * tw[:, 0] + s * tw[:, 1], -s * tw[:, 0] + c * tw[:, 1], tw[:, 2]], dim=1)
        return body @ self.W.to(y.dtype).T


def reference_position(system: RobotTeamSystem, i: int, w: torch.Tensor) -> torch.Tensor:
    """Formation reference (N, 2): the target for the leader, leader + offset for followers."""
    if i == 0:
        return torch.as_tensor(system.cfg.target, dtype=w.dtype).expand(w.shape[0], 2)
    _, _, lead = system.split_obs(i, w)
    return lead + torch.as_tensor(system.cfg.formation_offsets[i - 1], dtype=w.dtype)


def robot_features(system: RobotTeamSystem, i: int, y: torch.Tensor, cfg: RobotCertConfig,
                   blind: bool = False) -> torch.Tensor:
    """feat_i = (p, clamp(p - ref_i, +-E_c), r_1..r_K, mask) (N, 4 + 3K) from y = (x_i, w_i)."""
    x, w = y[:, :3], y[:, 3:]
    slots, mask, _ = system.split_obs(i, w)
    p = x[:, :2]
    e = torch.clamp(p - reference_position(system, i, w), -cfg.e_clamp, cfg.e_clamp)
    r = (slots[:, :, :2] - p.unsqueeze(1)) * mask.unsqueeze(-1)
    if blind:
        r, mask = torch.zeros_like(r), torch.zeros_like(mask)
    return torch.cat([p, e, r.reshape(y.shape[0], -1), mask], dim=1)


def team_policies(system: RobotTeamSystem, core: TwistCore, cfg: RobotCertConfig,
                  blind: bool = False) -> List[RobotPolicy]:
    return [RobotPolicy(system, i, core, cfg, blind) for i in range(system.q)]


# -- certificate nets --------------------------------------------------------------------------------
class RobotCertificate(nn.Module):
    """The shared nets: policy core, V (formation error, 2 inputs) and h (position, 2 inputs).

    v_phi_init scales the initial last layer of V's phi net; the default 0 makes phi = 0,
    and since V contains |phi|^2 its gradient there is 0 too, so V stays
    |R e|^2 + v_eps |e|_1 with R trained (the quadratic the Lyapunov constants are sized for)."""

    def __init__(self, system: RobotTeamSystem, cfg: RobotCertConfig, encoder: str = "deepsets",
                 hidden: Sequence[int] = (32, 32), v_hidden: Sequence[int] = (16, 16),
                 h_hidden: Sequence[int] = (16, 16), h_net_scale: float = 0.0, seed: int = 0,
                 blind: bool = False, v_phi_init: float = 0.0, **enc_kwargs) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.system, self.cfg, self.blind = system, cfg, bool(blind)
        self.geom = RobotGeometry.from_system(system, cfg)
        self.geom.check_pushes_separate(cfg.push_band)
        self.K = system.n_slots
        self.core = TwistCore(self.geom, cfg, self.K, system.cfg.sensing_radius, encoder, hidden, **enc_kwargs)
        torch.manual_seed(seed + 1)   # V and h start the same whatever the encoder (their queries can be shared)
        self.V = LyapunovNet([0.0, 0.0], [1.0, 1.0], hidden=v_hidden, features=4, eps=cfg.v_eps, quad_rank=2,
                             quad="square", phi="square")
        with torch.no_grad():  # start at V = |e|^2 + v_eps |e|_1 (phi part v_phi_init * default init)
            self.V.R.weight.copy_(torch.eye(2))
            self.V.phi.body[-1].weight.mul_(float(v_phi_init))
        X = self.geom.X
        self.h = BarrierNet(2, prior=UnsafeDistancePrior(self.geom, cfg.h_margin), hidden=h_hidden,
                            centre=X.centre, scale=0.5 * X.width, net_scale=h_net_scale)

    def policies(self) -> List[RobotPolicy]:
        return team_policies(self.system, self.core, self.cfg, self.blind)


# -- query modules -------------------------------------------------------------------------------------
def _slot_feat(p: torch.Tensor, e: torch.Tensor, rs: List[torch.Tensor], K: int) -> torch.Tensor:
    """feat with the k = len(rs) present slots first, constant zeros / mask 0 after."""
    zero = p[:, 0:1] * 0.0
    one = zero + 1.0
    parts = [p, e] + list(rs) + [zero, zero] * (K - len(rs)) + [one] * len(rs) + [zero] * (K - len(rs))
    return torch.cat(parts, dim=1)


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
            v = _clamp(self.core.push(p) + z[:, 2:4], -c.v_box, c.v_box)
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
        if self.reduced:
            e, d = z[:, 0:2], z[:, 2:4]
            zero = e[:, 0:1] * 0.0
            p = torch.cat([zero + self.p_ref[0], zero + self.p_ref[1]], dim=1)
            rs = [torch.cat([zero, zero], dim=1)] * k
            v0 = None if self.leader else d * 0.0   # follower: d already holds w = d - v_0
        else:
            p, e = z[:, 0:2], z[:, 2:4]
            rs = self.rs(z, 4)
            d = z[:, 4 + 2 * k:6 + 2 * k]
            v0 = None if self.leader else z[:, 6 + 2 * k:8 + 2 * k]
        s0 = c.leader_scale if self.leader else 1.0
        if self.reduced:   # push(p) = 0 on p_box: v = clamp(s a), a without encoder / neighbour push
            feat = _slot_feat(p, e, rs, self.K)
            v = _clamp(s0 * self.core.learned(feat, False, False), -c.v_box, c.v_box)
        else:
            v = self.twist(p, e, rs, s0)
        e_next = e + T * (v + d) if self.leader else e + T * (v + d - v0)
        ve = self.V(e)
        out = (1.0 - T * c.a_V) * ve + (T * c.delta - T * c.e_V) - self.V(e_next)
        return _max(out, ve - c.b)


class BarrierMaxQuery(_Query):
    """H - h(p) on X: the upper bound of h that the barrier queries use for the coupling."""
    policy_free = True

    def __init__(self, cert: RobotCertificate, h_max: float) -> None:
        super().__init__(cert)
        self.h_max = float(h_max)

    def forward(self, z):
        return self.h_max - self.h(z)


class BarrierUnsafeQuery(_Query):
    policy_free = True

    def forward(self, z):
        return -self.h(z) - self.cfg.unsafe_margin


class BarrierSafeQuery(_Query):
    policy_free = True

    def forward(self, z):
        return self.h(z) - self.cfg.eps0


class LevelQuery(_Query):
    """V(e) - level (level = b for lyap_level, c for lyap_goal)."""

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
        from .domains import sample_boxes
        return sample_boxes([Box(lo, hi) for lo, hi in self.boxes], n, generator, torch.float32)

    def spec(self):
        from ..spec.spec import Spec
        (lo, hi), rest = self.boxes[0], self.boxes[1:]
        s = Spec.all_nonnegative(lo, hi, n_out=1, threshold=0.0, boxes=list(rest))
        s.source = self.name
        return s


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
    'lyap_leader', 'lyap_follower', 'lyap_level', 'lyap_goal')."""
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
    h_max = h_upper_bound(cert) if c.mu_c > 0 and (ok("barrier") or ok("barrier_hmax")) else 0.0
    out: List[RobotQuery] = []
    rn = lambda k: [f"r{j}_{a}" for j in range(k) for a in "xy"]  # noqa: E731
    if ok("barrier") and agnostic_barrier:
        # one query for every neighbour count: D_k lies in D_K and T mu_c k H <= T mu_c K H,
        # so the k = K inequality implies the k < K ones (same p, a, d)
        A = ([-c.v_box] * 2, [c.v_box] * 2)
        D = ([-K * gain] * 2, [K * gain] * 2)
        out.append(RobotQuery("barrier_decrease", "barrier", K, BarrierQuery(cert, K, True, h_max),
                              [_cat_boxes([X, A, D])], ["p_x", "p_y", "a_x", "a_y", "d_x", "d_y"]))
    for k in range(K + 1):
        D = ([-k * gain] * 2, [k * gain] * 2)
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
        for i, P, v0 in fol:
            V0 = ([-v0] * 2, [v0] * 2)
            m = LyapunovQuery(cert, k, False, P)
            if m.reduced:
                w = k * gain + v0
                bx, names = [_cat_boxes([EL, ([-w] * 2, [w] * 2)])], ["e_x", "e_y", "w_x", "w_y"]
            else:
                bx = [_cat_boxes([(P.lo, P.hi), EL] + list(cb) + [D, V0]) for cb in combos]
                names = ["p_x", "p_y", "e_x", "e_y"] + rn(k) + ["d_x", "d_y", "v0_x", "v0_y"]
            out.append(RobotQuery(f"lyap_follower{i}_n{k}", "lyap_follower", k, m, bx, names))
    if ok("barrier_hmax") and c.mu_c > 0:
        out.append(RobotQuery("barrier_hmax", "barrier_hmax", None, BarrierMaxQuery(cert, h_max), [X], ["p_x", "p_y"]))
    if ok("barrier_unsafe"):
        out.append(RobotQuery("barrier_unsafe", "barrier_unsafe", None, BarrierUnsafeQuery(cert),
                              [(b.lo, b.hi) for b in g.unsafe_boxes()], ["p_x", "p_y"]))
    if ok("barrier_safe"):
        out.append(RobotQuery("barrier_safe", "barrier_safe", None, BarrierSafeQuery(cert),
                              [(b.lo, b.hi) for b in g.safe_boxes(c.safe_margin)], ["p_x", "p_y"]))
    if ok("lyap_level"):
        big = max(c.b / cert.V.eps, c.e_box) * 1.0
        ring = Box(np.full(2, -big), np.full(2, big)).minus_interior(Box(np.full(2, -c.e_box), np.full(2, c.e_box)))
        ring = [b for b in ring if np.all(b.width > 0)] or [Box(np.full(2, c.e_box), np.full(2, c.e_box))]
        out.append(RobotQuery("lyap_level", "lyap_level", None, LevelQuery(cert, c.b),
                              [(b.lo, b.hi) for b in ring], ["e_x", "e_y"]))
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


def agent_push_numpy(cfg: RobotCertConfig, rs: Sequence[np.ndarray]) -> np.ndarray:
    """AgentPush with numpy min/abs/sign (reference for the tests): rs [(N, 2)] -> (N, 2)."""
    N = rs[0].shape[0] if rs else 0
    out = np.zeros((N, 2))
    for r in rs:
        pyr = cfg.agent_band - np.abs(r).max(axis=1, keepdims=True)
        out -= cfg.agent_gain * np.sign(r) * np.maximum(np.minimum(pyr, cfg.agent_slope * np.abs(r)), 0.0)
    return out


def gate_numpy(cfg: RobotCertConfig, p: np.ndarray) -> np.ndarray:
    """RegionGate with numpy (N, 1); ones when there is no gate."""
    if cfg.gate is None:
        return np.ones((p.shape[0], 1))
    xl, xh, yl, yh = cfg.gate
    d = np.maximum(np.maximum(xl - p[:, 0], p[:, 0] - xh), np.maximum(yl - p[:, 1], p[:, 1] - yh))
    return np.clip(d / cfg.gate_ramp, 0.0, 1.0)[:, None]


def direct_formula(q: RobotQuery, z: torch.Tensor) -> torch.Tensor:
    """The query output evaluated from its formula with plain torch / numpy ops
    (min/max/clamp/sign, no relu tricks) — for the agreement test.  z (N, n_in) float64 -> (N, 1)."""
    m: _Query = q.module  # type: ignore[assignment]
    c, T, K = m.cfg, m.T, m.K
    dt = next(m.core.parameters()).dtype
    geom = m.core.push.geom

    def h(p):
        return m.h(p.to(dt)).to(z.dtype)

    def V(e):
        return m.V(e.to(dt)).to(z.dtype)

    def twist(p, e, rs, scale=1.0):
        N = p.shape[0]
        rr = torch.zeros(N, 2 * K, dtype=z.dtype)
        mask = torch.zeros(N, K, dtype=z.dtype)
        if not m.blind:
            for j, r in enumerate(rs):
                rr[:, 2 * j:2 * j + 2] = r
                mask[:, j] = 1.0
        feat = torch.cat([p, e, rr, mask], dim=1)
        push = torch.as_tensor(np.asarray(push_numpy(geom, c, p.numpy())), dtype=z.dtype)
        gt = torch.as_tensor(gate_numpy(c, p.numpy()), dtype=z.dtype)
        en = m.core.enc(feat.to(dt)).to(z.dtype)
        prior = -c.k_prior * e / c.v_box
        pre = gt * en + (1.0 - gt) * prior if c.gate is not None else en + prior
        slots = [] if m.blind else [r.numpy() for r in rs]
        ap = torch.as_tensor(agent_push_numpy(c, slots), dtype=z.dtype) if slots else 0.0
        a = torch.clamp(c.v_box * torch.tanh(pre) + ap, -c.v_box, c.v_box)
        return torch.clamp(push + scale * a, -c.v_box, c.v_box)

    k = q.k or 0
    if q.kind == "barrier":
        p = z[:, 0:2]
        if getattr(m, "agnostic", False):
            push = torch.as_tensor(push_numpy(geom, c, p.numpy()), dtype=z.dtype)
            v = torch.clamp(push + z[:, 2:4], -c.v_box, c.v_box)
            d = z[:, 4:6]
        else:
            e = z[:, 2:4]
            rs = [z[:, 4 + 2 * j:6 + 2 * j] for j in range(k)]
            d, s = z[:, 4 + 2 * k:6 + 2 * k], z[:, 6 + 2 * k:7 + 2 * k]
            v = twist(p, e, rs, s)
        out = h(p + T * (v + d)) - (1 - T * c.a_h) * h(p) - T * (c.mu_c * k * m.h_max + c.e_h)
        return torch.maximum(out, -h(p))
    if q.kind in ("lyap_leader", "lyap_follower"):
        if getattr(m, "reduced", False):   # z = (e, d[, v0]); p, r_j: pass full ones via full_lyapunov_inputs
            z = full_lyapunov_inputs(q, z)
        p, e = z[:, 0:2], z[:, 2:4]
        rs = [z[:, 4 + 2 * j:6 + 2 * j] for j in range(k)]
        d = z[:, 4 + 2 * k:6 + 2 * k]
        en = e + T * (twist(p, e, rs, c.leader_scale) + d) if q.kind == "lyap_leader" else \
            e + T * (twist(p, e, rs) + d - z[:, 6 + 2 * k:8 + 2 * k])
        out = (1 - T * c.a_V) * V(e) + T * c.delta - T * c.e_V - V(en)
        return torch.maximum(out, V(e) - c.b)
    if q.kind == "barrier_hmax":
        return m.h_max - h(z)
    if q.kind == "barrier_unsafe":
        return -h(z) - c.unsafe_margin
    if q.kind == "barrier_safe":
        return h(z) - c.eps0
    if q.kind == "lyap_level":
        return V(z) - c.b
    if q.kind == "lyap_goal":
        return V(z) - c.c
    raise KeyError(q.kind)


def full_lyapunov_inputs(q: RobotQuery, z: torch.Tensor, generator: Optional[torch.Generator] = None,
                         p_box: Optional[Box] = None) -> torch.Tensor:
    """For a reduced Lyapunov query (z = (e, d) or (e, w)): full inputs (p, e, r_1..r_k, d[, v0 = 0])
    with p drawn uniformly from ``p_box`` (default: the box the query was built for, else
    its centre) and each r_j uniformly from the ring |r|_inf in [lyap_min_sep, R_c] — so that
    evaluating the *full* formula there tests the reduction."""
    m: LyapunovQuery = q.module  # type: ignore[assignment]
    c, k, N = m.cfg, q.k or 0, z.shape[0]
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    box = p_box if p_box is not None else getattr(m, "p_box", None)
    if box is None:
        p = torch.tensor(m.p_ref, dtype=z.dtype).expand(N, 2)
    else:
        p = torch.as_tensor(box.lo, dtype=z.dtype) + torch.rand(N, 2, generator=g, dtype=z.dtype) * \
            torch.as_tensor(box.width, dtype=z.dtype)
    rs = []
    for _ in range(k):
        R = m.sensing_radius
        mag = c.lyap_min_sep + torch.rand(N, 1, generator=g, dtype=z.dtype) * (R - c.lyap_min_sep)
        other = (torch.rand(N, 1, generator=g, dtype=z.dtype) * 2 - 1) * mag
        sgn = torch.where(torch.rand(N, 1, generator=g, dtype=z.dtype) < 0.5, -1.0, 1.0).to(z.dtype)
        swap = torch.rand(N, 1, generator=g, dtype=z.dtype) < 0.5
        r = torch.where(swap, torch.cat([other, sgn * mag], 1), torch.cat([sgn * mag, other], 1))
        rs.append(r)
    if q.kind == "lyap_follower":   # z = (e, w): any split w = d - v0 gives the same e+
        parts = [p, z[:, 0:2]] + rs + [z[:, 2:4], torch.zeros(N, 2, dtype=z.dtype)]
    else:
        parts = [p, z[:, 0:2]] + rs + [z[:, 2:4]]
    return torch.cat(parts, dim=1)


def push_numpy(geom: RobotGeometry, cfg: RobotCertConfig, p: np.ndarray) -> np.ndarray:
    """SafetyPush evaluated with numpy min/abs (reference for the tests)."""
    B, G = cfg.push_band, cfg.push_gain
    x, y = p[:, 0], p[:, 1]
    vx, vy = np.zeros_like(x), np.zeros_like(y)
    for cx, cy, r in geom.squares:
        dx, dy = x - cx, y - cy
        gy, gx = r + B - np.abs(dy), r + B - np.abs(dx)
        vx += np.maximum(np.minimum(B - np.abs(dx - r), gy), 0) - np.maximum(np.minimum(B - np.abs(dx + r), gy), 0)
        vy += np.maximum(np.minimum(B - np.abs(dy - r), gx), 0) - np.maximum(np.minimum(B - np.abs(dy + r), gx), 0)
    lo, hi = geom.X_in.lo, geom.X_in.hi
    vx += np.maximum(B - np.abs(x - lo[0]), 0) - np.maximum(B - np.abs(x - hi[0]), 0)
    vy += np.maximum(B - np.abs(y - lo[1]), 0) - np.maximum(B - np.abs(y - hi[1]), 0)
    return G * np.stack([vx, vy], axis=1)


def query_table(queries: Sequence[RobotQuery]) -> Dict[str, dict]:
    """name -> {kind, k, n_in, n_boxes} (for reports)."""
    return {q.name: {"kind": q.kind, "k": q.k, "n_in": q.n_in, "n_boxes": len(q.boxes)} for q in queries}
