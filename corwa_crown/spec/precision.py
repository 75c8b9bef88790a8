"""Does a query's margin survive float32 arithmetic?  A sampled check for exporters.

A condition whose outputs are positive by less than float32 rounding (a slack of
1e-8 on states of size 10) is decided by rounding when another tool evaluates or
bounds it in float32 (α-β-CROWN's default, onnxruntime on a float32 graph): such a
tool reports a false ``sat``.  :func:`float32_margin_check` evaluates the module in
float64 and in a float32 copy at the box centres, corners and uniform samples and
flags the query when, at some probe point where the property holds in float64,
the smallest output is not clearly larger than the float32 error seen there.

It is a sampled check (approximate, and says so): no flag does not prove the
margins are large everywhere, a flag names a point where they are not.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
import torch

EPS32 = float(np.finfo(np.float32).eps)


@dataclass
class Float32Check:
    """min_margin: smallest float64 output at the probe points where all outputs are
    >= 0; float32_error: largest |y32 - y64| over the probes; tight: some probe point's
    margin is within ``factor`` times its own float32 error; x_tight, tight_margin,
    tight_error: the tightest such point, its float64 margin and float32 error."""

    min_margin: Optional[float]
    float32_error: float
    tight: bool
    points: int
    x_tight: Optional[np.ndarray] = None
    tight_margin: Optional[float] = None
    tight_error: Optional[float] = None

    def message(self, name: str) -> str:
        return (f"{name}: margin below float32 resolution (sampled, {self.points} points: output "
                f"{self.tight_margin:.3g} in float64 where a float32 evaluation is off by "
                f"{self.tight_error:.3g}); verify it in float64 (corwa: --float64-search; "
                "α-β-CROWN: general.double_fp)")


def probe_points(boxes: Sequence[Tuple[np.ndarray, np.ndarray]], n_random: int = 256,
                 max_corners: int = 64, seed: int = 0) -> np.ndarray:
    """(K, n) float64 points: each box's centre, its corners (a seeded subset past
    ``max_corners``) and ``n_random`` uniform points spread over the boxes."""
    rng = np.random.default_rng(seed)
    pts = []
    per_box = max(1, n_random // max(1, len(boxes)))
    for lo, hi in boxes:
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        n = lo.shape[0]
        pts.append(0.5 * (lo + hi)[None, :])
        if 2 ** n <= max_corners:
            bits = (np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1
        else:
            bits = rng.integers(0, 2, size=(max_corners, n))
        pts.append(lo + bits * (hi - lo))
        pts.append(lo + rng.random((per_box, n)) * (hi - lo))
    return np.concatenate(pts)


def float32_margin_check(module: torch.nn.Module, boxes: Sequence[Tuple[np.ndarray, np.ndarray]],
                         factor: float = 4.0, n_random: int = 256, seed: int = 0) -> Float32Check:
    """Compare the module in float64 with a float32 copy on :func:`probe_points`.

    module: maps (N, n_in) -> (N, n_out); it is copied, never changed.
    """
    x = probe_points(boxes, n_random=n_random, seed=seed)
    m64 = copy.deepcopy(module).to(torch.float64).eval()
    m32 = copy.deepcopy(module).to(torch.float32).eval()
    with torch.no_grad():
        y64 = m64(torch.as_tensor(x, dtype=torch.float64)).numpy()
        y32 = m32(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    err = np.abs(y32 - y64).max(axis=1)                  # (K,)
    margin = y64.min(axis=1)                             # (K,) the property is min_j y_j >= 0
    holds = margin >= 0.0
    # a float32 result cannot resolve less than about one ulp of the output itself
    tol = factor * np.maximum(err, EPS32 * np.abs(y64).max(axis=1))
    tight = holds & (margin <= tol)
    k = int(np.argmin(np.where(tight, margin, np.inf))) if tight.any() else None
    return Float32Check(min_margin=float(margin[holds].min()) if holds.any() else None,
                        float32_error=float(err.max()), tight=bool(tight.any()), points=int(x.shape[0]),
                        x_tight=x[k].copy() if k is not None else None,
                        tight_margin=float(margin[k]) if k is not None else None,
                        tight_error=float(err[k]) if k is not None else None)
