"""Training data of the CEGIS loop: uniform samples of every condition's input
boxes (train / validation split) and a counterexample buffer.

Shapes: a condition with n_in inputs has train (N_train, n_in), val (N_val, n_in)
and buffer (M, n_in) float32 tensors.  Boxes are the condition's (lo, hi) pairs
(an input disjunction); every stored point lies inside one of them.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..certificate.conditions import Condition


def _boxes_tensor(boxes: Sequence[tuple]) -> Tuple[torch.Tensor, torch.Tensor]:
    lo = torch.as_tensor(np.stack([np.asarray(b[0], dtype=np.float64) for b in boxes]))
    hi = torch.as_tensor(np.stack([np.asarray(b[1], dtype=np.float64) for b in boxes]))
    return lo, hi


def home_box(x: torch.Tensor, boxes: Sequence[tuple]) -> torch.Tensor:
    """(N,) index of the box each point x (N, n) belongs to: the first box that
    contains it, else the box nearest to it (L-inf distance after clipping)."""
    lo, hi = _boxes_tensor(boxes)
    xd = x.detach().double().unsqueeze(1)                      # (N, 1, n)
    dist = (torch.clamp(lo.unsqueeze(0) - xd, min=0) + torch.clamp(xd - hi.unsqueeze(0), min=0)).amax(dim=2)
    inside = dist <= 0
    first_inside = torch.where(inside.any(dim=1), inside.float().argmax(dim=1), dist.argmin(dim=1))
    return first_inside


def gaussian_variants(x: torch.Tensor, boxes: Sequence[tuple], n_variants: int, sigma: float,
                      generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """x (N, n) plus ``n_variants`` Gaussian perturbations of each point, std
    sigma * (width of the point's box) per dimension, clipped to that box.
    Returns ((1 + n_variants) N, n) in x's dtype, originals first (also clipped)."""
    if x.numel() == 0:
        return x.reshape(0, x.shape[-1])
    lo, hi = _boxes_tensor(boxes)
    k = home_box(x, boxes)
    blo, bhi = lo[k], hi[k]                                    # (N, n) float64
    xd = torch.max(torch.min(x.detach().double(), bhi), blo)
    parts = [xd]
    if n_variants > 0:
        width = (bhi - blo).unsqueeze(1)                       # (N, 1, n)
        noise = torch.randn((xd.shape[0], n_variants, xd.shape[1]), generator=generator, dtype=torch.float64)
        v = xd.unsqueeze(1) + noise * width * float(sigma)
        v = torch.max(torch.min(v, bhi.unsqueeze(1)), blo.unsqueeze(1))
        parts.append(v.reshape(-1, xd.shape[1]))
    return torch.cat(parts).to(x.dtype if x.is_floating_point() else torch.float32)


class CounterexampleBuffer:
    """Per-condition store of counterexamples and their Gaussian variants.

    add() keeps at most ``cap`` points per condition (oldest dropped first)."""

    def __init__(self, n_variants: int = 20, sigma: float = 0.02, cap: int = 20000, seed: int = 0) -> None:
        self.n_variants, self.sigma, self.cap = int(n_variants), float(sigma), int(cap)
        self.points: Dict[str, torch.Tensor] = {}
        self.generator = torch.Generator().manual_seed(int(seed))
        self.added: Dict[str, int] = {}   # counterexamples (not variants) ever added, per condition

    def add(self, cond: Condition, x: torch.Tensor) -> int:
        """Add counterexamples x (N, n_in) of ``cond`` with their variants; returns
        the number of points added ((1 + n_variants) N before the cap)."""
        x = torch.as_tensor(x, dtype=torch.float32).reshape(-1, cond.n_in)
        if x.shape[0] == 0:
            return 0
        new = gaussian_variants(x, cond.boxes, self.n_variants, self.sigma, self.generator).float()
        old = self.points.get(cond.name)
        allp = new if old is None else torch.cat([old, new])
        self.points[cond.name] = allp[-self.cap:]
        self.added[cond.name] = self.added.get(cond.name, 0) + int(x.shape[0])
        return int(new.shape[0])

    def get(self, name: str) -> Optional[torch.Tensor]:
        return self.points.get(name)

    def __len__(self) -> int:
        return int(sum(p.shape[0] for p in self.points.values()))

    def state_dict(self) -> dict:
        return {"points": {k: v.clone() for k, v in self.points.items()}, "added": dict(self.added),
                "n_variants": self.n_variants, "sigma": self.sigma, "cap": self.cap,
                "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.points = {k: v.clone() for k, v in state["points"].items()}
        self.added = dict(state.get("added", {}))
        self.n_variants, self.sigma, self.cap = int(state["n_variants"]), float(state["sigma"]), int(state["cap"])
        if "generator" in state:
            self.generator.set_state(state["generator"])


class ConditionData:
    """Uniform samples of each condition's boxes, split train / validation.

    The paper samples 30,000 initial states (80 / 20 split); here every
    condition gets its own ``n_samples`` inputs because the conditions live on
    different boxes.  Deterministic in ``seed`` (so a resumed run rebuilds the
    same data instead of storing it)."""

    def __init__(self, conditions: List[Condition], n_samples: int, val_fraction: float = 0.2,
                 seed: int = 0) -> None:
        g = torch.Generator().manual_seed(int(seed))
        n_val = int(round(n_samples * val_fraction))
        self.train: Dict[str, torch.Tensor] = {}
        self.val: Dict[str, torch.Tensor] = {}
        for c in conditions:
            z = c.sample(int(n_samples), g)
            self.train[c.name] = z[n_val:]
            self.val[c.name] = z[:n_val]

    def n_train(self) -> int:
        return min(int(t.shape[0]) for t in self.train.values())
