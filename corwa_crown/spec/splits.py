"""Difficulty control for benchmark instances: split a query box into smaller boxes.

A condition's input box can be split into

* a grid (:func:`grid_split`): ``counts[d]`` equal parts along dimension d, giving
  prod(counts) sub-boxes that tile the box (shared faces only).  Smaller boxes give
  tighter bounds, so a condition that is hard on the whole box is easier on each
  piece; a condition that fails somewhere gives some ``sat`` and some ``unsat`` pieces.
* a box minus a small central hole (:func:`hole_split`): 2n boxes covering
  ``box \\ int(hole)``, as the Lyapunov-stable-control benchmarks state a decrease
  condition away from the equilibrium (where it cannot hold with a strict margin).

Boxes are ``(lo, hi)`` pairs of float64 arrays of shape (n,).
"""
from __future__ import annotations

import itertools
from typing import List, Sequence, Tuple

import numpy as np

BoxPair = Tuple[np.ndarray, np.ndarray]


def _pair(lo, hi) -> BoxPair:
    lo = np.asarray(lo, dtype=np.float64).reshape(-1)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1)
    if lo.shape != hi.shape:
        raise ValueError(f"box bounds have shapes {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("box bounds must be finite")
    if np.any(lo > hi):
        d = int(np.where(lo > hi)[0][0])
        raise ValueError(f"box has lo > hi in dimension {d}: {lo[d]} > {hi[d]}")
    return lo, hi


def grid_split(lo, hi, counts: Sequence[int]) -> List[BoxPair]:
    """Tile [lo, hi] (n,) by a grid with counts[d] >= 1 parts along dimension d.

    Returns prod(counts) boxes in row-major (last dimension fastest) order.  Cut
    points are lo + k (hi - lo) / counts computed once per dimension, so
    neighbouring boxes share their face exactly (no gaps from rounding) and the
    outer faces are the original lo / hi bit for bit."""
    lo, hi = _pair(lo, hi)
    counts = [int(c) for c in counts]
    if len(counts) != lo.size or any(c < 1 for c in counts):
        raise ValueError(f"need {lo.size} counts >= 1, got {counts}")
    cuts = []
    for d, c in enumerate(counts):
        pts = lo[d] + (hi[d] - lo[d]) * np.arange(c + 1, dtype=np.float64) / c
        pts[0], pts[-1] = lo[d], hi[d]
        cuts.append(pts)
    out: List[BoxPair] = []
    for idx in itertools.product(*[range(c) for c in counts]):
        blo = np.array([cuts[d][k] for d, k in enumerate(idx)])
        bhi = np.array([cuts[d][k + 1] for d, k in enumerate(idx)])
        out.append((blo, bhi))
    return out


def widest_dims_counts(lo, hi, k: int, n_dims: int = 2, scale=None) -> List[int]:
    """Counts for :func:`grid_split`: k parts along the ``n_dims`` dimensions with
    the largest width / scale (ties: lowest index first), 1 elsewhere.

    scale (n,) > 0 makes widths comparable across units (default: 1)."""
    lo, hi = _pair(lo, hi)
    if int(k) < 1:
        raise ValueError(f"split count must be >= 1, got {k}")
    w = hi - lo
    if scale is not None:
        s = np.asarray(scale, dtype=np.float64).reshape(-1)
        if s.shape != w.shape or np.any(s <= 0):
            raise ValueError("scale must be positive, one entry per dimension")
        w = w / s
    # stable order: descending width, then ascending index (deterministic)
    order = sorted(range(w.size), key=lambda d: (-w[d], d))
    chosen = [d for d in order[:max(0, int(n_dims))] if w[d] > 0]
    return [int(k) if d in chosen else 1 for d in range(w.size)]


def hole_split(lo, hi, hole_lo, hole_hi) -> List[BoxPair]:
    """2n boxes (fewer where the hole touches the box face) whose union is
    [lo, hi] minus the open hole (hole_lo, hole_hi); the hole must lie inside.

    Box 2d / 2d+1 take dimension d below / above the hole, dimensions < d inside
    the hole's range and dimensions > d the full range: the pieces overlap only on
    faces.  Degenerate pieces (zero width in dimension d) are dropped."""
    lo, hi = _pair(lo, hi)
    clo, chi = _pair(hole_lo, hole_hi)
    if clo.shape != lo.shape:
        raise ValueError(f"hole has {clo.size} dimensions, box {lo.size}")
    if np.any(clo < lo) or np.any(chi > hi):
        raise ValueError("the hole must lie inside the box")
    out: List[BoxPair] = []
    for d in range(lo.size):
        below_lo, below_hi = lo.copy(), hi.copy()
        below_lo[:d], below_hi[:d] = clo[:d], chi[:d]
        above_lo, above_hi = below_lo.copy(), below_hi.copy()
        below_hi[d] = clo[d]
        above_lo[d] = chi[d]
        for blo, bhi in ((below_lo, below_hi), (above_lo, above_hi)):
            if bhi[d] > blo[d]:
                out.append((blo, bhi))
    return out


def centred_hole(lo, hi, centre, fraction: float) -> BoxPair:
    """The box centre +- fraction * (hi - lo) / 2, clipped to [lo, hi]."""
    lo, hi = _pair(lo, hi)
    c = np.asarray(centre, dtype=np.float64).reshape(-1)
    if not 0.0 < float(fraction) < 1.0:
        raise ValueError(f"hole fraction must be in (0, 1), got {fraction}")
    r = 0.5 * float(fraction) * (hi - lo)
    return np.clip(c - r, lo, hi), np.clip(c + r, lo, hi)
