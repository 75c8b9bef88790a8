"""Barrier network h(y) = prior(y) + net(y), y = (x_i, w_i) (N, d) -> (N, 1).

The prior is a fixed, CROWN-friendly module (buffers only) supplied by the
system (e.g. a distance-to-unsafe-set formula in a scenario plug-in); the MLP is trainable (last layer
starts small so h starts near the prior)."""
from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from .mlp import MLP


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
