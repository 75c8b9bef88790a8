"""The frontier of open boxes of an input-split search.

Breadth-first while it is small (so shallow counterexample boxes are reached
early and batches stay full), depth-first once it exceeds ``max_boxes`` so that
memory stays bounded: popping the newest boxes finishes subtrees before the
frontier can grow further.
"""
from __future__ import annotations

from typing import Tuple

import torch


class Frontier:
    """Open boxes lo, hi: (K, n) tensors, plus a float64 volume fraction per box (K,)."""

    def __init__(self, n: int, dtype: torch.dtype, device="cpu", max_boxes: int = 200_000):
        self.lo = torch.empty((0, n), dtype=dtype, device=device)
        self.hi = torch.empty((0, n), dtype=dtype, device=device)
        self.vol = torch.empty((0,), dtype=torch.float64, device=device)
        self.max_boxes = int(max_boxes)
        self.depth_first = False

    def __len__(self) -> int:
        return self.lo.shape[0]

    def push(self, lo: torch.Tensor, hi: torch.Tensor, vol: torch.Tensor) -> None:
        if lo.shape[0] == 0:
            return
        self.lo = torch.cat([self.lo, lo])
        self.hi = torch.cat([self.hi, hi])
        self.vol = torch.cat([self.vol, vol])
        if len(self) > self.max_boxes:
            self.depth_first = True

    def pop(self, k: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        k = min(k, len(self))
        if self.depth_first:
            sl, rest = slice(len(self) - k, None), slice(0, len(self) - k)
        else:
            sl, rest = slice(0, k), slice(k, None)
        out = (self.lo[sl], self.hi[sl], self.vol[sl])
        self.lo, self.hi, self.vol = self.lo[rest], self.hi[rest], self.vol[rest]
        return out

    def open_volume(self) -> float:
        return float(self.vol.sum()) if len(self) else 0.0


def split_boxes(lo: torch.Tensor, hi: torch.Tensor, vol: torch.Tensor, dim: torch.Tensor):
    """Bisect each box (N, n) along dim (N,) -> the 2N children and their volumes."""
    N = lo.shape[0]
    idx = torch.arange(N, device=lo.device)
    mid = 0.5 * (lo[idx, dim] + hi[idx, dim])
    lo_right, hi_left = lo.clone(), hi.clone()
    hi_left[idx, dim] = mid
    lo_right[idx, dim] = mid
    return (torch.cat([lo, lo_right]), torch.cat([hi_left, hi]), torch.cat([0.5 * vol, 0.5 * vol]))
