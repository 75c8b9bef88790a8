"""Lyapunov network, positive definite and radially unbounded by construction.

    z = (x - x*) / scale
    V(x) = |phi(z)|_1 + |R z|_1 + eps |z|_1          (N, n) -> (N, 1)     (quad="abs")
    V(x) = |phi(z)|_1 + |R z|_2^2 + eps |z|_1        (quad="square")
    (phi="square": |phi(z)|_2^2 in place of |phi(z)|_1)

phi is a bias-free tanh/ReLU MLP, so phi(0) = 0 exactly and V(x*) = 0 with no
constant subgraph; eps > 0 makes V(x) >= eps |z|_1 > 0 for x != x*, and radially
unbounded.  Only Linear, Tanh/ReLU, abs, square, sum and constant ops appear.
quad="square" makes the R part smooth at x* (no kink), so a small disturbance
at the equilibrium raises V only to second order; useful when the Lyapunov
condition must absorb a bounded disturbance with a small slack.
phi="square" does the same for the MLP part: |phi(z)|_2^2 instead of |phi(z)|_1.
With phi="abs" a trained phi has slope O(1) at x*, and the Lyapunov query at a
disturbed equilibrium (platoon: leader off v*) then needs a slack of first order
in the disturbance; only eps |z|_1 (eps small) keeps a kink.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from .mlp import MLP, Normalize


class LyapunovNet(nn.Module):
    def __init__(self, x_star: Sequence[float], scale: Sequence[float], hidden: Sequence[int] = (16, 16),
                 features: int = 8, act: str = "tanh", eps: float = 0.05, quad_rank: int = 2,
                 quad: str = "abs", phi: str = "abs") -> None:
        super().__init__()
        n = len(x_star)
        if eps <= 0:
            raise ValueError(f"eps must be > 0 for positive definiteness, got {eps}")
        if quad not in ("abs", "square"):
            raise ValueError(f"quad must be 'abs' or 'square', got {quad!r}")
        if phi not in ("abs", "square"):
            raise ValueError(f"phi must be 'abs' or 'square', got {phi!r}")
        self.quad, self.phi_form = quad, phi
        self.state_dim = n
        self.eps = float(eps)
        self.norm = Normalize(n, centre=x_star, scale=scale)
        self.phi = MLP(n, features, hidden, act=act, bias=False)
        self.R = nn.Linear(n, quad_rank, bias=False)
        self.x_star = tuple(float(v) for v in x_star)  # informational; forward uses self.norm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.norm(x)
        p = self.phi.body(z)
        v = (p * p if self.phi_form == "square" else p.abs()).sum(dim=1, keepdim=True)
        r = self.R(z)
        v = v + (r * r if self.quad == "square" else r.abs()).sum(dim=1, keepdim=True)
        return v + self.eps * z.abs().sum(dim=1, keepdim=True)
