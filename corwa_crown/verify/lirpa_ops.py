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
from typing import Optional, Tuple, Union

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


Relax1 = Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
Relax2 = Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def clip_relaxation(l: torch.Tensor, u: torch.Tensor, a: Optional[float], b: Optional[float]
                    ) -> Relax1:
    """Linear bounds of clip(y, a, b) for y in [l, u] (elementwise); a or b may be None.

    clip is a + relu(y - a) - relu(y - b): convex left of b, concave right of a.  Cases:
    constant (u <= a or l >= b), identity (a <= l, u <= b), relu-like kink at a (chord above,
    y=a or y=x below, whichever is tighter), kink at b (mirror image), both kinks (lines
    through (a, a) and (u, b) below, through (l, a) and (b, b) above).
    Returns (k_low, b_low, k_up, b_up): k_low*y + b_low <= clip(y) <= k_up*y + b_up.
    """
    if a is not None and b is not None and a > b:
        raise ValueError(f"clip_relaxation: lower limit {a} > upper limit {b}")
    # A missing limit is moved outside [l, u], so its kink never matters.
    A = (l - 1) if a is None else torch.full_like(l, float(a))
    B = (u + 1) if b is None else torch.full_like(u, float(b))
    one, zero = torch.ones_like(l), torch.zeros_like(l)
    const_a, const_b = u <= A, l >= B
    lo_in, hi_in = l >= A, u <= B
    left = ~lo_in & hi_in & ~const_a            # l < a < u <= b : convex kink
    right = lo_in & ~hi_in & ~const_b           # a <= l < b < u : concave kink
    both = ~lo_in & ~hi_in                      # l < a, u > b
    span = torch.where(u > l, u - l, one)
    # defaults: identity
    kl, bl, ku, bu = one.clone(), zero.clone(), one.clone(), zero.clone()
    # left kink
    k_chord = (u - A) / span
    k_sel = (u - A >= A - l).to(l.dtype)
    kl, bl = torch.where(left, k_sel, kl), torch.where(left, A - k_sel * A, bl)
    ku, bu = torch.where(left, k_chord, ku), torch.where(left, A - k_chord * l, bu)
    # right kink
    k_chord = (B - l) / span
    k_sel = (B - l >= u - B).to(l.dtype)
    kl, bl = torch.where(right, k_chord, kl), torch.where(right, l - k_chord * l, bl)
    ku, bu = torch.where(right, k_sel, ku), torch.where(right, B - k_sel * B, bu)
    # both kinks
    k_lo = (B - A) / torch.where(u > A, u - A, one)
    k_up = (B - A) / torch.where(B > l, B - l, one)
    kl, bl = torch.where(both, k_lo, kl), torch.where(both, A - k_lo * A, bl)
    ku, bu = torch.where(both, k_up, ku), torch.where(both, B - k_up * B, bu)
    # constants last (they take precedence)
    for mask, c in ((const_a, A), (const_b, B)):
        kl, bl = torch.where(mask, zero, kl), torch.where(mask, c, bl)
        ku, bu = torch.where(mask, zero, ku), torch.where(mask, c, bu)
    return kl, bl, ku, bu


def max_relaxation(xl: torch.Tensor, xu: torch.Tensor, yl: torch.Tensor, yu: torch.Tensor
                   ) -> Relax2:
    """Linear bounds of max(x, y) over the box [xl, xu] x [yl, yu] (elementwise, same shapes).

    max(x, y) = y + relu(x - y), with d = x - y in [xl - yu, xu - yl]: the relu chord gives
    the upper plane, y (or x, whichever is tighter) the lower one.
    Returns (lx, ly, lb, ux, uy, ub) with lx*x + ly*y + lb <= max(x, y) <= ux*x + uy*y + ub.
    """
    dl, du = xl - yu, xu - yl
    one, zero = torch.ones_like(dl), torch.zeros_like(dl)
    x_wins, y_wins = dl >= 0, du <= 0
    unstable = ~x_wins & ~y_wins
    s = torch.where(unstable, du / torch.where(unstable, du - dl, one), torch.where(x_wins, one, zero))
    alpha = torch.where(unstable, (du >= -dl).to(dl.dtype), s)
    ub = torch.where(unstable, -s * dl, zero)
    return alpha, 1 - alpha, zero, s, 1 - s, ub


def min_relaxation(xl: torch.Tensor, xu: torch.Tensor, yl: torch.Tensor, yu: torch.Tensor
                   ) -> Relax2:
    """Linear bounds of min(x, y) = -max(-x, -y); same return convention as max_relaxation."""
    lx, ly, lb, ux, uy, ub = max_relaxation(-xu, -xl, -yu, -yl)
    # lower(min) = -upper(max(-x,-y)) = ux x + uy y - ub ; upper(min) = lx x + ly y - lb
    return ux, uy, -ub, lx, ly, -lb
