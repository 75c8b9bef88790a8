"""Team of omnidirectional (three-wheel) robots with dynamic neighbourhoods.

Paper, "System Dynamics" / "Simulation Settings".  Robot i (code index 0 = the
leader, 1..q-1 = followers) has state x_i = (p_x [m], p_y [m], theta [rad]) and
wheel speeds u_i = (u_1, u_2, u_3) [rad/s], |u_k| <= u_max.  In continuous time

    xdot_i = f_i(xbar_i) + g_i(theta_i) u_i,
    f_i    = (k sum_{j in N~_i} (p_i - p_j) / (||p_i - p_j|| + eps), 0)     [m/s, m/s, rad/s]
    g_i    = R(theta_i) (J^T)^{-1} R_w,   R_w = r I_3,

R(theta) the planar rotation (body -> world, z axis untouched), r the wheel
radius (R_w turns wheel angular speed [rad/s] into rim speed [m/s]; the paper's
R_i) and J the paper's matrix

    J = [[0, cos(pi/6), -cos(pi/6)], [-1, sin(pi/6), sin(pi/6)], [L, L, L]],

i.e. J^T maps the body twist (v_x, v_y, omega) to the three rim speeds: wheel k
sits at angle alpha_k in (180, -60, 60) degrees around the centre, at distance L,
and drives along (-sin alpha_k, cos alpha_k).  f_i is the paper's interaction
term: a bounded push (at most k per neighbour) away from the selected neighbours.

Discrete time (period dt, forward Euler, which is how the paper simulates):

    x_i+ = x_i + dt (f_i + clip_v(g_i u_i))

where clip_v scales the wheel-induced translational velocity down radially to
at most v_max ("translational velocity clipped at 1.0 m/s").  The clip is a
no-op whenever |u_k| <= u_affine := v_max / max_{|u|<=1} ||(g u)_xy|| (37.5 rad/s
for the defaults), so on that smaller control box the plant is exactly
control-affine, x_i + dt f_i + dt g_i u_i, which is what :meth:`f`/:meth:`g`
return.

Neighbourhoods are the paper's Top-(M-1) within the sensing radius
(:mod:`.neighbourhood`).  The neighbourhood signal of agent i is

    w_i = (slot states (K*3), slot mask (K), [leader position (2), followers only])

with K = M-1 slots (nearest first, padded with ``pad_state``); the mask switches
each slot's coupling term on or off.  The leader's position is assumed broadcast
to every follower (formation offsets are relative to it).  Because the slots
depend on x_i itself, w_i cannot be built from neighbour states alone:
:meth:`observe` is not available; use :meth:`observations` (all agents, from the
joint state) or :meth:`observe_local`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import numpy as np
import torch

from ...systems.base import Box, ExogenousAgent, InterconnectedSystem, Neighbour
from ...systems.configio import load_system_config, system_factory
from ...systems.neighbourhood import (Neighbourhood, communicable_matrix, gather_slots, pairwise_distances,
                                      top_k_neighbours)

#: wheel positions around the centre [deg]; with drive directions (-sin a, cos a)
#: they reproduce the paper's J (rows of J^T are (-sin a_k, cos a_k, L)).
WHEEL_ANGLES_DEG = (180.0, -60.0, 60.0)


def wheel_matrix(L: float) -> np.ndarray:
    """The paper's J (3, 3) for wheel-to-centre distance L [m]."""
    a = np.deg2rad(np.asarray(WHEEL_ANGLES_DEG))
    JT = np.stack([-np.sin(a), np.cos(a), np.full(3, float(L))], axis=1)  # rows: wheels
    JT[np.abs(JT) < 1e-15] = 0.0  # sin(pi) is 1.2e-16, the paper's entry is 0
    return JT.T


def body_from_wheels(r: float, L: float) -> np.ndarray:
    """(J^T)^{-1} R_w (3, 3): wheel speeds [rad/s] -> body twist (v_x, v_y [m/s], omega [rad/s])."""
    return np.linalg.inv(wheel_matrix(L).T) * float(r)


def wheels_from_body(r: float, L: float) -> np.ndarray:
    """R_w^{-1} J^T (3, 3): body twist -> wheel speeds [rad/s] (inverse of :func:`body_from_wheels`)."""
    return wheel_matrix(L).T / float(r)


def wheels_for_twist(system: "RobotTeamSystem", x: torch.Tensor, twist: torch.Tensor) -> torch.Tensor:
    """Wheel speeds (B, q, 3) [rad/s] that realise world twists ``twist`` (B, q, 3) =
    (v_x, v_y, omega) at the headings x[..., 2] (the policy's wheel map W R(theta)^T)."""
    W = torch.as_tensor(wheels_from_body(system.cfg.wheel_radius, system.cfg.wheel_distance), dtype=x.dtype)
    c, s = torch.cos(x[..., 2]), torch.sin(x[..., 2])
    body = torch.stack([c * twist[..., 0] + s * twist[..., 1], -s * twist[..., 0] + c * twist[..., 1], twist[..., 2]],
                       -1)
    return body @ W.T


def rotation(theta: torch.Tensor) -> torch.Tensor:
    """R(theta) (N, 3, 3), body -> world, for theta (N,)."""
    c, s = torch.cos(theta), torch.sin(theta)
    z, o = torch.zeros_like(theta), torch.ones_like(theta)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1),
                        torch.stack([z, z, o], -1)], -2)


def interaction_drift(p: torch.Tensor, slots_p: torch.Tensor, mask: torch.Tensor,
                      gain: float, eps: float) -> torch.Tensor:
    """The paper's f_il: k sum_j mask_j (p_i - p_j) / (||p_i - p_j|| + eps).

    p (..., 2), slots_p (..., K, 2), mask (..., K) -> (..., 2) [m/s]."""
    diff = p.unsqueeze(-2) - slots_p
    dist = torch.sqrt(torch.sum(diff * diff, dim=-1, keepdim=True))
    return gain * torch.sum(mask.unsqueeze(-1) * diff / (dist + eps), dim=-2)


def clip_speed(v: torch.Tensor, v_max: float) -> torch.Tensor:
    """Scale the translational part v[..., :2] down to norm <= v_max (direction kept)."""
    n = torch.sqrt(torch.sum(v[..., :2] ** 2, dim=-1, keepdim=True))
    scale = torch.clamp(v_max / torch.clamp(n, min=1e-12), max=1.0)
    return torch.cat([v[..., :2] * scale, v[..., 2:]], dim=-1)


# -- configuration -------------------------------------------------------------
def _pair(name: str, r: Sequence[float]) -> None:
    if len(r) != 2 or not (r[0] <= r[1]):
        raise ValueError(f"{name} must be [lo, hi] with lo <= hi, got {list(r)}")


@dataclass
class ObstacleConfig:
    """A static disc: centre [m] (2 values) and radius [m] > 0."""

    centre: List[float]
    radius: float

    def __post_init__(self) -> None:
        if len(self.centre) != 2:
            raise ValueError(f"centre must have 2 values [x, y], got {self.centre}")
        if not self.radius > 0:
            raise ValueError(f"radius must be > 0, got {self.radius}")


@dataclass
class PoseBoxConfig:
    """A box over one robot's state: x, y [m] and theta [rad] as [lo, hi]."""

    x: List[float]
    y: List[float]
    theta: List[float]

    def __post_init__(self) -> None:
        for name in ("x", "y", "theta"):
            _pair(name, getattr(self, name))

    def box(self) -> Box:
        return Box(np.array([self.x[0], self.y[0], self.theta[0]]), np.array([self.x[1], self.y[1], self.theta[1]]))


@dataclass
class APFGains:
    """Artificial-potential-field nominal controller (paper, "Simulation Settings").

    k_target, k_form [1/s]: attraction to the target (leader) / formation slot
    (followers); k_obs [m^3/s], k_agent [m^3/s]: repulsion (1/d - 1/d0)/d^2 inside
    the influence radii d_obs, d_agent [m] (d: distance to the obstacle's rim /
    between centres); k_cpl [1/s]: spring pushing agents apart below eps_cpl [m].
    k_heading [1/s] (ours, the paper leaves theta free): omega = -k_heading theta,
    so the team has one equilibrium.  d_floor [m] (ours): distances are floored
    here so the repulsion stays finite.  compensate_drift (ours): subtract the
    known interaction drift f_i so that the formation is an exact equilibrium."""

    k_target: float = 0.8
    k_form: float = 0.8
    k_obs: float = 6.0
    k_agent: float = 1.2
    d_obs: float = 2.5
    d_agent: float = 0.1
    k_cpl: float = 0.1
    eps_cpl: float = 0.1
    k_heading: float = 1.0
    d_floor: float = 0.02
    compensate_drift: bool = True

    def __post_init__(self) -> None:
        for name in ("k_target", "k_form", "k_obs", "k_agent", "k_cpl", "k_heading"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("d_obs", "d_agent", "eps_cpl", "d_floor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


def _default_obstacles() -> List[ObstacleConfig]:
    return [ObstacleConfig([6.0, 1.0], 1.0), ObstacleConfig([10.0, -1.5], 1.2), ObstacleConfig([14.0, 1.0], 1.1)]


@dataclass
class RobotTeamConfig:
    """Everything that defines the robot team (units: m, rad, s, rad/s)."""

    n_robots: int = 4
    dt: float = 0.05
    n_steps: int = 600
    wheel_radius: float = 0.02
    wheel_distance: float = 0.2
    u_max: float = 40.0
    v_max: float = 1.0
    sensing_radius: float = 2.0
    max_neighbours: int = 2
    interaction_gain: float = 0.05
    interaction_eps: float = 0.05
    pad_state: List[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    communicable: Optional[List[List[int]]] = None
    target: List[float] = field(default_factory=lambda: [20.0, 0.0])
    formation_offsets: List[List[float]] = field(default_factory=lambda: [[-1.0, 1.0], [-1.0, -1.0], [-2.0, 0.0]])
    obstacles: List[ObstacleConfig] = field(default_factory=_default_obstacles)
    start: List[float] = field(default_factory=lambda: [0.0, 0.0])
    initial_spread: float = 0.2
    initial_heading: List[float] = field(default_factory=lambda: [-0.1, 0.1])
    goal_tolerance: float = 0.5
    goal_heading_tolerance: float = 0.3
    operating: PoseBoxConfig = field(default_factory=lambda: PoseBoxConfig([-4.0, 24.0], [-5.0, 5.0],
                                                                           [-math.pi, math.pi]))
    nominal: APFGains = field(default_factory=APFGains)

    def __post_init__(self) -> None:
        if self.n_robots < 2:
            raise ValueError(f"n_robots must be >= 2 (a leader and a follower), got {self.n_robots}")
        for name in ("dt", "wheel_radius", "wheel_distance", "u_max", "v_max", "sensing_radius",
                     "interaction_eps", "goal_tolerance", "goal_heading_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {self.n_steps}")
        if self.max_neighbours < 0:
            raise ValueError(f"max_neighbours must be >= 0, got {self.max_neighbours}")
        if self.interaction_gain < 0 or self.initial_spread < 0:
            raise ValueError("interaction_gain and initial_spread must be >= 0")
        if len(self.pad_state) != 3:
            raise ValueError(f"pad_state must have 3 values (x, y, theta), got {self.pad_state}")
        for name in ("target", "start"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"{name} must be [x, y], got {getattr(self, name)}")
        _pair("initial_heading", self.initial_heading)
        if len(self.formation_offsets) != self.n_robots - 1:
            raise ValueError(f"formation_offsets needs one [dx, dy] per follower ({self.n_robots - 1}), "
                             f"got {len(self.formation_offsets)}")
        for k, o in enumerate(self.formation_offsets):
            if len(o) != 2:
                raise ValueError(f"formation_offsets[{k}] must be [dx, dy], got {o}")
        if self.communicable is not None:
            communicable_matrix(self.n_robots, self.communicable)  # raises on bad entries
        op = self.operating.box()
        for k in range(self.n_robots):
            for name, pt in (("equilibrium", self._goal_xy(k)), ("start", self._start_xy(k))):
                m = self.initial_spread if name == "start" else self.goal_tolerance
                if not (np.all(pt - m >= op.lo[:2]) and np.all(pt + m <= op.hi[:2])):
                    raise ValueError(f"robot {k}: {name} box around {pt.tolist()} leaves the operating box")

    def _goal_xy(self, k: int) -> np.ndarray:
        t = np.asarray(self.target, dtype=np.float64)
        return t if k == 0 else t + np.asarray(self.formation_offsets[k - 1], dtype=np.float64)

    def _start_xy(self, k: int) -> np.ndarray:
        s = np.asarray(self.start, dtype=np.float64)
        return s if k == 0 else s + np.asarray(self.formation_offsets[k - 1], dtype=np.float64)


# -- the system ----------------------------------------------------------------
class RobotTeamSystem(InterconnectedSystem):
    """The robot team as an :class:`InterconnectedSystem` with dynamic neighbourhoods.

    Shapes: x (B, q, 3), u (B, q, 3); there are no exogenous agents, so e is
    (B, 0) or None everywhere.  ``neighbours(i)`` lists the *potential* neighbours
    (the communicable agents N^c_i); which of them fill the K slots at a given
    state is decided by :meth:`neighbourhood`.
    """

    state_dim = 3
    control_dim = 3
    state_labels = ("x", "y", "theta")

    def __init__(self, cfg: RobotTeamConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else RobotTeamConfig()
        c = self.cfg
        self.q = int(c.n_robots)
        self.dt = float(c.dt)
        self.n_slots = int(c.max_neighbours)
        self.comm = communicable_matrix(self.q, c.communicable)
        self._B = torch.as_tensor(body_from_wheels(c.wheel_radius, c.wheel_distance), dtype=torch.float64)
        self._op = c.operating.box()
        self.obstacle_centres = np.array([o.centre for o in c.obstacles], dtype=np.float64).reshape(-1, 2)
        self.obstacle_radii = np.array([o.radius for o in c.obstacles], dtype=np.float64)

    # -- structure ---------------------------------------------------------
    def neighbours(self, i: int) -> Sequence[Neighbour]:
        """Potential neighbours N^c_i (index order); the state-dependent choice is :meth:`neighbourhood`."""
        self._check_agent(i)
        return [Neighbour(int(j)) for j in torch.nonzero(self.comm[i]).flatten().tolist()]

    @property
    def exogenous_agents(self) -> Sequence[ExogenousAgent]:
        return []

    def has_leader_context(self, i: int) -> bool:
        return i > 0

    def obs_dim(self, i: int) -> int:
        self._check_agent(i)
        return self.n_slots * 4 + (2 if self.has_leader_context(i) else 0)

    def obs_labels(self, i: int) -> List[str]:
        labels = [f"s{k}_{lab}" for k in range(self.n_slots) for lab in self.state_labels]
        labels += [f"m{k}" for k in range(self.n_slots)]
        return labels + (["lead_x", "lead_y"] if self.has_leader_context(i) else [])

    def split_obs(self, i: int, w: torch.Tensor):
        """w (N, obs_dim(i)) -> (slots (N, K, 3), mask (N, K), leader_xy (N, 2) or None)."""
        K = self.n_slots
        slots = w[:, :3 * K].reshape(-1, K, 3)
        mask = w[:, 3 * K:4 * K]
        lead = w[:, 4 * K:4 * K + 2] if self.has_leader_context(i) else None
        return slots, mask, lead

    def neighbourhood(self, x: torch.Tensor) -> Neighbourhood:
        """Top-(M-1) neighbourhoods of all agents at joint states x (B, q, 3)."""
        return top_k_neighbours(x[..., :2], self.n_slots, self.cfg.sensing_radius, self.comm)

    def agent_mask(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's A(x): (B, q, q), A[b, i, j] = 1 iff j in N_i(x) (A_ii = 1)."""
        return self.neighbourhood(x).agent_mask(x.dtype)

    def observations(self, x: torch.Tensor, e: Optional[torch.Tensor] = None) -> List[torch.Tensor]:
        """[w_i (B, obs_dim(i))] for every agent, from the joint state x (B, q, 3)."""
        nbh = self.neighbourhood(x)
        slots = gather_slots(x, nbh, self.cfg.pad_state)
        mask = nbh.slot_mask(x.dtype)
        B = x.shape[0]
        out = []
        for i in range(self.q):
            parts = [slots[:, i].reshape(B, -1), mask[:, i]]
            if self.has_leader_context(i):
                parts.append(x[:, 0, :2])
            out.append(torch.cat(parts, dim=1))
        return out

    def observe_local(self, i: int, x_i: torch.Tensor, others: torch.Tensor) -> torch.Tensor:
        """w_i (N, obs_dim(i)) from agent i's state x_i (N, 3) and all agents' states
        others (N, q, 3) (row i is replaced by x_i)."""
        x = others.clone()
        x[:, i] = x_i
        return self.observations(x)[i]

    def observe(self, i: int, nbr_states: Sequence[torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError(
            "robots: the Top-(M-1) neighbourhood depends on the agent's own state, which observe(i, nbr_states) "
            "does not receive; use observations(x) or observe_local(i, x_i, x)")

    # -- dynamics ------------------------------------------------------------
    def drift(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Continuous-time f_i (N, 3) [m/s, m/s, rad/s] for x (N, 3), w (N, obs_dim(i))."""
        slots, mask, _ = self.split_obs(i, w)
        fxy = interaction_drift(x[:, :2], slots[:, :, :2], mask, self.cfg.interaction_gain, self.cfg.interaction_eps)
        return torch.cat([fxy, torch.zeros_like(x[:, 2:3])], dim=1)

    def input_matrix(self, x: torch.Tensor) -> torch.Tensor:
        """Continuous-time g_i = R(theta) (J^T)^{-1} r: (N, 3, 3), wheel speeds -> world twist."""
        return rotation(x[:, 2]) @ self._B.to(dtype=x.dtype, device=x.device)

    def wheel_velocity(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """g_i u_i (..., 3) world twist for x (..., 3), u (..., 3), before the speed clip."""
        Bm = self._B.to(dtype=x.dtype, device=x.device)
        body = u @ Bm.T
        c, s = torch.cos(x[..., 2]), torch.sin(x[..., 2])
        vx = c * body[..., 0] - s * body[..., 1]
        vy = s * body[..., 0] + c * body[..., 1]
        return torch.stack([vx, vy, body[..., 2]], dim=-1)

    def f(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Discrete drift x + dt f_i (N, 3)."""
        return x + self.dt * self.drift(i, x, w)

    def g(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Discrete input matrix dt g_i (N, 3, 3) (exact for |u| <= :meth:`affine_wheel_limit`)."""
        return self.dt * self.input_matrix(x)

    def step_local(self, i: int, x: torch.Tensor, w: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x_i+ = x_i + dt (f_i + clip_v(g_i u_i)) (N, 3); u already in U."""
        return x + self.dt * (self.drift(i, x, w) + clip_speed(self.wheel_velocity(x, u), self.cfg.v_max))

    def affine_wheel_limit(self) -> float:
        """Largest uniform wheel bound [rad/s] under which the speed clip never acts
        (so the plant is exactly f + g u): v_max / max_{|u|_inf <= 1} ||(B u)_xy||."""
        Bxy = self._B.numpy()[:2]
        corners = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=np.float64)
        peak = float(np.max(np.linalg.norm(corners @ Bxy.T, axis=1)))  # convex norm: max at a vertex
        return min(self.cfg.u_max, self.cfg.v_max / peak)

    def step(self, x: torch.Tensor, e: Optional[torch.Tensor] = None, u: Optional[torch.Tensor] = None
             ) -> torch.Tensor:
        """Joint next state x+ (B, q, 3) for x (B, q, 3), u (B, q, 3) [rad/s]; e unused
        (no exogenous agents; pass None or (B, 0)).  Wheel speeds are saturated first."""
        u = self.saturated_wheels(x, u)
        nbh = self.neighbourhood(x)
        slots = gather_slots(x, nbh, self.cfg.pad_state)
        fxy = interaction_drift(x[..., :2], slots[..., :2], nbh.slot_mask(x.dtype),
                                self.cfg.interaction_gain, self.cfg.interaction_eps)
        fx = torch.cat([fxy, torch.zeros_like(x[..., 2:3])], dim=-1)
        return x + self.dt * (fx + clip_speed(self.wheel_velocity(x, u), self.cfg.v_max))

    def saturated_wheels(self, x: torch.Tensor, u: Optional[torch.Tensor]) -> torch.Tensor:
        """u clamped to +-u_max in x's dtype, after checking x (B, q, 3) and u (B, q, 3)."""
        if u is None:
            raise ValueError("u (B, q, 3) is required")
        if x.dim() != 3 or x.shape[1:] != (self.q, 3):
            raise ValueError(f"x must be (B, {self.q}, 3), got {tuple(x.shape)}")
        if u.shape != x.shape:
            raise ValueError(f"u must be (B, {self.q}, 3), got {tuple(u.shape)}")
        return torch.clamp(u.to(x.dtype), -self.cfg.u_max, self.cfg.u_max)

    # -- domains -------------------------------------------------------------
    def operating_box(self, i: int) -> Box:
        return self._op

    def initial_box(self, i: int) -> Box:
        self._check_agent(i)
        c, s = self.cfg, self.cfg.initial_spread
        p = c._start_xy(i)
        return Box(np.array([p[0] - s, p[1] - s, c.initial_heading[0]]),
                   np.array([p[0] + s, p[1] + s, c.initial_heading[1]]))

    def goal_box(self, i: int) -> Box:
        self._check_agent(i)
        c = self.cfg
        eq = self.equilibrium(i)
        m = np.array([c.goal_tolerance, c.goal_tolerance, c.goal_heading_tolerance])
        return Box(eq - m, eq + m)

    def unsafe_boxes(self, i: int) -> List[Box]:
        """Each obstacle's bounding square (all headings), clipped to X_i.

        A square *covers* its disc, so h < 0 proven on it implies h < 0 on the disc
        (sound, conservative).  Collisions between robots are unsafe too, but that
        set lives in xbar_i space, not in x_i space, so it is not a box here; see
        :meth:`collision_distance`."""
        out = []
        for c, r in zip(self.obstacle_centres, self.obstacle_radii):
            sq = Box(np.array([c[0] - r, c[1] - r, self._op.lo[2]]), np.array([c[0] + r, c[1] + r, self._op.hi[2]]))
            clip = self._op.intersect(sq)
            if clip is not None:
                out.append(clip)
        return out

    def _slot_box(self, boxes: Sequence[Box]) -> Box:
        """Hull of the given state boxes and the padding constant (what a slot can hold)."""
        pad = np.asarray(self.cfg.pad_state, dtype=np.float64)
        lo = np.minimum(np.min([b.lo for b in boxes], axis=0), pad)
        hi = np.maximum(np.max([b.hi for b in boxes], axis=0), pad)
        return Box(lo, hi)

    def _obs_box(self, i: int, boxes: Sequence[Box], leader: Box) -> Box:
        K = self.n_slots
        sb = self._slot_box(boxes) if boxes else Box(np.asarray(self.cfg.pad_state), np.asarray(self.cfg.pad_state))
        parts = [sb] * K + [Box(np.zeros(K), np.ones(K))]
        if self.has_leader_context(i):
            parts.append(Box(leader.lo[:2], leader.hi[:2]))
        return Box.product(parts)

    def observation_box(self, i: int) -> Box:
        """Slots in the hull of the potential neighbours' operating boxes (and the pad),
        mask in [0, 1], leader position in the leader's operating box."""
        self._check_agent(i)
        return self._obs_box(i, [self.operating_box(nb.index) for nb in self.neighbours(i)], self.operating_box(0))

    def initial_observation_box(self, i: int) -> Box:
        self._check_agent(i)
        return self._obs_box(i, [self.initial_box(nb.index) for nb in self.neighbours(i)], self.initial_box(0))

    def control_box(self, i: int) -> Box:
        return Box(np.full(3, -self.cfg.u_max), np.full(3, self.cfg.u_max))

    def equilibrium(self, i: int) -> np.ndarray:
        """Leader at the target, follower k at target + offset_k, heading 0."""
        self._check_agent(i)
        return np.concatenate([self.cfg._goal_xy(i), [0.0]])

    def equilibrium_state(self) -> np.ndarray:
        """(q, 3) joint equilibrium."""
        return np.stack([self.equilibrium(i) for i in range(self.q)])

    def equilibrium_observation(self, i: int) -> np.ndarray:
        """w_i at the joint equilibrium (neighbourhood evaluated there)."""
        x = torch.as_tensor(self.equilibrium_state(), dtype=torch.float64).unsqueeze(0)
        return self.observations(x)[i][0].numpy()

    # -- geometry for metrics and unsafe checks --------------------------------
    def obstacle_distance(self, pos: torch.Tensor) -> torch.Tensor:
        """(..., n_obs) centre distance minus radius [m] for positions pos (..., 2); < 0 inside."""
        c = torch.as_tensor(self.obstacle_centres, dtype=pos.dtype, device=pos.device)
        r = torch.as_tensor(self.obstacle_radii, dtype=pos.dtype, device=pos.device)
        return torch.linalg.norm(pos.unsqueeze(-2) - c, dim=-1) - r

    def collision_distance(self, x: torch.Tensor) -> torch.Tensor:
        """(B,) smallest centre-to-centre distance between two robots at x (B, q, 3)."""
        d = pairwise_distances(x[..., :2])
        eye = torch.eye(self.q, dtype=torch.bool, device=x.device)
        return torch.where(eye, torch.full_like(d, float("inf")), d).amin(dim=(1, 2))

    # -- control ---------------------------------------------------------------
    def nominal_local(self, i: int, y: torch.Tensor) -> torch.Tensor:
        """APF nominal law on y = (x_i, w_i) (N, 3 + obs_dim(i)) -> wheel speeds (N, 3) in U."""
        # robots_nominal builds on this module's kinematics, hence the late import
        from .nominal import apf_local
        return apf_local(self, i, y)

    def nominal_control(self, x: torch.Tensor, e: Optional[torch.Tensor] = None) -> torch.Tensor:
        """APF wheel speeds for all robots: x (B, q, 3) -> u (B, q, 3)."""
        ws = self.observations(x)
        return torch.stack([self.nominal_local(i, torch.cat([x[:, i], ws[i]], dim=1)) for i in range(self.q)], 1)

    def initial_states(self, n: int, generator: Optional[torch.Generator] = None,
                       dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """(n, q, 3) joint states drawn uniformly from the initial boxes."""
        return torch.stack([self.initial_box(i).sample(n, generator, dtype) for i in range(self.q)], dim=1)

    def _check_agent(self, i: int) -> None:
        if not (0 <= i < self.q):
            raise IndexError(f"agent index {i} out of range 0..{self.q - 1}")


# -- construction ----------------------------------------------------------------
robots_factory = system_factory(RobotTeamSystem, RobotTeamConfig, "robots",
                                entry_point="corwa_crown.scenarios.robots.system:robots_factory")


def load_robots_config(path: str, section: str = "system") -> RobotTeamConfig:
    """RobotTeamConfig from a YAML file's ``section`` (the ``name`` key is ignored)."""
    return load_system_config(RobotTeamConfig, path, section)
