"""Quadratic lower bounds for networks whose last part is affine in products of two tensors.

Lyapunov and barrier conditions often end in squares: (1 - kappa) |N(s)|^2 - |N(s')|^2,
a difference of two nearly equal sums of squares.  CROWN relaxes each square on its own
with an error of order (width of its input)^2, and the decrease it must resolve is much
smaller, so it needs tiny boxes.  Here the output is written as

    out(x) = sum_p W_p . (a_p(x) * b_p(x)) + sum_z V_z . z(x) + c0

(the *head*: affine in the elementwise products a_p * b_p and in the linear leaves z),
and every leaf tensor gets CROWN's two linear planes over the box, lower(x) <= leaf(x) <=
upper(x).  With the midline m(x) = (lower + upper) / 2 (affine) and the half gap
delta(x) = (upper - lower) / 2 <= dbar on the box,

    a b = m_a m_b + m_a e_b + e_a m_b + e_a e_b,  |e_a| <= dbar_a, |e_b| <= dbar_b,

so g a b >= g m_a m_b - |g| (|m_a|max dbar_b + |m_b|max dbar_a + dbar_a dbar_b) (for a
square with g > 0 the last term drops: e^2 >= 0).  A square whose factor keeps one sign
on the box needs no error term: 0 <= l(x) <= a <= u(x) gives l(x)^2 <= a^2 <= u(x)^2.
So each row of C out is bounded below by a quadratic Q(x) = x^T H x + q^T x + k.  The cancellation between the two sums of
squares now happens inside H, exactly, instead of in two separate relaxations.

min over the box of Q: each negative eigen-direction v of H (eigenvalue lam < 0) is
replaced by its chord over the box, lam (v.x)^2 >= lam ((p_lo + p_hi) v.x - p_lo p_hi) for
v.x in [p_lo, p_hi]; what is left, Q+, is convex, and for any point x^ of the box

    Q+(x) = Q+(x^) + grad Q+(x^).(x - x^) + (x - x^)^T H+ (x - x^)
          >= Q+(x^) + min_box grad Q+(x^).(x - x^),

which is sound whatever x^ is; x^ is found by projected gradient steps, and where H is
positive semidefinite and x^ is the box minimiser the bound is exact.  Everything is
evaluated in float64, like the search's other certifying bounds (no directed rounding),
and lowered by ``_ROUND`` x the magnitude of the terms summed.  Finding the head in a
graph is quad_graph.find_head.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch

_ROUND = 1e-10     # relative allowance for the float64 evaluation (see module doc)
_EIG = 1e-12       # relative allowance on lambda_min from eigvalsh (error about n eps |H|)
_STEPS = 100       # projected gradient steps for x^


@dataclass(frozen=True)
class HeadTerm:
    """One block of the head's variables: ``size`` entries starting at ``offset``.
    kind "product": elementwise a * b of leaves ``a``, ``b`` (indices into the head's
    leaves; a == b for a square); kind "linear": leaf ``a`` itself (b is -1)."""

    kind: str
    a: int
    b: int
    offset: int
    size: int


@dataclass
class QuadHead:
    """out = W^T v + c0 (exactly, for the float64 model), v the terms' values flattened.

    leaves: names of the tensors whose CROWN planes are needed, with their flat sizes;
    W: (K, n_out) float64, K = sum of the terms' sizes; c0: (n_out,) float64."""

    leaves: List[str]
    leaf_sizes: List[int]
    terms: List[HeadTerm]
    W: torch.Tensor
    c0: torch.Tensor

    def describe(self) -> str:
        n_prod = sum(t.kind == "product" for t in self.terms)
        n_sq = sum(t.kind == "product" and t.a == t.b for t in self.terms)
        return (f"{n_prod} product term(s) ({n_sq} square(s)), "
                f"{len(self.terms) - n_prod} linear leaf term(s), leaves {self.leaves}")


@dataclass
class QuadBound:
    """Sound lower bounds (N, m) of C out over N boxes, and the point x^ (N, m, n) whose
    tangent plane certified each (for diagnostics: a box minimiser where Q is convex)."""

    lower: torch.Tensor
    x: torch.Tensor


def _box_max_abs(M: torch.Tensor, mu: torch.Tensor, c: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """max over the box |M x + mu| for M (N, k, n), mu (N, k), centre c, radius r (N, n)."""
    return (torch.einsum("nki,ni->nk", M, c) + mu).abs() + torch.einsum("nki,ni->nk", M.abs(), r)


def quad_lower(head: QuadHead, planes: Sequence[Tuple[torch.Tensor, ...]], lo: torch.Tensor,
               hi: torch.Tensor, C: torch.Tensor) -> QuadBound:
    """Sound lower bounds of C out(x) over the boxes [lo, hi] (N, n).

    planes[i] = (lA (N, k_i, n), lb (N, k_i), uA, ub): leaf i's CROWN planes over each box,
    lA x + lb <= leaf_i(x) <= uA x + ub.  C: (m, n_out) or (N, m, n_out).  Computed in float64.
    """
    f64 = torch.float64
    lo, hi = lo.to(f64), hi.to(f64)
    N, n = lo.shape
    C = C.to(f64)
    if C.dim() == 2:
        C = C.unsqueeze(0).expand(N, *C.shape)
    m = C.shape[1]
    c, r = (lo + hi) / 2, (hi - lo) / 2
    mids = []
    for lA, lb, uA, ub in planes:
        lA, lb, uA, ub = lA.to(f64), lb.to(f64), uA.to(f64), ub.to(f64)
        M, mu = (lA + uA) / 2, (lb + ub) / 2
        dA, db = (uA - lA) / 2, (ub - lb) / 2
        # the planes are ordered (lower <= upper) at every point of the box, so the half
        # gap's maximum over the box is >= 0; clamp only the rounding
        dbar = (torch.einsum("nki,ni->nk", dA, c) + db
                + torch.einsum("nki,ni->nk", dA.abs(), r)).clamp_min(0.0)
        mids.append((M, mu, dbar, _box_max_abs(M, mu, c, r), (lA, lb, uA, ub)))
    G = torch.einsum("nmo,ko->nmk", C, head.W.to(f64))          # (N, m, K)
    H = lo.new_zeros((N, m, n, n))
    q = lo.new_zeros((N, m, n))
    k0 = torch.einsum("nmo,o->nm", C, head.c0.to(f64))
    mag = k0.abs()
    for t in head.terms:
        g = G[:, :, t.offset:t.offset + t.size]                      # (N, m, size)
        if t.kind == "linear":
            lA, lb, uA, ub = mids[t.a][4]
            gp, gn = g.clamp_min(0.0), g.clamp_max(0.0)
            q += torch.einsum("nme,nei->nmi", gp, lA) + torch.einsum("nme,nei->nmi", gn, uA)
            k0 += torch.einsum("nme,ne->nm", gp, lb) + torch.einsum("nme,ne->nm", gn, ub)
            zmax = torch.maximum(_box_max_abs(lA, lb, c, r), _box_max_abs(uA, ub, c, r))
            mag += torch.einsum("nme,ne->nm", g.abs(), zmax)
            continue
        Ma, mua, da, Aa, _ = mids[t.a]
        Mb, mub, db, Ab, _ = mids[t.b]
        mag += torch.einsum("nme,ne->nm", g.abs(), (Aa + da) * (Ab + db))
        if t.a == t.b:
            # A square whose factor keeps one sign on the box, 0 <= l(x) <= a <= u(x) (or
            # the mirror image), is bounded by a plane squared with no error term:
            # a^2 >= l(x)^2 (for g > 0) and a^2 <= u(x)^2 (for g < 0).  Elsewhere
            # g a^2 >= g (m^2 - 2 |m|max dbar), and for g < 0 the upper side adds dbar^2.
            lA, lb, uA, ub = mids[t.a][4]
            l_min = torch.einsum("nki,ni->nk", lA, c) + lb - torch.einsum("nki,ni->nk", lA.abs(), r)
            u_max = torch.einsum("nki,ni->nk", uA, c) + ub + torch.einsum("nki,ni->nk", uA.abs(), r)
            pos, negv = l_min >= 0, u_max <= 0                        # (N, k)
            gpos = (g > 0)                                            # (N, m, k)
            # the plane to square where the sign is fixed: the one nearer 0 for g > 0 (a lower
            # bound of a^2), the farther one for g < 0
            use_l = (pos.unsqueeze(1) & gpos) | (negv.unsqueeze(1) & ~gpos)
            fixed = (pos | negv).unsqueeze(1).expand_as(g)
            PA = torch.where(use_l.unsqueeze(-1), lA.unsqueeze(1), uA.unsqueeze(1))  # (N, m, k, n)
            Pb = torch.where(use_l, lb.unsqueeze(1), ub.unsqueeze(1))                # (N, m, k)
            gf = torch.where(fixed, g, torch.zeros_like(g))
            gm = g - gf
            H += torch.einsum("nme,nmei,nmej->nmij", gf, PA, PA)
            q += 2.0 * torch.einsum("nme,nmei,nme->nmi", gf, PA, Pb)
            k0 += torch.einsum("nme,nme->nm", gf, Pb * Pb)
            H += torch.einsum("nme,nei,nej->nmij", gm, Ma, Ma)
            q += 2.0 * torch.einsum("nme,nei,ne->nmi", gm, Ma, mua)
            k0 += torch.einsum("nme,ne->nm", gm, mua * mua)
            k0 -= (torch.einsum("nme,ne->nm", gm.clamp_min(0.0), 2 * Aa * da)
                   + torch.einsum("nme,ne->nm", (-gm).clamp_min(0.0), 2 * Aa * da + da * da))
            continue
        H += torch.einsum("nme,nei,nej->nmij", g, Ma, Mb)
        q += torch.einsum("nme,nei,ne->nmi", g, Ma, mub) + torch.einsum("nme,nej,ne->nmj", g, Mb, mua)
        k0 += torch.einsum("nme,ne,ne->nm", g, mua, mub)
        k0 -= torch.einsum("nme,ne->nm", g.abs(), Aa * db + Ab * da + da * db)
    H = (H + H.transpose(2, 3)) / 2
    hnorm = torch.linalg.matrix_norm(H)                               # Frobenius, (N, m)
    # H = V diag(lam) V^T.  Each negative eigen-direction p = v.x (p in [p_lo, p_hi] on the
    # box) is bounded by its chord, lam p^2 >= lam ((p_lo + p_hi) p - p_lo p_hi), which is
    # linear; what is left, H+ = V diag(max(lam, 0)) V^T, is convex.
    lam, V = torch.linalg.eigh(H)                                     # (N, m, n), (N, m, n, n)
    neg = lam.clamp_max(0.0)
    pc = torch.einsum("nmij,ni->nmj", V, c)
    pr = torch.einsum("nmij,ni->nmj", V.abs(), r)
    plo, phi = pc - pr, pc + pr
    q = q + torch.einsum("nmij,nmj->nmi", V, neg * (plo + phi))
    k0 = k0 - (neg * plo * phi).sum(-1)
    Hp = torch.einsum("nmij,nmj,nmkj->nmik", V, lam.clamp_min(0.0), V)
    lo_, hi_ = lo.unsqueeze(1), hi.unsqueeze(1)
    x = c.unsqueeze(1).expand(N, m, n).clone()
    step = 1.0 / (2.0 * lam[..., -1].clamp_min(0.0) + 1e-300).unsqueeze(-1)
    for _ in range(_STEPS):
        grad = 2.0 * torch.einsum("nmij,nmj->nmi", Hp, x) + q
        x = torch.minimum(torch.maximum(x - step * grad, lo_), hi_)
    grad = 2.0 * torch.einsum("nmij,nmj->nmi", Hp, x) + q
    Qx = torch.einsum("nmi,nmij,nmj->nm", x, Hp, x) + torch.einsum("nmi,nmi->nm", q, x) + k0
    corner = torch.where(grad > 0, lo_, hi_)
    lin = torch.einsum("nmi,nmi->nm", grad, corner - x)
    far = torch.maximum(x - lo_, hi_ - x).pow(2).sum(-1)
    # H+ is positive semidefinite up to the eigendecomposition's rounding (about n eps |H|)
    lmin = -_EIG * hnorm
    xmax = torch.maximum(lo.abs(), hi.abs()).unsqueeze(1)            # (N, 1, n)
    scale = (mag + Qx.abs() + (neg.abs() * plo.abs() * phi.abs()).sum(-1)
             + hnorm * xmax.pow(2).sum(-1)
             + torch.einsum("nmi,nmi->nm", (grad.abs() + q.abs()), xmax))
    lower = Qx + lin + lmin * far - _ROUND * scale
    bad = ~torch.isfinite(lower)
    if bool(bad.any()):
        lower = torch.where(bad, torch.full_like(lower, -float("inf")), lower)
    return QuadBound(lower=lower, x=x)
