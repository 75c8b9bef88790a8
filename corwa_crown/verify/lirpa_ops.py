"""Plain-torch pieces used with the auto_LiRPA adapter (this module never imports auto_LiRPA).

* relu_clamp / relu_min / relu_max: clamp, elementwise min and max written with ReLU.  auto_LiRPA
  0.3 cannot bound torch.clamp / torch.minimum / torch.maximum (ONNX Clip/Min/Max), but
  bounds ReLU networks well, and these identities are exact (up to float rounding):
      clamp(x, a, b) = a + relu(x - a) - relu(x - b)        (a <= b)
      min(x, y)      = y - relu(y - x)
      max(x, y)      = y + relu(x - y)
* softplus_relaxation: the linear relaxation used for Softplus (patch L).
"""
from __future__ import annotations

import math
from typing import Tuple, Union

import torch

Number = Union[float, int, torch.Tensor]


def relu_clamp(x: torch.Tensor, a: Number, b: Number) -> torch.Tensor:
    """clamp(x, a, b) written with relu; a <= b required (any shapes that broadcast)."""
    if not isinstance(a, torch.Tensor) and not isinstance(b, torch.Tensor) and a > b:
        raise ValueError(f"relu_clamp: lower limit {a} > upper limit {b}")
    return a + torch.relu(x - a) - torch.relu(x - b)


def relu_min(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Elementwise min(x, y) = y - relu(y - x)."""
    return y - torch.relu(y - x)


def relu_max(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Elementwise max(x, y) = y + relu(x - y)."""
    return y + torch.relu(x - y)


def softplus_relaxation(l: torch.Tensor, u: torch.Tensor
                        ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Linear bounds of softplus(y) = log(1 + e^y) for y in [l, u] (elementwise, l <= u).

    softplus is convex: the tangent at the midpoint m lies below it, and the chord through
    (l, sp(l)) and (u, sp(u)) lies above it.  On very narrow intervals the chord slope
    (sp(u) - sp(l)) / (u - l) suffers cancellation, so there the upper line is the tangent at m
    lifted by the largest possible gap: sp'' <= 1/4 gives sp(y) - tangent_m(y) <= (u-l)^2 / 32;
    we lift by (u-l)^2 / 8 plus a few ulps of sp(u).

    Returns (k_low, b_low, k_up, b_up), same shape as l, with
    k_low*y + b_low <= softplus(y) <= k_up*y + b_up on [l, u].
    """
    sp = torch.nn.functional.softplus
    m = (l + u) / 2
    k_low = torch.sigmoid(m)
    b_low = sp(m) - k_low * m
    w = u - l
    eps = torch.finfo(l.dtype).eps
    wide = w > math.sqrt(eps) * (1 + l.abs() + u.abs())
    w_safe = torch.where(wide, w, torch.ones_like(w))
    k_chord = (sp(u) - sp(l)) / w_safe
    b_chord = sp(l) - k_chord * l
    b_narrow = b_low + w * w / 8 + 8 * eps * (1 + sp(u).abs() + (k_low * m).abs())
    return k_low, b_low, torch.where(wide, k_chord, k_low), torch.where(wide, b_chord, b_narrow)


def quotient_interval(xl: torch.Tensor, xu: torch.Tensor, yl: torch.Tensor, yu: torch.Tensor
                      ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Interval of x / y for x in [xl, xu], y in [yl, yu] with y not containing 0.

    For fixed y, x/y is monotone in x, and for fixed x it is monotone in y on each side of 0,
    so the extremes sit at the four corners.  Raises ValueError if some [yl, yu] contains 0.
    """
    ok = (yl > 0) | (yu < 0)
    if not bool(torch.all(ok)):
        bad_l = torch.as_tensor(yl).expand_as(ok)[~ok]
        bad_u = torch.as_tensor(yu).expand_as(ok)[~ok]
        raise ValueError(
            f"division: {int((~ok).sum())} denominator interval(s) contain 0, e.g. "
            f"[{float(bad_l[0]):.4g}, {float(bad_u[0]):.4g}]; no finite bound exists")
    q = (xl / yl, xl / yu, xu / yl, xu / yu)
    lo = torch.min(torch.min(q[0], q[1]), torch.min(q[2], q[3]))
    hi = torch.max(torch.max(q[0], q[1]), torch.max(q[2], q[3]))
    return lo, hi
