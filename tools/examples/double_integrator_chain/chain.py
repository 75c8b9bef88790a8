"""Three chained double integrators: a user-defined system for corwa-crown.

Agent i (i = 1..q) has position p_i [m] and velocity v_i [m/s]; it is tied to its
predecessor by a spring of stiffness k_c (agent 1 to an anchor whose position jumps
anywhere in [-a, a] every step).  With period T and acceleration u_i in [-u_max, u_max]:

    p+ = p + T v,    v+ = v + T (u + k_c (w - p)),    w = predecessor position

Unsafe: |p| >= p_unsafe.  The nominal law is u = -k_p p - k_d v (decentralised).
The barrier prior is h = h_level - |p|; with h_level < p_unsafe it is strictly negative
on the closed unsafe set (h_level = p_unsafe makes h = 0 on its boundary |p| = p_unsafe,
where the query "h < 0 on the unsafe set" fails on a line the verifier cannot close).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence

import numpy as np
import torch
from torch import nn

from corwa_crown.systems import Box, ExogenousAgent, InterconnectedSystem, Neighbour, system_factory


@dataclass
class ChainConfig:
    n_agents: int = 3
    dt: float = 0.1
    k_c: float = 0.2          # spring to the predecessor [1/s^2]
    k_p: float = 1.0          # nominal law gains
    k_d: float = 2.5
    u_max: float = 8.0
    anchor: float = 0.05      # anchor position range [-a, a] [m]
    box: float = 2.0          # operating box |p|, |v| <= box
    initial: float = 0.5      # initial box |p|, |v| <= initial
    goal: float = 0.3         # goal box |p|, |v| <= goal
    p_unsafe: float = 1.8     # unsafe: |p| >= p_unsafe
    h_level: float = 1.8      # barrier prior h = h_level - |p| (< p_unsafe: strictly negative on the unsafe set)


class Anchor(ExogenousAgent):
    """Exogenous anchor: e = position, e+ = d with d in [-a, a]."""

    def __init__(self, a: float) -> None:
        self.name, self.state_dim, self.disturbance_dim = "anchor", 1, 1
        self.state_box = self.initial_box = self.disturbance_box = Box(np.array([-a]), np.array([a]))

    def step(self, e: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return d


class LinearLaw(nn.Module):
    """u = -k_p p - k_d v on y = (p, v, w) (N, 3) -> (N, 1); Python-float constants only."""

    def __init__(self, k_p: float, k_d: float) -> None:
        super().__init__()
        self.k_p, self.k_d = float(k_p), float(k_d)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        return y[:, 0:1] * (-self.k_p) + y[:, 1:2] * (-self.k_d)


class DistancePrior(nn.Module):
    """Barrier prior (level - |p|) / unit on y = (p, v, w): negative where |p| > level."""

    def __init__(self, level: float, unit: float = 1.0) -> None:
        super().__init__()
        self.level, self.unit = float(level), float(unit)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        p = y[:, 0:1]
        return (self.level - torch.relu(p) - torch.relu(-p)) * (1.0 / self.unit)


class ChainSystem(InterconnectedSystem):
    state_dim, control_dim = 2, 1

    def __init__(self, cfg: ChainConfig | None = None) -> None:
        self.cfg = cfg or ChainConfig()
        self.q, self.dt = int(self.cfg.n_agents), float(self.cfg.dt)
        self.anchor = Anchor(self.cfg.anchor)
        self.law = LinearLaw(self.cfg.k_p, self.cfg.k_d)

    def _sq(self, r: float) -> Box:
        return Box(np.array([-r, -r]), np.array([r, r]))

    def neighbours(self, i: int) -> Sequence[Neighbour]:
        return [Neighbour(0, exogenous=True)] if i == 0 else [Neighbour(i - 1)]

    @property
    def exogenous_agents(self) -> Sequence[ExogenousAgent]:
        return [self.anchor]

    def obs_dim(self, i: int) -> int:
        return 1

    def observe(self, i: int, nbr_states: Sequence[torch.Tensor]) -> torch.Tensor:
        return nbr_states[0][:, 0:1]          # the anchor's or the predecessor's position

    def f(self, i, x, w):
        p, v = x[:, 0:1], x[:, 1:2]
        return torch.cat([p + self.dt * v, v + (self.dt * self.cfg.k_c) * (w - p)], dim=1)

    def g(self, i, x, w):
        gm = torch.zeros((x.shape[0], 2, 1), dtype=x.dtype)
        gm[:, 1, 0] = self.dt
        return gm

    def step_local(self, i, x, w, u):
        p, v = x[:, 0:1], x[:, 1:2]
        return torch.cat([p + self.dt * v, v + self.dt * u + (self.dt * self.cfg.k_c) * (w - p)], dim=1)

    def operating_box(self, i): return self._sq(self.cfg.box)
    def initial_box(self, i): return self._sq(self.cfg.initial)
    def goal_box(self, i): return self._sq(self.cfg.goal)

    def unsafe_boxes(self, i) -> List[Box]:
        b, pu = self.cfg.box, self.cfg.p_unsafe
        return [Box(np.array([pu, -b]), np.array([b, b])), Box(np.array([-b, -b]), np.array([-pu, b]))]

    def observation_box(self, i):
        return self.anchor.state_box if i == 0 else Box(np.array([-self.cfg.box]), np.array([self.cfg.box]))

    def initial_observation_box(self, i):
        return self.anchor.state_box if i == 0 else Box(np.array([-self.cfg.initial]), np.array([self.cfg.initial]))

    def goal_observation_box(self, i):
        return self.anchor.state_box if i == 0 else Box(np.array([-self.cfg.goal]), np.array([self.cfg.goal]))

    def control_box(self, i): return Box(np.array([-self.cfg.u_max]), np.array([self.cfg.u_max]))
    def equilibrium(self, i): return np.zeros(2)
    def equilibrium_observation(self, i): return np.zeros(1)

    def nominal_local(self, i, y):
        return torch.clamp(self.law(y), -self.cfg.u_max, self.cfg.u_max)

    # priors for the certificate nets (corwa_crown.certify.build_certificate_nets)
    def policy_prior(self, i): return LinearLaw(self.cfg.k_p, self.cfg.k_d)
    def barrier_prior(self, i): return DistancePrior(self.cfg.h_level)

    def with_agents(self, n: int) -> "ChainSystem":
        """The n-agent chain with these parameters (a reuse target)."""
        import dataclasses
        return ChainSystem(dataclasses.replace(self.cfg, n_agents=int(n)))


chain_factory = system_factory(ChainSystem, ChainConfig, "chain", entry_point="chain:chain_factory")
