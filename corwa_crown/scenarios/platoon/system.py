"""Vehicle platoon: one leader (exogenous, index 0 in the paper) and q followers.

Follower k (1..q; code index i = k-1) has state x = (s, v): spacing to its
predecessor [m] and its speed [m/s].  With period T and acceleration u [m/s^2]:

    s+ = s + T (v_pred - v),    v+ = v + T u,     u in [-u_max, u_max]

(forward Euler of s' = v_pred - v, v' = u, exact for piecewise-constant speeds).
v_pred is the predecessor's speed: the leader's v0 for follower 1, else v of
follower k-1.  The neighbourhood signal is w_i = v_pred (1-D), so a policy or
barrier on (s, v, v_pred) has 3 inputs.  Unsafe: s < s_min.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Sequence

import numpy as np
import torch
from torch import nn

from ...systems.base import Box, ExogenousAgent, InterconnectedSystem, Neighbour
from ...systems.configio import load_system_config, system_factory
from .leader import LeaderConfig, LeaderProfile, make_leader
from .nets import PlatoonNetsConfig, build_platoon_nets


@dataclass
class StateBoxConfig:
    """A box over one follower's state: s = [lo, hi] (m), v = [lo, hi] (m/s)."""

    s: List[float]
    v: List[float]

    def __post_init__(self) -> None:
        for name in ("s", "v"):
            r = getattr(self, name)
            if len(r) != 2 or r[0] > r[1]:
                raise ValueError(f"{name} must be [lo, hi] with lo <= hi, got {r}")

    def box(self) -> Box:
        return Box(np.array([self.s[0], self.v[0]]), np.array([self.s[1], self.v[1]]))


@dataclass
class NominalGains:
    """Linear follower law u = k_s (s - s* - headway (v - v*)) + k_v (v_pred - v),
    clipped to U.  Closed loop (constant v_pred) has characteristic polynomial
    s^2 + (k_v + k_s headway) s + k_s in continuous time: stable for k_s, k_v > 0.

    headway = 0 is the constant-spacing law; it is *string unstable*: a leader
    speed disturbance grows down the chain (worst-case l-infinity gain per
    follower ~1.1 for (0.3, 1.5)), which is why a 300-vehicle platoon under it
    collides.  headway > 0 is the constant time-headway law (desired spacing
    s* + headway (v - v*)); with (0.3, 1.5, 1.0) the speed response to the
    predecessor is monotone, the l-infinity gain is exactly 1 and the l2 string
    stability condition 2 k_v headway + k_s headway^2 >= 2 holds.  The
    equilibrium with v_pred = v* is still (s*, v*)."""

    k_s: float = 0.3
    k_v: float = 1.5
    headway: float = 0.0

    def __post_init__(self) -> None:
        if self.k_s <= 0 or self.k_v <= 0 or self.headway < 0:
            raise ValueError(f"need k_s > 0, k_v > 0, headway >= 0; got {self.k_s}, {self.k_v}, {self.headway}")


@dataclass
class PlatoonConfig:
    """Everything that defines the platoon (units: m, m/s, m/s^2, s)."""

    n_followers: int = 3
    dt: float = 0.1
    s_star: float = 20.0
    v_star: float = 15.0
    s_min: float = 5.0
    u_max: float = 5.0
    operating: StateBoxConfig = field(default_factory=lambda: StateBoxConfig([0.0, 40.0], [9.0, 21.0]))
    initial: StateBoxConfig = field(default_factory=lambda: StateBoxConfig([12.0, 28.0], [13.0, 17.0]))
    goal: StateBoxConfig = field(default_factory=lambda: StateBoxConfig([15.0, 25.0], [12.5, 17.5]))
    leader: LeaderConfig = field(default_factory=LeaderConfig)
    nominal: NominalGains = field(default_factory=NominalGains)

    def __post_init__(self) -> None:
        if self.n_followers < 1:
            raise ValueError(f"n_followers must be >= 1, got {self.n_followers}")
        if not (self.dt > 0 and self.u_max > 0):
            raise ValueError(f"dt and u_max must be > 0, got dt={self.dt}, u_max={self.u_max}")
        op, ini, goal = self.operating.box(), self.initial.box(), self.goal.box()
        if not op.contains_box(ini):
            raise ValueError(f"initial box {ini.lo}..{ini.hi} must lie in the operating box {op.lo}..{op.hi}")
        if not op.contains_box(goal):
            raise ValueError(f"goal box {goal.lo}..{goal.hi} must lie in the operating box {op.lo}..{op.hi}")
        star = np.array([self.s_star, self.v_star])
        if not goal.contains(star)[0]:
            raise ValueError(f"equilibrium (s*, v*) = {star} must lie in the goal box")
        if self.s_min <= self.operating.s[0] or self.s_min >= self.initial.s[0]:
            raise ValueError(f"need operating.s lo < s_min < initial.s lo, got s_min={self.s_min}")
        if not (self.operating.v[0] <= self.leader.speed_range[0] and self.leader.speed_range[1] <= self.operating.v[1]):
            raise ValueError("leader.speed_range must lie inside operating.v (followers track the leader)")


class LeaderAgent(ExogenousAgent):
    """Leader as an exogenous agent: e = v0 (1-D), d = a0, e+ = e + T d."""

    def __init__(self, cfg: LeaderConfig, dt: float) -> None:
        self.name = "leader"
        self.state_labels = ("v_0",)
        self.disturbance_labels = ("a_0",)
        self.state_dim = 1
        self.disturbance_dim = 1
        self.dt = float(dt)
        self.state_box = Box(np.array([cfg.speed_range[0]]), np.array([cfg.speed_range[1]]))
        self.initial_box = Box(np.array([cfg.initial_speed_range[0]]), np.array([cfg.initial_speed_range[1]]))
        self.disturbance_box = Box(np.array([cfg.accel_range[0]]), np.array([cfg.accel_range[1]]))

    def step(self, e: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return e + self.dt * d


class LinearFollowerLaw(nn.Module):
    """Unclipped nominal law on y = (s, v, v_pred) (N, 3) -> u (N, 1):
    u = k_s (s - s* - headway (v - v*)) + k_v (v_pred - v).  One constant affine
    map (CROWN-exact), written with Python-float constants only (auto_LiRPA 0.3
    cannot bound arithmetic with buffers for more than one box)."""

    def __init__(self, k_s: float, k_v: float, s_star: float, headway: float = 0.0, v_star: float = 0.0) -> None:
        super().__init__()
        self.k_s, self.k_v, self.s_star = float(k_s), float(k_v), float(s_star)
        self.headway, self.v_star = float(headway), float(v_star)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        u = (y[:, 0:1] - self.s_star) * self.k_s + (y[:, 2:3] - y[:, 1:2]) * self.k_v
        if self.headway != 0.0:
            u = u - (y[:, 1:2] - self.v_star) * (self.k_s * self.headway)
        return u


class PlatoonSystem(InterconnectedSystem):
    """The platoon as an :class:`InterconnectedSystem` (predecessor chain graph)."""

    state_dim = 2
    control_dim = 1
    state_labels = ("s", "v")

    def __init__(self, cfg: PlatoonConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else PlatoonConfig()
        self.q = int(self.cfg.n_followers)
        self.dt = float(self.cfg.dt)
        self.leader_agent = LeaderAgent(self.cfg.leader, self.dt)
        self._op = self.cfg.operating.box()
        self._ini = self.cfg.initial.box()
        self._goal = self.cfg.goal.box()
        self.nominal_law = LinearFollowerLaw(self.cfg.nominal.k_s, self.cfg.nominal.k_v, self.cfg.s_star,
                                             self.cfg.nominal.headway, self.cfg.v_star)

    # structure
    def neighbours(self, i: int) -> Sequence[Neighbour]:
        self._check_agent(i)
        return [Neighbour(0, exogenous=True)] if i == 0 else [Neighbour(i - 1)]

    @property
    def exogenous_agents(self) -> Sequence[ExogenousAgent]:
        return [self.leader_agent]

    def obs_dim(self, i: int) -> int:
        return 1

    def obs_labels(self, i: int) -> List[str]:
        """w_i is the predecessor's speed: v_0 (leader) for follower 1, else v_{k-1}."""
        return [f"v_{i}"]

    def observe(self, i: int, nbr_states: Sequence[torch.Tensor]) -> torch.Tensor:
        (p,) = nbr_states
        # leader state is v0 itself; a follower's state is (s, v): take v
        return p[:, 0:1] if i == 0 else p[:, 1:2]

    # dynamics
    def f(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        s, v = x[:, 0:1], x[:, 1:2]
        return torch.cat([s + self.dt * (w - v), v], dim=1)

    def g(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        gm = torch.zeros((x.shape[0], 2, 1), dtype=x.dtype, device=x.device)
        gm[:, 1, 0] = self.dt
        return gm

    def step_local(self, i: int, x: torch.Tensor, w: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        s, v = x[:, 0:1], x[:, 1:2]
        return torch.cat([s + self.dt * (w - v), v + self.dt * u], dim=1)

    # domains
    def operating_box(self, i: int) -> Box:
        return self._op

    def initial_box(self, i: int) -> Box:
        return self._ini

    def goal_box(self, i: int) -> Box:
        return self._goal

    def unsafe_boxes(self, i: int) -> List[Box]:
        return [Box(np.array([self._op.lo[0], self._op.lo[1]]), np.array([self.cfg.s_min, self._op.hi[1]]))]

    def observation_box(self, i: int) -> Box:
        self._check_agent(i)
        if i == 0:
            return self.leader_agent.state_box
        return Box(self._op.lo[1:2], self._op.hi[1:2])

    def initial_observation_box(self, i: int) -> Box:
        self._check_agent(i)
        if i == 0:
            return self.leader_agent.initial_box
        return Box(self._ini.lo[1:2], self._ini.hi[1:2])

    def goal_observation_box(self, i: int) -> Box:
        self._check_agent(i)
        if i == 0:
            return self.leader_agent.state_box
        g = self.goal_box(i - 1)
        return Box(g.lo[1:2], g.hi[1:2])

    def control_box(self, i: int) -> Box:
        return Box(np.array([-self.cfg.u_max]), np.array([self.cfg.u_max]))

    def equilibrium(self, i: int) -> np.ndarray:
        return np.array([self.cfg.s_star, self.cfg.v_star])

    def equilibrium_observation(self, i: int) -> np.ndarray:
        """The predecessor (or the leader) cruises at v*."""
        return np.array([self.cfg.v_star])

    # control
    def nominal_local(self, i: int, y: torch.Tensor) -> torch.Tensor:
        """Clipped linear law on y = (s, v, v_pred) (N, 3) -> u (N, 1)."""
        return torch.clamp(self.nominal_law(y), -self.cfg.u_max, self.cfg.u_max)

    def nominal_control(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Clipped linear law, x (B, q, 2), e = v0 (B,) or (B, 1) -> u (B, q, 1)."""
        return super().nominal_control(x, self._as_col(e, x))

    def step(self, x: torch.Tensor, e: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x (B, q, 2), leader speed v0 (B,) or (B, 1), u (B, q) or (B, q, 1) -> x+ (B, q, 2).

        Controls are saturated to [-u_max, u_max] first (actuator limits)."""
        if x.dim() != 3 or x.shape[1:] != (self.q, 2):
            raise ValueError(f"x must be (B, {self.q}, 2), got {tuple(x.shape)}")
        e = self._as_col(e, x)
        if u.dim() == 2:
            u = u.unsqueeze(-1)
        if u.shape != (x.shape[0], self.q, 1):
            raise ValueError(f"u must be (B, {self.q}) or (B, {self.q}, 1), got {tuple(u.shape)}")
        # vectorised form of the base step: predecessor speeds, then one Euler step
        u = self.clip_control(u)
        v = x[:, :, 1]
        v_pred = torch.cat([e, v[:, :-1]], dim=1)
        s_next = x[:, :, 0] + self.dt * (v_pred - v)
        v_next = v + self.dt * u[:, :, 0]
        return torch.stack([s_next, v_next], dim=2)

    def make_leader(self) -> LeaderProfile:
        return make_leader(self.cfg.leader, self.dt)

    def is_unsafe(self, x: torch.Tensor) -> torch.Tensor:
        """(B, q) bool: spacing below s_min."""
        return x[..., 0] < self.cfg.s_min

    # -- certificate nets -------------------------------------------------------------
    def build_nets(self, cfg):
        """Nets with the platoon priors: the headway barrier and the linear follower law."""
        return build_platoon_nets(self, cfg)

    # -- reuse ---------------------------------------------------------------------
    def dynamics_id(self, i: int) -> str:
        """Every platoon class (and subclass) runs the same forward-Euler follower model."""
        return "platoon.forward_euler"

    def with_agents(self, n: int, topology: str = "chain") -> "PlatoonSystem":
        """The n-follower chain (or ring road) with this configuration (a reuse target)."""
        import dataclasses

        from .targets import PlatoonTarget

        return PlatoonTarget(dataclasses.replace(self.cfg, n_followers=int(n)), topology=topology)

    # helpers
    def _as_col(self, e: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        e = torch.as_tensor(e, dtype=x.dtype, device=x.device)
        if e.dim() == 1:
            e = e.unsqueeze(1)
        if e.shape != (x.shape[0], 1):
            raise ValueError(f"leader speed must be (B,) or (B, 1) with B={x.shape[0]}, got {tuple(e.shape)}")
        return e

    def _check_agent(self, i: int) -> None:
        if not (0 <= i < self.q):
            raise IndexError(f"agent index {i} out of range 0..{self.q - 1}")


platoon_factory = system_factory(PlatoonSystem, PlatoonConfig, "platoon",
                                 entry_point="corwa_crown.scenarios.platoon.system:platoon_factory")
platoon_factory.nets_config_class = PlatoonNetsConfig  # nets.headway_* configure the barrier prior


def load_platoon_config(path: str, section: str = "system") -> PlatoonConfig:
    """PlatoonConfig from a YAML file's ``section`` (the ``name`` key is ignored)."""
    return load_system_config(PlatoonConfig, path, section)
