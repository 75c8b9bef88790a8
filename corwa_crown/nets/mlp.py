"""Small MLPs built only from ops CROWN bounds well: Linear, ReLU, Tanh, and a
fixed input normalisation (x - centre) * inv_scale with constant buffers."""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
from torch import nn

_ACTS = {"tanh": nn.Tanh, "relu": nn.ReLU}


def _vec(v, n: int, default: float) -> torch.Tensor:
    if v is None:
        return torch.full((n,), float(default))
    t = torch.as_tensor(np.asarray(v, dtype=np.float64), dtype=torch.float32).reshape(-1)
    if t.numel() != n:
        raise ValueError(f"expected {n} values, got {t.numel()}")
    return t


def frozen(t: torch.Tensor) -> nn.Parameter:
    """A constant stored as a parameter with requires_grad=False.

    Why not a buffer: auto_LiRPA 0.3 treats buffers used in arithmetic as
    batch-shaped roots, so bounds crash for more than one box (and ``.to(dtype)``
    casts of constants mis-shape bounds); frozen parameters bound correctly.
    Optimisers skip them (their grad stays None)."""
    return nn.Parameter(torch.as_tensor(t, dtype=torch.float32).clone(), requires_grad=False)


class Normalize(nn.Module):
    """y = (x - centre) * inv_scale elementwise; centre, scale: (n,) constants,
    scale > 0 (see :func:`frozen` for why they are frozen parameters)."""

    def __init__(self, n: int, centre=None, scale=None) -> None:
        super().__init__()
        sc = _vec(scale, n, 1.0)
        if torch.any(sc <= 0):
            raise ValueError(f"scale must be > 0, got {sc.tolist()}")
        self.centre = frozen(_vec(centre, n, 0.0))
        self.inv_scale = frozen(1.0 / sc)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.centre) * self.inv_scale


class MLP(nn.Module):
    """x (N, in_dim) -> (N, out_dim): Linear/act layers, optional input normalisation.

    bias=False gives a map with MLP(0) = 0 exactly (tanh(0) = relu(0) = 0), used
    where positive definiteness must hold by construction.  last_scale multiplies
    the initial last-layer weights (0 makes the net start at exactly zero when
    bias-free, or at the constant last bias otherwise)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (16, 16), act: str = "tanh",
                 bias: bool = True, centre=None, scale=None, last_scale: float = 1.0) -> None:
        super().__init__()
        if act not in _ACTS:
            raise ValueError(f"act must be one of {sorted(_ACTS)}, got {act!r}")
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.norm = Normalize(in_dim, centre, scale)
        layers, d = [], in_dim
        for h in hidden:
            layers += [nn.Linear(d, int(h), bias=bias), _ACTS[act]()]
            d = int(h)
        last = nn.Linear(d, out_dim, bias=bias)
        with torch.no_grad():
            last.weight.mul_(float(last_scale))
            if bias:
                last.bias.zero_()
        layers.append(last)
        self.body = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(self.norm(x))
