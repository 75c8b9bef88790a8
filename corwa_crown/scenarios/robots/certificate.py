"""Set-up of the robot-team certificate (issue #6): its constants, the obstacle / wall
geometry the queries' boxes are cut from, and the bundle of shared nets.

:class:`RobotCertConfig` holds every constant of the certificate and of the policy it
certifies (units m, s, rad); :class:`RobotGeometry` turns the system's obstacle discs
into covering squares and gives the unsafe, safe and push-free boxes;
:class:`RobotCertificate` builds the shared policy core
(:class:`corwa_crown.scenarios.robots.policy.TwistCore`), V and h from them.  These are kept
apart from :mod:`corwa_crown.scenarios.robots.queries`, which turns them into the
verifier's queries, so that training, simulation and the demo can build a certificate
without the query code.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import nn

from ...nets.barrier import BarrierNet
from ...nets.lyapunov import LyapunovNet
from .policy import RobotPolicy, TwistCore, UnsafeDistancePrior, team_policies
from ...systems.base import Box
from .system import RobotTeamSystem


# -- configuration ------------------------------------------------------------------------
@dataclass
class RobotCertConfig:
    """Constants of the robot certificate (units m, s, rad).

    v_box: |v_x|, |v_y| bound of the policy twist [m/s]; v_sum [m/s] (None: none): also
    |v_x| + |v_y| <= v_sum (octagonal envelope, :func:`~corwa_crown.scenarios.robots.policy.twist_clamp`);
    omega_max [rad/s]; k_heading [1/s]: omega = -omega_max tanh(k_heading wrap(theta) / omega_max);
    the defaults keep (||v|| + L omega_max) / r = (0.773 + 0.02) / 0.02 = 39.6 < u_max = 40 rad/s,
    so the wheel limits never act (the heading is free in the paper; a small omega_max leaves
    the wheels' speed to translation);
    leader_scale: the leader's learned term is scaled by it inside the gate region Q (leaves
    followers authority there); leader_gated: outside Q the scale rises with the gate to 1
    (:meth:`~corwa_crown.scenarios.robots.policy.TwistCore.role_scale`; False: leader_scale everywhere);
    e_clamp: E_c, policy input clamp of the formation error [m];
    push_gain [1/s], push_band [m]: safety push: radial from each obstacle disc, zero beyond
    R + push_band, G (push_band - h_margin) on the circle R + h_margin; per axis G relu(band -
    |wall distance|) from each wall; wall [m]: width of the unsafe strips inside X; h_margin [m]:
    the h prior is min(wall distance - h_margin, (|p - c|^2 - (R + h_margin)^2) / (2 (R + h_margin))
    per disc); safe_margin [m]:
    S_0 distance (L-inf, from the discs' bounding squares); eps0: h > eps0 on S_0; a_h [1/s]: barrier decay; mu_c [1/s]:
    shared barrier coupling weight (0: non-cooperative); a_V [1/s], delta, b:
    Lyapunov decay, slack and domain level; lam_c: shared Lyapunov coupling
    weight (only enlarges the right-hand side, see :mod:`~corwa_crown.scenarios.robots.queries`);
    e_box, goal [m]: E_L and G_e half-widths; arrival: P_L as [x_lo, x_hi, y_lo, y_hi];
    lyap_min_sep [m]: the Lyapunov queries take every present neighbour at L-inf
    distance >= this (closer neighbours are not covered); v_eps: LyapunovNet eps;
    unsafe_margin: h < -unsafe_margin on U.
    plant_model: "sampled" (default): the queries cover the continuous-time plant with
    wheel speeds held over each period (drift inputs widened by the sound bound eta of
    :func:`~corwa_crown.scenarios.robots.margins.sampled_data_bound`, unsafe set grown
    by one period's reach); "euler": the paper's forward-Euler model exactly.
    reach_box [m], reach_rate [V units / s], reach_level: the leader's reach queries: on
    E_R = [-reach_box, reach_box]^2 (target + E_R inside the gate region Q) V drops by
    T reach_rate per step while V > b, and {V <= reach_level} lies inside E_R
    (reach_box 0: no reach queries).
    e_V, e_h: margins subtracted from the decrease conditions (the paper's Theorem 3;
    :func:`~corwa_crown.scenarios.robots.margins.theorem3_margins` computes them).
    agent_band [m], agent_gain [1/s], agent_slope [1/m]: neighbour repulsion
    (:class:`AgentPush`) inside the learned term's clamp: away from every present
    neighbour at L-inf distance < agent_band, magnitude gain * min(band - |r|_inf,
    slope |r_x|) per axis (it is zero at r = 0, i.e. for padded slots);
    agent_learned (default): the push is a learned ReLU net (hidden sizes agent_hidden) clipped to
    the envelope gain * relu(min(band - |r|_inf, slope |r|_inf)) instead (issue 16: the pair
    barrier queries then depend on it);
    k_prior [1/s]: formation prior inside the tanh,
    v_box tanh(gate(p) enc - (1 - gate(p)) k_prior e / v_box) (0: none); gate: Q =
    [x_lo, x_hi, y_lo, y_hi] [m], gate(p) = clip(L-inf distance outside Q / gate_ramp, 0, 1):
    inside Q the fixed prior acts, at distance >= gate_ramp from Q the encoder alone
    (None: no gate, enc + prior everywhere).  Q must be free of obstacle / wall pushes; it is also
    the region where the followers' Lyapunov queries take the leader to be (the
    leader's speed there is at most leader_scale v_box + K gain)."""

    v_box: float = 0.72
    v_sum: Optional[float] = 1.0
    omega_max: float = 0.1
    k_heading: float = 1.0
    leader_scale: float = 0.3
    leader_gated: bool = True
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
    e_V: float = 0.0   # Theorem 3 margins: not needed by either plant model (see robots_margins)
    e_h: float = 0.0
    plant_model: str = "sampled"
    reach_box: float = 3.0
    reach_rate: float = 0.05
    reach_level: float = 9.0
    agent_band: float = 0.5
    agent_gain: float = 6.0
    agent_slope: float = 10.0
    agent_learned: bool = True
    agent_hidden: List[int] = field(default_factory=lambda: [16, 16])
    k_prior: float = 5.0
    gate: Optional[List[float]] = field(default_factory=lambda: [17.0, 23.0, -4.0, 4.0])
    gate_ramp: float = 0.5
    # inter-robot DL-VCBF (scenarios.robots.pair_barrier): h_ij = |p_j - p_i|^2 - pair_distance^2,
    # decay a_pair [1/s]; pair_region: where its queries take p: 'push_free' (every obstacle / wall
    # push 0), 'X', or boxes [[x_lo, x_hi, y_lo, y_hi], ...]
    pair_distance: float = 0.3
    a_pair: float = 18.0
    pair_region: Union[str, List[List[float]], None] = "push_free"
    # pair_crowd [m]: split each multi-neighbour pair query into 'every other present neighbour at
    # L-inf distance >= pair_crowd' and separate '_crowded' queries for the rest (None: no split);
    # pair_crowded_queries: emit those '_crowded' queries (off by default: under the even split
    # they are refuted for every policy, a robot squeezed between two neighbours on opposite sides,
    # so the pair certificate assumes no such neighbourhood (A3) and the rollouts measure it)
    pair_crowd: Optional[float] = 0.5
    pair_crowded_queries: bool = False

    def __post_init__(self) -> None:
        for k in ("v_box", "omega_max", "leader_scale", "e_clamp", "push_gain", "push_band", "wall",
                  "a_V", "b", "e_box", "goal"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        for k in ("mu_c", "lam_c", "delta", "a_h", "eps0", "h_margin", "safe_margin", "unsafe_margin", "e_V", "e_h"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if self.plant_model not in ("sampled", "euler"):
            raise ValueError(f"plant_model must be 'sampled' or 'euler', got {self.plant_model!r}")
        if self.reach_box < 0 or self.reach_rate < 0 or self.reach_level < 0:
            raise ValueError("reach_box, reach_rate and reach_level must be >= 0")
        if self.reach_box > self.e_clamp:
            raise ValueError("reach_box must be <= e_clamp (the reach box must see the unclamped error)")
        if self.reach_box and self.reach_level <= self.b:
            raise ValueError("reach_level must be > b (the reach queries lead from {V <= reach_level} into {V <= b})")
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
        if not self.pair_distance > 0 or self.a_pair < 0:
            raise ValueError("pair_distance must be > 0 and a_pair >= 0")
        if self.v_sum is not None and not self.v_sum >= self.v_box:
            raise ValueError(f"v_sum must be >= v_box, got {self.v_sum} < {self.v_box}")
        if not self.push_band > self.h_margin:
            raise ValueError("push_band must be > h_margin (the push must reach beyond the barrier's zero level)")
        if self.gate is not None and not self.gate_ramp > 0:
            raise ValueError("gate_ramp must be > 0")

    @property
    def c(self) -> float:
        """Ultimate level c = delta / a_V."""
        return self.delta / self.a_V


# -- geometry -------------------------------------------------------------------------------
@dataclass
class RobotGeometry:
    """The obstacle discs (centre x, y [m], radius [m]), the operating box X (x, y) and the
    inner box X_in (X shrunk by ``wall``).  The barrier and the push use the discs
    themselves (Euclidean); the *boxes* the queries are posed on are cut from the discs'
    bounding squares (:attr:`squares`, the same tuples read as centre and half-width), which
    cover the discs: a query whose module restricts itself to the disc (barrier_unsafe) is
    exact, one posed outside the squares (barrier_safe, the push-free boxes) is conservative."""

    discs: List[Tuple[float, float, float]]
    X: Box
    X_in: Box

    @property
    def squares(self) -> List[Tuple[float, float, float]]:
        """Bounding squares (centre x, y, half-width) of the discs."""
        return list(self.discs)

    @classmethod
    def from_system(cls, system: RobotTeamSystem, cfg: RobotCertConfig) -> "RobotGeometry":
        op = system.operating_box(0)
        X = Box(op.lo[:2], op.hi[:2])
        X_in = Box(X.lo + cfg.wall, X.hi - cfg.wall)
        d = [(float(c[0]), float(c[1]), float(r)) for c, r in zip(system.obstacle_centres, system.obstacle_radii)]
        return cls(discs=d, X=X, X_in=X_in)

    def unsafe_boxes(self, grow: float = 0.0) -> List[Box]:
        """Bounding squares of the discs grown by ``grow`` [m] >= 0, clipped to X, and the four
        wall strips X minus int X_in grown inwards by ``grow``: boxes covering the unsafe set
        grown by ``grow`` (a point outside the grown set is at distance >= grow from the unsafe
        set).  The squares' corners are not unsafe: barrier_unsafe's module drops them."""
        if grow < 0:
            raise ValueError(f"grow must be >= 0, got {grow}")
        if not np.all(self.X_in.width > 2 * grow):
            raise ValueError(f"grow = {grow} m leaves nothing of X_in")
        out = []
        for cx, cy, r in self.discs:
            w = r + grow
            b = self.X.intersect(Box(np.array([cx - w, cy - w]), np.array([cx + w, cy + w])))
            if b is not None:
                out.append(b)
        return out + self.X.minus_interior(Box(self.X_in.lo + grow, self.X_in.hi - grow))

    def wall_distance(self, p: np.ndarray) -> np.ndarray:
        """(N,) distance to X_in's boundary (negative outside X_in)."""
        p = np.atleast_2d(p)
        return np.stack([p[:, 0] - self.X_in.lo[0], self.X_in.hi[0] - p[:, 0],
                         p[:, 1] - self.X_in.lo[1], self.X_in.hi[1] - p[:, 1]], axis=1).min(axis=1)

    def linf_to_unsafe(self, p: np.ndarray) -> np.ndarray:
        """(N,) min over the bounding squares of (L-inf distance - half-width) and the wall
        distance: the distance that defines S_0 and the push-free boxes."""
        p = np.atleast_2d(p)
        d = self.wall_distance(p)
        for cx, cy, r in self.discs:
            d = np.minimum(d, np.maximum(np.abs(p[:, 0] - cx), np.abs(p[:, 1] - cy)) - r)
        return d

    def distance_to_unsafe(self, p: np.ndarray) -> np.ndarray:
        """(N,) min over the discs of the Euclidean distance to the rim and the wall distance."""
        p = np.atleast_2d(p)
        d = self.wall_distance(p)
        for cx, cy, r in self.discs:
            d = np.minimum(d, np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r)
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
        """Boxes outside which each disc's push is zero: the bounding squares of the discs grown
        by ``band`` (the push is non-zero only inside the open disc of radius R + band)."""
        return [Box(np.array([cx - r - band, cy - r - band]), np.array([cx + r + band, cy + r + band]))
                for cx, cy, r in self.discs]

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
        """Raise unless the push discs (radius R + band) of different obstacles are disjoint and
        each lies inside X_in shrunk by band (so no two pushes, obstacle or wall, can cancel)."""
        for a in range(len(self.discs)):
            ax, ay, ar = self.discs[a]
            if not (np.all(np.array([ax, ay]) - ar - band >= self.X_in.lo + band) and
                    np.all(np.array([ax, ay]) + ar + band <= self.X_in.hi - band)):
                raise ValueError(f"the push of obstacle {a} meets a wall push; use a smaller push_band")
            for b in range(a + 1, len(self.discs)):
                bx, by, br = self.discs[b]
                if np.hypot(ax - bx, ay - by) < ar + br + 2 * band:
                    raise ValueError(f"push regions of obstacles {a} and {b} overlap; use a smaller push_band")


# -- coupling matrices ------------------------------------------------------------------------------
def coupling_matrices(system: RobotTeamSystem, cfg: RobotCertConfig) -> Tuple[np.ndarray, np.ndarray]:
    """(Lambda, Upsilon), both (q, q), over the potential-communication graph N^c:
    -a_V / -a_h on the diagonal, the shared weights lam_c / mu_c on every potential edge.
    Any neighbourhood A(x) the Top-(M-1) rule selects switches a subset of these edges
    on, so the matrix of every state is <= these elementwise."""
    comm = system.comm.numpy().astype(bool) & ~np.eye(system.q, dtype=bool)
    Lam = -cfg.a_V * np.eye(system.q) + cfg.lam_c * comm
    Ups = -cfg.a_h * np.eye(system.q) + cfg.mu_c * comm
    return Lam, Ups


def coupling_report(system: RobotTeamSystem, cfg: RobotCertConfig) -> dict:
    """Metzler, I + T M >= 0 and (Lambda) Hurwitz for the assembled matrices.

    Hurwitz is certified by p > 0 with Lambda p < 0 (Metzler); for a masked Lambda(x) <=
    Lambda elementwise, Lambda(x) p <= Lambda p < 0 with the same p, so one p serves every
    neighbourhood sequence (a common linear copositive Lyapunov function of the switching
    comparison system).  Upsilon needs no Hurwitz property (barrier argument)."""
    from ...certificate.checks import check_coupling
    Lam, Ups = coupling_matrices(system, cfg)
    edges = [(i, j) for i in range(system.q) for j in range(system.q) if i != j and bool(system.comm[i, j])]
    lam = check_coupling(Lam, system.dt, edges, require_hurwitz=True)
    ups = check_coupling(Ups, system.dt, edges, require_hurwitz=False)
    return {"n_robots": system.q, "potential_edges": len(edges), "Lambda": lam, "Upsilon": ups,
            "ok": bool(lam["ok"] and ups["ok"]),
            "switching": "every selected neighbourhood's matrix is <= the assembled one elementwise, so its "
                         "Hurwitz certificate p covers all of them"}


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
