"""The speed-band chain certificate: a platoon certificate that transfers to any length.

docs/theory.md section 6.2 states and proves what it certifies; this module holds
its constants and its query modules.  Per follower i (state s_i [m], v_i [m/s]):

    e_i = s_i - s* - h (v_i - v*)          headway error [m]
    a_i = |e_i|                            component 1 of V_i [m]
    g_i = dist(v_i, [L, H])                component 2 of V_i [m/s]; [L, H] = the leader's
                                           speed range V0, so g_0 = 0 for the leader

under the platoon's nominal law u_i = clip(k_s e_i + (v_{i-1} - v_i) / h, +-u_max)
with k_v = 1/h.  Without saturation e_i+ = (1 - T h k_s) e_i exactly (the predecessor
drops out) and v_i+ is a convex combination of v_i, v_{i-1} plus T k_s e_i, so

    a_i+ <= (1 - T lam_a) a_i + T delta_a
    g_i+ <= (1 - T alpha) g_i + T alpha g_{i-1} + T kappa a_i + T delta_g

with alpha = 1/h, lam_a < h k_s, kappa > k_s and tiny delta > 0.  The chain gain
g_{i-1} -> g_i is exactly 1 (a follower tracks its predecessor's speed with DC gain
1, theory 6.1), so no uniform invariant level exists; instead the comparison system's
*trajectory* is bounded uniformly in N because a_i decays on its own
(reuse/band.py computes the bound for an N-vehicle chain).  Every query below is a
torch module whose outputs must all be > 0 on its input boxes; the boxes are split
at every kink (e = 0, v = L, v = H, v_pred = L, v_pred = H) so that the
piecewise-linear outputs are linear on each box except near isolated points.
"""
from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ..platoon.system import PlatoonConfig

BoxT = Tuple[np.ndarray, np.ndarray]
ROLES = ("lead", "follow")   # lead: reads the leader (follower 1); follow: reads a follower
KINDS = ("band_lyapunov", "band_barrier", "band_domain", "band_init", "band_goal")


@dataclass
class BandConfig:
    """Constants of the certificate (units: m, m/s, 1/s).  Lyapunov levels are per
    component: a (headway error, m) and g (speed-band distance, m/s).

    rate_a: Lambda_aa = -rate_a * h * k_s (a fraction < 1 of the exact decay rate);
    kappa_factor: Lambda_ga = kappa_factor * k_s (> 1: slack on the e -> v coupling);
    delta_a, delta_g: additive slack (> 0 so that every output is strictly positive);
    box_a, box_g: levels B of the verified box {a <= B_a, g <= B_g};
    init_a, init_g: initial levels z(0) (proven on the initial box by band_init);
    goal_a, goal_g: goal levels c_hat ({a <= c_hat_a, g <= c_hat_g} lies in int G);
    barrier_rate: mu in the barrier query, h_i = s_i - s_min, Upsilon = -mu I."""

    rate_a: float = 0.95
    kappa_factor: float = 1.02
    delta_a: float = 1e-7
    delta_g: float = 1e-7
    box_a: float = 3.51
    box_g: float = 2.45
    init_a: float = 3.501
    init_g: float = 1e-3
    goal_a: float = 0.5
    goal_g: float = 0.9
    barrier_rate: float = 6.0

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"band.{k} must be a finite number > 0, got {v!r}")
        if not self.rate_a < 1.0:
            raise ValueError(f"band.rate_a must be < 1 (a fraction of the exact rate), got {self.rate_a}")
        if not self.kappa_factor >= 1.0:
            raise ValueError(f"band.kappa_factor must be >= 1, got {self.kappa_factor}")
        if not (self.init_a <= self.box_a and self.init_g <= self.box_g):
            raise ValueError("band.init_a/init_g must not exceed box_a/box_g")


@dataclass(frozen=True)
class BandConstants:
    """Everything a query computes with, from a PlatoonConfig and a BandConfig."""

    dt: float
    s_star: float
    v_star: float
    s_min: float
    u_max: float
    headway: float
    k_s: float
    k_v: float
    band_lo: float
    band_hi: float
    lam_a: float
    alpha: float
    gamma: float
    kappa: float
    delta_a: float
    delta_g: float
    box_a: float
    box_g: float
    init_a: float
    init_g: float
    goal_a: float
    goal_g: float
    mu: float
    operating: Tuple[Tuple[float, float], Tuple[float, float]]
    initial: Tuple[Tuple[float, float], Tuple[float, float]]
    goal: Tuple[Tuple[float, float], Tuple[float, float]]

    @classmethod
    def make(cls, p: PlatoonConfig, b: BandConfig) -> "BandConstants":
        n = p.nominal
        if not n.headway > 0:
            raise ValueError("system.nominal.headway must be > 0 for the band certificate")
        if abs(n.k_v * n.headway - 1.0) > 1e-12:
            raise ValueError(f"the band certificate needs system.nominal.k_v = 1 / headway "
                             f"(got k_v = {n.k_v}, headway = {n.headway}): then the headway error "
                             f"decays independently of the predecessor")
        lam = n.headway * n.k_s
        if not lam * p.dt <= 1.0:
            raise ValueError(f"need dt * headway * k_s <= 1, got {lam * p.dt}")
        lo, hi = p.leader.speed_range
        box = lambda c: ((float(c.s[0]), float(c.s[1])), (float(c.v[0]), float(c.v[1])))
        return cls(dt=p.dt, s_star=p.s_star, v_star=p.v_star, s_min=p.s_min, u_max=p.u_max,
                   headway=n.headway, k_s=n.k_s, k_v=n.k_v, band_lo=float(lo), band_hi=float(hi),
                   lam_a=b.rate_a * lam, alpha=n.k_v, gamma=n.k_v, kappa=b.kappa_factor * n.k_s,
                   delta_a=b.delta_a, delta_g=b.delta_g, box_a=b.box_a, box_g=b.box_g,
                   init_a=b.init_a, init_g=b.init_g, goal_a=b.goal_a, goal_g=b.goal_g, mu=b.barrier_rate,
                   operating=box(p.operating), initial=box(p.initial), goal=box(p.goal))

    # the local comparison row of one follower, read by reuse/band.py
    def rows(self) -> Dict[str, float]:
        """Lambda entries of one follower: aa (a <- own a), gg (g <- own g), ga (g <- own a),
        gp (g <- predecessor g; 0 for the leader, whose g is 0 by (A)); delta; Upsilon."""
        return {"aa": -self.lam_a, "gg": -self.alpha, "ga": self.kappa, "gp": self.gamma,
                "delta_a": self.delta_a, "delta_g": self.delta_g, "upsilon": -self.mu}


def _relu(x: torch.Tensor) -> torch.Tensor:
    return torch.relu(x)


class _BandModule(nn.Module):
    """Shared formulas; every constant is a Python float (auto_LiRPA 0.3 bounds
    arithmetic with buffers for one box only)."""

    def __init__(self, k: BandConstants) -> None:
        super().__init__()
        for name, v in asdict(k).items():
            if isinstance(v, float):
                setattr(self, name, v)
        # flat tuples of floats: part of the module fingerprint (reuse/source.py)
        self.op_box = tuple(float(t) for pair in k.operating for t in pair)
        self.goal_box = tuple(float(t) for pair in k.goal for t in pair)

    def spacing(self, e: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return e + self.s_star + self.headway * (v - self.v_star)

    def headway_error(self, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return s - self.s_star - self.headway * (v - self.v_star)

    def band_dist(self, v: torch.Tensor) -> torch.Tensor:
        return _relu(v - self.band_hi) + _relu(self.band_lo - v)

    def policy(self, s, v, vp) -> torch.Tensor:
        """The platoon's nominal law, clipped (written with ReLUs)."""
        u = self.k_s * (s - self.s_star - self.headway * (v - self.v_star)) + self.k_v * (vp - v)
        w = _relu(u + self.u_max) - self.u_max
        return self.u_max - _relu(self.u_max - w)

    def step(self, s, v, vp):
        """Forward-Euler platoon step (docs/theory.md (P))."""
        u = self.policy(s, v, vp)
        return s + self.dt * (vp - v), v + self.dt * u


class BandLyapunov(_BandModule):
    """Inputs (e_i, v_i, v_pred) -> (N, 2): the a-row and the g-row of the comparison."""

    def __init__(self, k: BandConstants, role: str) -> None:
        super().__init__(k)
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        self.role = role

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        e, v, vp = z[:, 0:1], z[:, 1:2], z[:, 2:3]
        s1, v1 = self.step(self.spacing(e, v), v, vp)
        e1 = self.headway_error(s1, v1)
        a, a1 = _relu(e) + _relu(-e), _relu(e1) + _relu(-e1)
        g, g1 = self.band_dist(v), self.band_dist(v1)
        T = self.dt
        ya = (1.0 - T * self.lam_a) * a + T * self.delta_a - a1
        yg = (1.0 - T * self.alpha) * g + T * self.kappa * a + T * self.delta_g - g1
        if self.role == "follow":
            yg = yg + T * self.gamma * self.band_dist(vp)
        return torch.cat([ya, yg], dim=1)


class BandBarrier(_BandModule):
    """Inputs (e_i, v_i, v_pred) -> (N, 1): h(x+) - (1 - T mu) h(x), h = s - s_min."""

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        e, v, vp = z[:, 0:1], z[:, 1:2], z[:, 2:3]
        s = self.spacing(e, v)
        s1, _ = self.step(s, v, vp)
        return (s1 - self.s_min) - (1.0 - self.dt * self.mu) * (s - self.s_min)


class BandDomain(_BandModule):
    """Inputs (e_i, v_i) -> (N, 5): s - s_min and the four margins of the operating box."""

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        e, v = z[:, 0:1], z[:, 1:2]
        s = self.spacing(e, v)
        slo, shi, vlo, vhi = self.op_box
        return torch.cat([s - self.s_min, s - slo, shi - s, v - vlo, vhi - v], dim=1)


class BandInit(_BandModule):
    """Inputs (s_i, v_i) -> (N, 2): init_a - a and init_g - g on the initial box."""

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        s, v = z[:, 0:1], z[:, 1:2]
        e = self.headway_error(s, v)
        return torch.cat([self.init_a - (_relu(e) + _relu(-e)), self.init_g - self.band_dist(v)], dim=1)


class BandGoal(_BandModule):
    """Inputs (e_i, v_i) on {a <= c_hat_a, g <= c_hat_g} -> (N, 4): margins of the goal box."""

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        e, v = z[:, 0:1], z[:, 1:2]
        s = self.spacing(e, v)
        slo, shi, vlo, vhi = self.goal_box
        return torch.cat([s - slo, shi - s, v - vlo, vhi - v], dim=1)


def _cuts(lo: float, hi: float, pts: Sequence[float]) -> List[Tuple[float, float]]:
    xs = [lo] + sorted(p for p in pts if lo < p < hi) + [hi]
    return list(zip(xs[:-1], xs[1:]))


def split_boxes(ranges: Sequence[Tuple[float, float]], kinks: Sequence[Sequence[float]]) -> List[BoxT]:
    """The product box of ``ranges`` cut at every kink of each dimension."""
    parts = [_cuts(lo, hi, ks) for (lo, hi), ks in zip(ranges, kinks)]
    return [(np.array([p[0] for p in c]), np.array([p[1] for p in c])) for c in itertools.product(*parts)]


@dataclass
class BandQuery:
    """One query: ``name`` = '<kind>_<follower>' (1-based), module, input boxes
    (outputs must be > 0 on their union), input labels."""

    name: str
    kind: str
    follower: int
    role: str
    module: nn.Module
    boxes: List[BoxT]
    labels: Tuple[str, ...]

    @property
    def n_in(self) -> int:
        return int(self.boxes[0][0].shape[0])

    @property
    def agent(self) -> int:
        return self.follower - 1

    @property
    def tags(self) -> dict:
        return {"follower": self.follower, "role": self.role}

    def spec(self):
        from ...certificate.query import query_spec
        return query_spec(self)


def state_box(k: BandConstants, level_a: float, level_g: float) -> List[Tuple[float, float]]:
    """(e, v) ranges of {a <= level_a, g <= level_g}."""
    return [(-level_a, level_a), (k.band_lo - level_g, k.band_hi + level_g)]


def agent_queries(k: BandConstants, follower: int, role: str) -> List[BandQuery]:
    """The five queries of one follower (1-based index) in ``role``."""
    own = state_box(k, k.box_a, k.box_g)
    pred = (k.band_lo, k.band_hi) if role == "lead" else own[1]
    kv = [[0.0], [k.band_lo, k.band_hi]]
    step_boxes = split_boxes(own + [pred], kv + [[k.band_lo, k.band_hi]])
    lab3 = ("e_i", "v_i", "v_pred")
    (slo, shi), (vlo, vhi) = k.initial
    out = [
        BandQuery(f"band_lyapunov_{follower}", "band_lyapunov", follower, role,
                  BandLyapunov(k, role).double(), step_boxes, lab3),
        BandQuery(f"band_barrier_{follower}", "band_barrier", follower, role,
                  BandBarrier(k).double(), step_boxes, lab3),
        BandQuery(f"band_domain_{follower}", "band_domain", follower, role,
                  BandDomain(k).double(), split_boxes(own, kv), ("e_i", "v_i")),
        BandQuery(f"band_init_{follower}", "band_init", follower, role,
                  BandInit(k).double(), [(np.array([slo, vlo]), np.array([shi, vhi]))], ("s_i", "v_i")),
        BandQuery(f"band_goal_{follower}", "band_goal", follower, role,
                  BandGoal(k).double(), split_boxes(state_box(k, k.goal_a, k.goal_g), kv),
                  ("e_i", "v_i")),
    ]
    return out


def role_of(follower: int) -> str:
    """Role of follower i (1-based) in a chain behind the leader."""
    return "lead" if follower == 1 else "follow"


def build_band_queries(k: BandConstants, n_followers: int) -> List[BandQuery]:
    """All queries of an n-follower chain source, follower by follower."""
    return [q for i in range(1, n_followers + 1) for q in agent_queries(k, i, role_of(i))]


def band_controller(k: BandConstants):
    """Controller (x (B, N, 2), v0 (B,)) -> u (B, N) for corwa_crown.scenarios.platoon.sim.rollout:
    the certified law applied to every follower of a chain of any length."""
    m = _BandModule(k)

    def ctrl(x: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float64)
        v = x[:, :, 1]
        vp = torch.cat([v0.to(torch.float64).reshape(-1, 1), v[:, :-1]], dim=1)
        with torch.no_grad():
            return m.policy(x[:, :, 0], v, vp)

    return ctrl


def band_values(k: BandConstants, x: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(a, g) of states x (..., 2) = (s, v): numpy, for checking trajectories."""
    s, v = x[..., 0], x[..., 1]
    e = s - k.s_star - k.headway * (v - k.v_star)
    g = np.maximum(v - k.band_hi, 0.0) + np.maximum(k.band_lo - v, 0.0)
    return np.abs(e), g
