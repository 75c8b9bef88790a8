"""The frontier of open boxes of an input-split search.

Each entry is a box that has already been bounded: its corners, its share of the
case volume, and whatever the search keeps from its bound (row lower bounds, CROWN
slopes), all as tensors with a leading box dimension.

Breadth-first while it is small (shallow counterexample boxes are reached early and
batches stay full), depth-first once it exceeds ``max_boxes`` so that memory stays
bounded: popping the newest boxes finishes subtrees before the frontier grows further.
"""
from __future__ import annotations

from typing import Dict, Optional

import torch


class Frontier:
    """Open boxes as named tensors with a common leading dimension K."""

    def __init__(self, max_boxes: int = 200_000):
        self.data: Dict[str, torch.Tensor] = {}
        self.max_boxes = int(max_boxes)
        self.depth_first = False

    def __len__(self) -> int:
        return next(iter(self.data.values())).shape[0] if self.data else 0

    def push(self, **items: Optional[torch.Tensor]) -> None:
        items = {k: v for k, v in items.items() if v is not None}
        if not items or next(iter(items.values())).shape[0] == 0:
            return
        if not self.data:
            self.data = dict(items)
        else:
            if set(items) != set(self.data):
                raise ValueError(f"frontier fields {sorted(self.data)} != pushed {sorted(items)}")
            self.data = {k: torch.cat([self.data[k], items[k]]) for k in self.data}
        if len(self) > self.max_boxes:
            self.depth_first = True

    def pop(self, k: int) -> Dict[str, torch.Tensor]:
        n = len(self)
        k = min(k, n)
        sl, rest = (slice(n - k, None), slice(0, n - k)) if self.depth_first else (slice(0, k), slice(k, None))
        out = {name: t[sl] for name, t in self.data.items()}
        self.data = {name: t[rest] for name, t in self.data.items()}
        if len(self) == 0:
            self.data = {}
        return out

    def open_volume(self) -> float:
        return float(self.data["vol"].sum()) if self.data else 0.0


def split_boxes(lo: torch.Tensor, hi: torch.Tensor, dim: torch.Tensor):
    """Bisect each box (N, n) along dim (N,) -> (lo, hi) of the 2N children
    (all left children first, then all right children)."""
    N = lo.shape[0]
    idx = torch.arange(N, device=lo.device)
    mid = 0.5 * (lo[idx, dim] + hi[idx, dim])
    lo_right, hi_left = lo.clone(), hi.clone()
    hi_left[idx, dim] = mid
    lo_right[idx, dim] = mid
    return torch.cat([lo, lo_right]), torch.cat([hi_left, hi])
