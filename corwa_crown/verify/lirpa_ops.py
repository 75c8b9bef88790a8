"""Plain-torch pieces used with the auto_LiRPA adapter (this module never imports auto_LiRPA).

* relu_clamp / relu_min / relu_max: clamp, elementwise min and max written with ReLU.  auto_LiRPA
  0.3 cannot bound torch.clamp / torch.minimum / torch.maximum (ONNX Clip/Min/Max), but
  bounds ReLU networks well, and these identities are exact (up to float rounding):
      clamp(x, a, b) = a + relu(x - a) - relu(x - b)        (a <= b)
      min(x, y)      = y - relu(y - x)
      max(x, y)      = y + relu(x - y)
* softplus_relaxation, sqrt_relaxation, clip_relaxation, max_relaxation, min_relaxation,
  quotient_interval: the relaxation maths used by the adapter's patches and custom operators.
* div_interval, reciprocal_*, softplus_bound_relax, sqrt_*, gather_*: replacement methods
  for auto_LiRPA classes, installed by lirpa_adapter's patches.
* ClipBoundMixin, MaxBoundMixin, MinBoundMixin: bound rules for ONNX Clip / Max / Min.  They
  are mixins so that this module needs no auto_LiRPA import: lirpa_adapter combines each with
  the auto_LiRPA base class (BoundActivation / Bound), which supplies add_linear_relaxation,
  get_bias and broadcast_backward, and sets ``is_const`` (is a node a non-perturbed constant).
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch

Number = Union[float, int, torch.Tensor]


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype):
    """auto_LiRPA creates tensors with the default dtype (e.g. the Tanh/Sigmoid tangent tables
    and relaxation buffers).  For float64 bounding these must be float64 too, both to avoid
    dtype clashes and so that the tangent tables are checked in float64 arithmetic."""
    old = torch.get_default_dtype()
    if dtype == old or not dtype.is_floating_point:
        yield
        return
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def no_nan(lb: torch.Tensor) -> torch.Tensor:
    """A NaN lower bound compares False with everything, so `lb < 0` would read as proven.
    Replace it by -inf (no information)."""
    return torch.where(torch.isnan(lb), torch.full_like(lb, -float("inf")), lb)


@dataclass
class BoundResult:
    """Bounds for N boxes and m specification rows.

    lower: (N, m) sound lower bound of (C @ f(x)) over each box.
    A:     (N, m, n_in) CROWN linear coefficients wrt the model input (need_A, CROWN-type
           methods), so that C f(x) >= A x + bias for every x in the box.
    bias:  (N, m), see A.
    For "crown", lower == min over the box of A x + bias (up to rounding).  For "crown+ibp",
    lower may be higher (IBP won).  For "alpha-crown", A/bias come from the last optimisation
    step while lower is the best step (auto_LiRPA keeps no A of the best), so again
    lower >= min(A x + bias); A x + bias is a valid lower plane in every case.
    """
    lower: torch.Tensor
    A: Optional[torch.Tensor] = None
    bias: Optional[torch.Tensor] = None


class LirpaUnsupported(NotImplementedError):
    """An operator/configuration for which we refuse to give a bound (rather than a wrong one)."""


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


def sqrt_relaxation(l: torch.Tensor, u: torch.Tensor
                    ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Linear bounds of sqrt(y) for y in [l, u], 0 <= l <= u (elementwise).

    sqrt is concave: the chord is below it, with slope (sqrt(u) - sqrt(l)) / (u - l)
    = 1 / (sqrt(l) + sqrt(u)) (no cancellation on narrow intervals); the tangent at the
    midpoint m is above it on the whole half-line (m >= tiny keeps the slope finite; a
    tangent anywhere on a concave function is a valid upper line).
    Returns (k_low, b_low, k_up, b_up).
    """
    tiny = torch.finfo(l.dtype).tiny ** 0.5
    m = ((l + u) / 2).clamp(min=tiny)
    sm = torch.sqrt(m)
    k_up = 0.5 / sm
    b_up = sm - k_up * m
    sl, su = torch.sqrt(l), torch.sqrt(u)
    s = sl + su
    pos = s > 0
    k_low = torch.where(pos, 1.0 / torch.where(pos, s, torch.ones_like(s)), torch.zeros_like(s))
    b_low = sl - k_low * l
    return k_low, b_low, k_up, b_up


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


# ---------------------------------------------- replacement methods installed by the patches
# Plain functions with the signatures of auto_LiRPA 0.3's Bound methods (self = the node);
# lirpa_adapter assigns them to the auto_LiRPA classes.  They only use torch and the node's
# own attributes (add_linear_relaxation, get_bias, axis, indices, ...).

def sin_line_shift(w: torch.Tensor, b: torch.Tensor, l: torch.Tensor, u: torch.Tensor,
                   lower: bool) -> Tuple[torch.Tensor, torch.Tensor]:
    """Make the line w t + b a true lower (``lower``) or upper bound of sin on [l, u].

    The gap phi(t) = +-(sin t - w t - b) is smallest at l, u or a critical point
    cos t = w, t = +-acos(w) + 2 k pi (none when |w| > 1); all of them in [l, u] are
    evaluated (at most 3 per sign for u - l <= 4 pi) and the bias moves by the most negative
    gap, lowered by a rounding allowance of 8 eps (2 + |w| max|t| + |b|).  Intervals wider
    than 4 pi get the constant lines -1 / +1.  Returns (w, b); both (N,) like l, u."""
    sgn = 1.0 if lower else -1.0
    eps = torch.finfo(l.dtype).eps
    two_pi = 2 * math.pi
    cand = [l, u]
    wc = w.clamp(-1.0, 1.0)
    has = w.abs() <= 1.0
    a = torch.acos(wc)
    for base in (a, -a):
        k0 = torch.ceil((l - base) / two_pi)
        for j in range(3):
            t = base + (k0 + j) * two_pi
            ok = has & (t >= l) & (t <= u)
            cand.append(torch.where(ok, t, l))   # l stands in where there is no point
    t = torch.stack(cand)
    gap = sgn * (torch.sin(t) - w * t - b)
    shift = gap.min(dim=0).values.clamp_max(0.0)
    tmax = torch.maximum(l.abs(), u.abs())
    allow = 8 * eps * (2.0 + w.abs() * tmax + b.abs())
    b = b + sgn * (shift - allow)
    wide = (u - l) > 2 * two_pi
    if bool(wide.any()):
        w = torch.where(wide, torch.zeros_like(w), w)
        b = torch.where(wide, torch.full_like(b, -sgn), b)
    return w, b


def div_interval(self, *v):
    """BoundDiv IBP (patch I): corner quotients, sound for any sign of x."""
    (xl, xu), (yl, yu) = v[0], v[1]
    try:
        return quotient_interval(xl, xu, yl, yu)
    except ValueError as e:
        raise LirpaUnsupported(str(e)) from None


def _require(ok: torch.Tensor, what: str) -> None:
    if not bool(torch.all(ok)):
        raise LirpaUnsupported(what)


def reciprocal_bound_relax(self, x):
    """BoundReciprocal CROWN (patch J): 1/y convex on y > 0: tangent at the midpoint below,
    chord above.  Refuses intervals not strictly positive."""
    _require(x.lower > 0, f"CROWN: reciprocal/division needs a denominator with lower bound "
                          f"> 0; got min lower bound {float(x.lower.min()):.3g}")
    l, u = x.lower, x.upper
    m = (l + u) / 2
    self.add_linear_relaxation(mask=None, type="lower", k=-1 / (m * m), x0=m, y0=1.0 / m)
    self.add_linear_relaxation(mask=None, type="upper", k=-1.0 / (l * u), x0=l, y0=1.0 / l)


def reciprocal_interval(self, *v):
    """BoundReciprocal IBP (patch J), kept in the input dtype (0.3 cast to float32)."""
    lo, hi = v[0][0], v[0][1]
    _require(lo > 0, f"IBP: reciprocal/division needs a denominator with lower bound > 0; "
                     f"got min lower bound {float(lo.min()):.3g}")
    return torch.reciprocal(hi), torch.reciprocal(lo)


def softplus_bound_relax(self, x):
    """BoundSoftplus CROWN (patch L), see softplus_relaxation."""
    k_l, b_l, k_u, b_u = softplus_relaxation(x.lower, x.upper)
    # x0 = 0, y0 = b: add_linear_relaxation stores the offset y0 - k * x0
    self.add_linear_relaxation(mask=None, type="lower", k=k_l, x0=torch.zeros_like(b_l), y0=b_l)
    self.add_linear_relaxation(mask=None, type="upper", k=k_u, x0=torch.zeros_like(b_u), y0=b_u)


def sqrt_interval(self, *v):
    """BoundSqrt IBP (patch P): refuses inputs that may be negative (NaN in the model)."""
    _require(v[0][0] >= 0, f"IBP: sqrt of a value whose lower bound is "
                           f"{float(v[0][0].min()):.3g} < 0 (NaN in the model)")
    return torch.sqrt(v[0][0]), torch.sqrt(v[0][1])


def sqrt_bound_backward(self, last_lA, last_uA, x):
    """BoundSqrt CROWN (patch P): chord below, tangent above (0.3 had a wrong slope)."""
    _require(x.lower >= 0, f"CROWN: sqrt of a value whose lower bound is "
                           f"{float(x.lower.min()):.3g} < 0 (NaN in the model)")
    k_l, b_l, k_u, b_u = sqrt_relaxation(x.lower, torch.max(x.upper, x.lower))

    def one(last_A, w_pos, b_pos, w_neg, b_neg):
        if last_A is None:
            return None, 0
        pos, neg = last_A.clamp(min=0), last_A.clamp(max=0)
        return pos * w_pos + neg * w_neg, self.get_bias(pos, b_pos) + self.get_bias(neg, b_neg)

    lA, lb = one(last_lA, k_l, b_l, k_u, b_u)
    uA, ub = one(last_uA, k_u, b_u, k_l, b_l)
    return [(lA, uA)], lb, ub


def gather_backward_dense(self, last_lA, last_uA):
    """BoundGather CROWN for a 1-D index list on dense A (patch N): index_add_ sums the
    coefficients of repeated indices, where 0.3's scatter_ kept only one of them."""
    def one(A):
        if A is None:
            return None
        ax = self.axis + 1  # A is (spec, batch, ...): the data axis shifts by one
        shape = list(A.shape)
        shape[ax] = self.input_shape[self.axis]
        idx = self.indices.reshape(-1).to(A.device)
        return torch.zeros(shape, device=A.device, dtype=A.dtype).index_add_(ax, idx, A)

    return [(one(last_lA), one(last_uA)), (None, None)], 0, 0


def gather_elements_backward(self, last_lA, last_uA, x, index):
    """BoundGatherElements CROWN (patch N): scatter_add_ instead of scatter_."""
    dim = self._get_dim()

    def one(last_A):
        if last_A is None:
            return None
        A = torch.zeros(last_A.shape[0], last_A.shape[1], *x.output_shape[1:],
                        device=last_A.device, dtype=last_A.dtype)
        idx = self.index.unsqueeze(0).repeat(A.shape[0], *([1] * (A.ndim - 1)))
        return A.scatter_add_(dim + 1, idx, last_A)

    return [(one(last_lA), one(last_uA)), (None, None)], 0, 0


def const_row_backward(A: torch.Tensor, S) -> Optional[torch.Tensor]:
    """Patch R: A (spec, N, *out[1:]) for a non-batch constant of shape S = (1, ...) whose
    leading 1 lines up with (broadcasts over) the batch; returns A shaped (spec, N, *S), or
    None if that is not the situation (0.3's broadcast_backward then applies)."""
    if S is None or len(S) < 1 or len(S) != A.ndim - 1 or S[0] != 1:
        return None
    dims = [i + 1 for i in range(1, len(S)) if S[i] == 1 and A.shape[i + 1] != 1]
    if dims:
        A = A.sum(dim=dims, keepdim=True)
    return A.unsqueeze(2)


def constant_root_terms(lirpa, input_name: str, N: int, m: int,
                        side: str = "lA") -> Union[torch.Tensor, float]:
    """Part of the CROWN bias that auto_LiRPA adds only at concretisation: the terms of the
    non-perturbed roots (e.g. a Linear bias feeding a product), which the 'lbias' recorded
    with return_A leaves out.  Mirrors 0.3's backward_bound.concretize.  lirpa: the
    BoundedModule right after compute_bounds.  side: "lA" (lower plane) or "uA" (upper).
    Returns (N, m), or 0.0 if there are none."""
    total = None
    for name in lirpa.root_name:
        r = lirpa[name]
        if name == input_name or getattr(r, side, None) is None:
            continue
        if getattr(r, "perturbation", None) is not None:
            raise LirpaUnsupported(f"need_A: perturbed parameter root {name} is not supported")
        rA = getattr(r, side)
        if not isinstance(rA, torch.Tensor):
            raise LirpaUnsupported(f"need_A: root {name} has a non-dense A ({type(rA).__name__})")
        lA = rA.reshape(m, N, -1).transpose(0, 1)
        term = lA.matmul(r.forward_value.reshape(-1, 1).to(lA.dtype)).squeeze(-1)
        total = term if total is None else total + term
    return 0.0 if total is None else total.detach()


def node_intervals(lirpa) -> dict:
    """{node name: (lower, upper)} of the perturbed non-root nodes of a BoundedModule, right
    after an IBP compute_bounds (used as CROWN reference bounds)."""
    roots = set(lirpa.root_name)
    refs = {}
    for name, node in lirpa._modules.items():
        if name in roots or not getattr(node, "perturbed", False):
            continue
        lo, hi = getattr(node, "lower", None), getattr(node, "upper", None)
        if isinstance(lo, torch.Tensor) and isinstance(hi, torch.Tensor):
            refs[name] = (lo.detach(), hi.detach())
    return refs


# ------------------------------------------------------------------ custom operator bound rules
class ClipBoundMixin:
    """onnx::Clip (torch.clamp) with constant limits; combine with BoundActivation."""

    def __init__(self, attr, inputs, output_index, options):
        super().__init__(attr, inputs, output_index, options)
        self.clip_min = attr.get("min")
        self.clip_max = attr.get("max")
        for inp in inputs[1:]:  # opset >= 11 form: limits as inputs, which must be constants
            if not self.is_const(inp):
                raise LirpaUnsupported("clamp with a perturbed (non-constant) limit; write it "
                                       "with relu_min / relu_max from lirpa_ops")
        self.requires_input_bounds = [0]

    def _limits(self) -> Tuple[Optional[float], Optional[float]]:
        lo, hi = self.clip_min, self.clip_max
        seen = getattr(self, "_seen_limits", None)
        if seen is not None:
            return seen
        if len(self.inputs) > 1 and getattr(self.inputs[1], "value", None) is not None:
            lo = float(self.inputs[1].value)
        if len(self.inputs) > 2 and getattr(self.inputs[2], "value", None) is not None:
            hi = float(self.inputs[2].value)
        return lo, hi

    def forward(self, x, *limits):
        # Limits that reach us as inputs (e.g. through a Cast of a constant) have no
        # ``value`` attribute; the values passed here are the ones the graph computes,
        # and every compute_bounds runs forward first, so the relaxation uses them.
        if limits:
            lo = limits[0] if len(limits) > 0 else None
            hi = limits[1] if len(limits) > 1 else None
            self._seen_limits = (None if lo is None or (isinstance(lo, torch.Tensor) and lo.numel() == 0)
                                 else float(lo),
                                 None if hi is None or (isinstance(hi, torch.Tensor) and hi.numel() == 0)
                                 else float(hi))
        lo, hi = self._limits()
        return torch.clamp(x, min=lo, max=hi)

    def interval_propagate(self, *v):
        lo, hi = self._limits()  # clamp is monotone: clamp both ends
        return torch.clamp(v[0][0], min=lo, max=hi), torch.clamp(v[0][1], min=lo, max=hi)

    def bound_relax(self, x):
        lo, hi = self._limits()
        k_l, b_l, k_u, b_u = clip_relaxation(x.lower, x.upper, lo, hi)
        # x0 = 0, y0 = b: add_linear_relaxation stores the offset y0 - k * x0
        self.add_linear_relaxation(mask=None, type="lower", k=k_l, x0=torch.zeros_like(b_l), y0=b_l)
        self.add_linear_relaxation(mask=None, type="upper", k=k_u, x0=torch.zeros_like(b_u), y0=b_u)

    def bound_backward(self, last_lA, last_uA, x, *limits):
        As, lbias, ubias = super().bound_backward(last_lA, last_uA, x)
        return As + [(None, None)] * len(limits), lbias, ubias

    def bound_forward(self, dim_in, x, *limits):
        return super().bound_forward(dim_in, x)


class _PairwiseBoundMixin:
    """Elementwise max/min of two inputs (onnx::Max / onnx::Min with two inputs)."""

    relaxation = staticmethod(max_relaxation)
    fn = staticmethod(torch.maximum)

    def __init__(self, attr, inputs, output_index, options):
        super().__init__(attr, inputs, output_index, options)
        if len(inputs) != 2:
            raise LirpaUnsupported(f"{type(self).__name__}: only 2 inputs are supported, got "
                                   f"{len(inputs)}; nest the calls")
        self.requires_input_bounds = [0, 1]

    def forward(self, x, y):
        return self.fn(x, y)

    def interval_propagate(self, *v):
        (xl, xu), (yl, yu) = v[0], v[1]
        return self.fn(xl, yl), self.fn(xu, yu)  # max and min are monotone in both arguments

    def bound_backward(self, last_lA, last_uA, x, y):
        shape = torch.broadcast_shapes(x.lower.shape, y.lower.shape)
        xl, xu = x.lower.expand(shape), x.upper.expand(shape)
        yl, yu = y.lower.expand(shape), y.upper.expand(shape)
        lx, ly, lb, ux, uy, ub = self.relaxation(xl, xu, yl, yu)
        x_const, y_const = self.is_const(x), self.is_const(y)

        def one_side(last_A, sign):
            if last_A is None:
                return None, None, 0
            pos, neg = last_A.clamp(min=0), last_A.clamp(max=0)
            # lower bound: positive weights take the lower plane, negative ones the upper
            if sign < 0:
                ax, ay = pos * lx + neg * ux, pos * ly + neg * uy
                bias = self.get_bias(pos, lb) + self.get_bias(neg, ub)
            else:
                ax, ay = pos * ux + neg * lx, pos * uy + neg * ly
                bias = self.get_bias(pos, ub) + self.get_bias(neg, lb)
            # A constant input (buffer, literal) is not propagated further: its term goes
            # into the bias, as auto_LiRPA's BoundMul does for constants.
            if x_const:
                bias = bias + self.get_bias(ax, xl)
            if y_const:
                bias = bias + self.get_bias(ay, yl)
            return (None if x_const else self.broadcast_backward(ax, x),
                    None if y_const else self.broadcast_backward(ay, y), bias)

        lAx, lAy, lbias = one_side(last_lA, -1)
        uAx, uAy, ubias = one_side(last_uA, +1)
        return [(lAx, uAx), (lAy, uAy)], lbias, ubias

    def bound_forward(self, dim_in, x, y):
        raise LirpaUnsupported("forward-mode bounds through Min/Max are not implemented")


class MaxBoundMixin(_PairwiseBoundMixin):
    relaxation = staticmethod(max_relaxation)
    fn = staticmethod(torch.maximum)


class MinBoundMixin(_PairwiseBoundMixin):
    relaxation = staticmethod(min_relaxation)
    fn = staticmethod(torch.minimum)
