"""Policies bounded to the control box U = [lo, hi] by construction.

raw(y) = prior(y) + net(y) with y = (x_i, w_i) (N, d); then
  bound="clamp": u = hi - relu((hi - lo) - relu(raw - lo))   (exact clip, relu only;
                 nested so that even interval bounds stay inside [lo, hi])
  bound="tanh":  u = mid + half * tanh((raw - mid) / half)
so u is in [lo, hi] for every input, however large.  The prior is a fixed module
(e.g. the platoon's linear follower law); the net's last layer starts at zero so
the policy starts as the clipped prior.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np
import torch
from torch import nn

from .mlp import MLP, frozen

from ..systems.base import Box


class BoundedPolicy(nn.Module):
    def __init__(self, in_dim: int, u_lo: Sequence[float], u_hi: Sequence[float],
                 prior: Optional[nn.Module] = None, hidden: Sequence[int] = (16, 16), act: str = "tanh",
                 bound: str = "clamp", centre=None, scale=None, net_scale: float = 0.0,
                 anchor=None) -> None:
        super().__init__()
        lo = torch.as_tensor(np.asarray(u_lo, dtype=np.float64), dtype=torch.float32).reshape(-1)
        hi = torch.as_tensor(np.asarray(u_hi, dtype=np.float64), dtype=torch.float32).reshape(-1)
        if lo.shape != hi.shape or torch.any(lo >= hi):
            raise ValueError(f"need u_lo < u_hi elementwise, got {lo.tolist()} and {hi.tolist()}")
        if bound not in ("clamp", "tanh"):
            raise ValueError(f"bound must be 'clamp' or 'tanh', got {bound!r}")
        self.in_dim, self.control_dim, self.bound = int(in_dim), int(lo.numel()), bound
        self.u_lo, self.u_hi = frozen(lo), frozen(hi)  # constants (see mlp.frozen)
        self.prior = prior
        self.net = MLP(in_dim, self.control_dim, hidden, act=act, bias=True, centre=centre, scale=scale,
                       last_scale=net_scale)
        # anchor y* (d,): the learned part is net(y) - net(y*), so pi(y*) = clip(prior(y*))
        # exactly, whatever the weights (e.g. zero acceleration at the platoon's
        # equilibrium, where a Lyapunov decrease with a small slack cannot absorb any drift).
        self.anchor = None if anchor is None else frozen(
            torch.as_tensor(np.asarray(anchor, dtype=np.float64), dtype=torch.float32).reshape(1, -1))

    def raw(self, y: torch.Tensor) -> torch.Tensor:
        r = self.net(y)
        if self.anchor is not None:
            r = r - self.net(self.anchor)
        return r + self.prior(y) if self.prior is not None else r

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        r = self.raw(y)
        lo, hi = self.u_lo, self.u_hi  # no .to(): casts of constants break auto_LiRPA 0.3
        if self.bound == "clamp":
            return hi - torch.relu((hi - lo) - torch.relu(r - lo))
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        return mid + half * torch.tanh((r - mid) * (1.0 / half))


def imitate(policy: nn.Module, target: Callable[[torch.Tensor], torch.Tensor],
            sampler: Callable[[int], torch.Tensor], steps: int = 500, batch: int = 256,
            lr: float = 1e-2, seed: int = 0) -> float:
    """Fit ``policy`` to ``target`` (both (N, d) -> (N, m)) by MSE on inputs from
    ``sampler(batch)``; Adam, ``steps`` steps.  Returns the final MSE on a fresh batch.

    This is the "imitation-trained nominal policy"; the certified CEGIS training
    lives in corwa_crown.train."""
    torch.manual_seed(seed)
    opt = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    for _ in range(int(steps)):
        y = sampler(batch)
        with torch.no_grad():
            t = target(y)
        loss = torch.mean((policy(y) - t) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        y = sampler(4 * batch)
        return float(torch.mean((policy(y) - target(y)) ** 2))


def fit_nominal_policy(system, i: int, hidden: Sequence[int] = (32, 32), act: str = "tanh",
                       bound: str = "clamp", steps: int = 600, batch: int = 256, lr: float = 1e-2,
                       seed: int = 0) -> tuple:
    """A small neural policy for agent i imitating ``system.nominal_local(i, .)``
    on its local box (operating box x observation box), with no prior.

    Returns (policy, mse) with the final MSE on fresh samples.  This is the
    "imitation-trained nominal policy" the paper's fine-tuning starts from."""
    box = Box.product([system.operating_box(i), system.observation_box(i)])
    ub = system.control_box(i)
    pol = BoundedPolicy(box.dim, ub.lo, ub.hi, prior=None, hidden=hidden, act=act, bound=bound,
                        centre=box.centre, scale=np.maximum(0.5 * box.width, 1e-6), net_scale=1.0)
    g = torch.Generator().manual_seed(seed)
    mse = imitate(pol, lambda y: system.nominal_local(i, y), lambda n: box.sample(n, g), steps=steps,
                  batch=batch, lr=lr, seed=seed)
    return pol, mse
