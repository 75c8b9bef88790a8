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

components = m > 1 gives a vector of m functions per agent (N, n) -> (N, m):
component k sums the R rows and phi features of its own group (quad_rank and
features are split evenly into m groups) plus eps |z|_1.  A vector Lyapunov
function with one component per closed-loop mode lets every mode contract at its
own rate in the comparison system (docs/theory.md section 5.10); each component
is >= eps |z|_1, so every component is positive definite.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from .mlp import MLP, Normalize


def _relu_abs(x: torch.Tensor) -> torch.Tensor:
    """|x| written as relu(x) + relu(-x) (abs_form "relu").  Same values; but
    auto_LiRPA 0.3 bounds a bare Abs whose interval crosses 0 from below by 0,
    while the two ReLUs get the adaptive slopes, |x| >= x or >= -x: exact on a box
    that crosses 0 only by rounding (a modal coordinate split at 0), which a bare
    Abs loses entirely.  "abs" (the default) keeps the exported graphs of earlier
    certificates and benchmarks unchanged."""
    return torch.relu(x) + torch.relu(-x)


class LyapunovNet(nn.Module):
    def __init__(self, x_star: Sequence[float], scale: Sequence[float], hidden: Sequence[int] = (16, 16),
                 features: int = 8, act: str = "tanh", eps: float = 0.05, quad_rank: int = 2,
                 quad: str = "abs", phi: str = "abs", components: int = 1, abs_form: str = "abs") -> None:
        super().__init__()
        if abs_form not in ("abs", "relu"):
            raise ValueError(f"abs_form must be 'abs' or 'relu', got {abs_form!r}")
        self.abs_form = abs_form
        n = len(x_star)
        m = int(components)
        if m < 1 or quad_rank % m or features % m:
            raise ValueError(f"components={components} must be >= 1 and divide quad_rank ({quad_rank}) "
                             f"and features ({features})")
        self.components = m
        # per-component widths as Python ints: slicing by p.shape[1] // m would export
        # shape arithmetic (Shape/Gather/Div) into the ONNX graph instead of constants
        self._gp, self._gr = int(features) // m, int(quad_rank) // m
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

    def _abs(self, x: torch.Tensor) -> torch.Tensor:
        return _relu_abs(x) if self.abs_form == "relu" else x.abs()

    def check_split(self) -> None:
        if self.quad != "abs" or self.R.weight.shape[0] != self.components:
            raise ValueError("split needs V_quad 'abs' and one R row per component")

    def split(self, x: torch.Tensor) -> tuple:
        """(r, rest) with V = rest + |r| componentwise: r = R z (N, m) and rest the
        phi and eps parts (N, m).  Only for quad "abs" with one R row per component.
        Lets a condition write -V as min(-rest - r, -rest + r): two outputs that are
        linear in r, which a linear relaxation bounds without the kink of |r|.
        Call :meth:`check_split` once first (kept out of forward so tracing for
        ONNX export sees no Python branch on shapes)."""
        z = self.norm(x)
        p = self.phi.body(z)
        p = p * p if self.phi_form == "square" else self._abs(p)
        e = self.eps * self._abs(z).sum(dim=1, keepdim=True)
        m, gp = self.components, self._gp
        rest = torch.cat([p[:, k * gp:(k + 1) * gp].sum(dim=1, keepdim=True) for k in range(m)], dim=1) + e
        return self.R(z), rest

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.norm(x)
        p = self.phi.body(z)
        if self.components == 1:
            # this operation order is the one earlier certificates were exported with
            v = (p * p if self.phi_form == "square" else self._abs(p)).sum(dim=1, keepdim=True)
            r = self.R(z)
            v = v + (r * r if self.quad == "square" else self._abs(r)).sum(dim=1, keepdim=True)
            return v + self.eps * self._abs(z).sum(dim=1, keepdim=True)
        p = p * p if self.phi_form == "square" else self._abs(p)
        r = self.R(z)
        r = r * r if self.quad == "square" else self._abs(r)
        e = self.eps * self._abs(z).sum(dim=1, keepdim=True)
        m, gp, gr = self.components, self._gp, self._gr
        cols = [p[:, k * gp:(k + 1) * gp].sum(dim=1, keepdim=True) + r[:, k * gr:(k + 1) * gr].sum(dim=1, keepdim=True)
                for k in range(m)]
        return torch.cat(cols, dim=1) + e
