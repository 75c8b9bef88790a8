"""Barrier network h(y) = prior(y) + net(y), y = (x_i, w_i) (N, d) -> (N, 1).

The prior is a fixed, CROWN-friendly module (buffers only) supplied by the
system, e.g. the platoon's headway prior; the MLP is trainable (last layer
starts small so h starts near the prior)."""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from .mlp import MLP


class HeadwayPrior(nn.Module):
    """Platoon prior on y = (s, v, v_pred): (s - s_min - margin - tau relu(v - v_pred)) / unit.

    Negative on s <= s_min (for margin >= 0), positive with slack when the gap is
    large and the follower is not closing in.  unit rescales metres to O(1)."""

    def __init__(self, s_min: float, tau: float = 1.0, margin: float = 0.5, unit: float = 10.0) -> None:
        super().__init__()
        if tau < 0 or unit <= 0:
            raise ValueError(f"need tau >= 0 and unit > 0, got tau={tau}, unit={unit}")
        self.s_min, self.tau, self.margin, self.unit = float(s_min), float(tau), float(margin), float(unit)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        s, v, vp = y[:, 0:1], y[:, 1:2], y[:, 2:3]
        closing = torch.relu(v - vp)
        return (s - (self.s_min + self.margin) - self.tau * closing) * (1.0 / self.unit)


class BarrierNet(nn.Module):
    def __init__(self, in_dim: int, prior: Optional[nn.Module] = None, hidden: Sequence[int] = (16, 16),
                 act: str = "tanh", centre=None, scale=None, net_scale: float = 0.1) -> None:
        super().__init__()
        self.in_dim = int(in_dim)
        self.prior = prior
        self.net = MLP(in_dim, 1, hidden, act=act, bias=True, centre=centre, scale=scale, last_scale=net_scale)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        h = self.net(y)
        return h + self.prior(y) if self.prior is not None else h
