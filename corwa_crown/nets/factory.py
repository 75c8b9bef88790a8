"""Build the per-agent certificate networks and couplings for a system.

:class:`CertificateNets` holds, for certified agents i = 0..q-1: V[i] on x_i
(or on y_i with ``V_input = "neighbourhood"``),
h[i] and pi[i] on y_i = (x_i, w_i), Lambda and Upsilon (CouplingMatrix on the
system's neighbour graph, exogenous neighbours excluded) and the slack delta.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np
import torch
from torch import nn

from ..systems.base import Box, InterconnectedSystem
from .barrier import BarrierNet
from .coupling import CouplingMatrix, NonnegVector
from .lyapunov import LyapunovNet
from .policy import BoundedPolicy


@dataclass
class NetsConfig:
    """Sizes and initial values; see the module docstrings for the formulas."""

    def __post_init__(self) -> None:
        if self.V_input not in ("state", "neighbourhood"):
            raise ValueError(f"nets.V_input must be 'state' or 'neighbourhood', got {self.V_input!r}")
        m = int(self.V_components)
        if m < 1:
            raise ValueError(f"nets.V_components must be >= 1, got {self.V_components}")
        if self.V_quad_rank % m or self.V_features % m:
            raise ValueError(f"nets.V_quad_rank ({self.V_quad_rank}) and nets.V_features ({self.V_features}) "
                             f"must be multiples of nets.V_components ({m})")
        if self.V_abs not in ("abs", "relu"):
            raise ValueError(f"nets.V_abs must be 'abs' or 'relu', got {self.V_abs!r}")

    hidden: List[int] = field(default_factory=lambda: [16, 16])
    act: str = "tanh"
    V_features: int = 8
    V_eps: float = 0.05
    V_quad_rank: int = 2
    V_quad: str = "abs"   # "abs": |R z|_1, "square": |R z|_2^2 (smooth at x*)
    V_phi: str = "abs"    # "abs": |phi(z)|_1, "square": |phi(z)|_2^2 (smooth at x*)
    # "state": V_i(x_i) (the paper's form); "neighbourhood": V_i(y_i), y_i = (x_i, w_i),
    # positive definite about (x_i*, w_i*).  The neighbourhood form sees the predecessor's
    # speed as a state (it changes by at most T u_max per step) instead of a value that may
    # jump anywhere in its box every step; docs/theory.md section 5.9.
    V_input: str = "state"
    # m > 1: a vector of m Lyapunov components per agent, Lambda and delta over all
    # q*m components (agent i owns components i*m .. i*m+m-1); docs/theory.md 5.10
    V_components: int = 1
    V_abs: str = "abs"    # "relu": |x| as relu(x) + relu(-x) in V (tighter CROWN bounds; nets/lyapunov.py)
    h_net_scale: float = 0.1
    pi_bound: str = "clamp"
    pi_net_scale: float = 0.0
    pi_anchor: bool = False   # pi(y*) = clip(prior(y*)) by construction (y* = equilibrium observation)
    lambda_diag_init: float = -0.2  # the nominal law contracts ~2.5 %/step (slow pole -0.25)
    lambda_diag_hi: float = -0.01
    lambda_offdiag_init: float = 0.1
    upsilon_diag_init: float = -1.0
    upsilon_diag_hi: float = 0.0
    upsilon_offdiag_init: float = 0.1
    delta_init: float = 0.05


def coupling_edges(system: InterconnectedSystem) -> list:
    """(i, j) for each certified neighbour j of certified agent i."""
    return [(i, nb.index) for i in range(system.q) for nb in system.neighbours(i) if not nb.exogenous]


def component_edges(system: InterconnectedSystem, m: int) -> list:
    """Edges of the component-level Lambda (q*m square): every component of agent i
    reads every component of each certified neighbour j; none within an agent, so
    a lower-triangular agent graph stays lower triangular (Hurwitz by construction)."""
    return [(i * m + k, j * m + l) for i, j in coupling_edges(system) for k in range(m) for l in range(m)]


def local_box(system: InterconnectedSystem, i: int) -> Box:
    """Box of y_i = (x_i, w_i): operating box x observation box."""
    return Box.product([system.operating_box(i), system.observation_box(i)])


class CertificateNets(nn.Module):
    def __init__(self, V: List[nn.Module], h: List[nn.Module], pi: List[nn.Module],
                 Lambda: CouplingMatrix, Upsilon: CouplingMatrix, delta: NonnegVector,
                 V_input: str = "state") -> None:
        super().__init__()
        m = int(getattr(V[0], "components", 1)) if V else 1
        if not (len(V) == len(h) == len(pi) == Upsilon.q) or Lambda.q != m * len(V):
            raise ValueError("V, h, pi, Upsilon must have q agents and Lambda q * V_components rows")
        if V_input not in ("state", "neighbourhood"):
            raise ValueError(f"V_input must be 'state' or 'neighbourhood', got {V_input!r}")
        self.V, self.h, self.pi = nn.ModuleList(V), nn.ModuleList(h), nn.ModuleList(pi)
        self.Lambda, self.Upsilon, self.delta = Lambda, Upsilon, delta
        self.V_input = V_input

    @property
    def m(self) -> int:
        """Lyapunov components per agent."""
        return int(getattr(self.V[0], "components", 1))

    def comps(self, i: int) -> range:
        """Indices of agent i's components in Lambda, delta, b, c."""
        return range(i * self.m, (i + 1) * self.m)

    @property
    def V_on_neighbourhood(self) -> bool:
        return self.V_input == "neighbourhood"

    def V_value(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """V_i (N, m) at local state x (N, n) with observation w (N, obs_dim); w is
        ignored for state-input V."""
        return self.V[i](torch.cat([x, w], dim=1) if self.V_on_neighbourhood else x)

    @property
    def q(self) -> int:
        return len(self.V)

    def act(self, system: InterconnectedSystem, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Decentralised controls u (B, q, m) = pi_i(x_i, w_i) for x (B, q, n), e (B, n_exo)."""
        if e.dim() == 1:
            e = e.unsqueeze(1)
        ws = system.observations(x, e)
        return torch.stack([self.pi[i](torch.cat([x[:, i, :], ws[i]], dim=1)) for i in range(self.q)], dim=1)

    def values(self, system: InterconnectedSystem, x: torch.Tensor, e: torch.Tensor) -> tuple:
        """(V (B, q), h (B, q)) at global states x (B, q, n), e (B, n_exo); with
        several Lyapunov components V_i is their sum (for plots)."""
        if e.dim() == 1:
            e = e.unsqueeze(1)
        ws = system.observations(x, e)
        V = torch.cat([self.V_value(i, x[:, i, :], ws[i]).sum(dim=1, keepdim=True) for i in range(self.q)], dim=1)
        h = torch.cat([self.h[i](torch.cat([x[:, i, :], ws[i]], dim=1)) for i in range(self.q)], dim=1)
        return V, h


def build_nets(system: InterconnectedSystem, cfg: NetsConfig,
               barrier_prior: Optional[Callable[[int], nn.Module]] = None,
               policy_prior: Optional[Callable[[int], nn.Module]] = None) -> CertificateNets:
    """Generic builder; priors are per-agent factories (or None for no prior)."""
    V, h, pi = [], [], []
    for i in range(system.q):
        op = system.operating_box(i)
        yb = local_box(system, i)
        half = np.maximum(0.5 * yb.width, 1e-6)
        if cfg.V_input == "neighbourhood":
            v_centre = np.concatenate([system.equilibrium(i), system.equilibrium_observation(i)])
            v_half = half
        else:
            v_centre, v_half = system.equilibrium(i), np.maximum(0.5 * op.width, 1e-6)
        V.append(LyapunovNet(v_centre, v_half, cfg.hidden,
                             cfg.V_features, cfg.act, cfg.V_eps, cfg.V_quad_rank, cfg.V_quad,
                             cfg.V_phi, cfg.V_components, cfg.V_abs))
        h.append(BarrierNet(yb.dim, barrier_prior(i) if barrier_prior else None, cfg.hidden, cfg.act,
                            yb.centre, half, cfg.h_net_scale))
        ub = system.control_box(i)
        anchor = (np.concatenate([system.equilibrium(i), system.equilibrium_observation(i)])
                  if cfg.pi_anchor else None)
        pi.append(BoundedPolicy(yb.dim, ub.lo, ub.hi, policy_prior(i) if policy_prior else None, cfg.hidden,
                                cfg.act, cfg.pi_bound, yb.centre, half, cfg.pi_net_scale, anchor=anchor))
    edges, m = coupling_edges(system), int(cfg.V_components)
    Lam = CouplingMatrix(system.q * m, component_edges(system, m), system.dt, diag_hi=cfg.lambda_diag_hi,
                         diag_init=cfg.lambda_diag_init, offdiag_init=cfg.lambda_offdiag_init)
    Ups = CouplingMatrix(system.q, edges, system.dt, diag_hi=cfg.upsilon_diag_hi,
                         diag_init=cfg.upsilon_diag_init, offdiag_init=cfg.upsilon_offdiag_init)
    return CertificateNets(V, h, pi, Lam, Ups, NonnegVector(system.q * m, cfg.delta_init), cfg.V_input)
