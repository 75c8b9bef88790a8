"""A linear-programming bound for boxes of a ReLU chain, with a safe (dual) certificate.

Where CROWN leaves a small box open because the case objective is a *max* over rows
(every row's own lower bound is negative, yet at each point some row is positive), the
LP below bounds ``min_x max_rows`` jointly: one epigraph variable t >= every row, one
triangle relaxation per unstable ReLU, with the pre-activation bounds of a float64
CROWN back-substitution.  Stable neurons are affine in the input and the unstable
neurons' outputs, so the LP has one variable per input, per unstable ReLU and t (tens,
not hundreds).  Measured on the open boxes of ACAS Xu 3_3 prop_2 after 400,000 CROWN
boxes: the LP certified 181 of 200 (exact MILP minima there are 0.001-0.03), at about
1.7 ms a box (quiet).

Soundness does not rest on the LP solver.  HiGHS (``highspy``) works in floating point with
tolerances, so its optimum is only used for its dual values: for any multipliers
lambda >= 0 of the inequalities A v <= b, weak duality gives

    min_x max_rows >= -lambda.b + sum_i min(r_i lb_i, r_i ub_i),   r = c + A^T lambda,

over the variable bounds [lb, ub] (all finite here), whatever lambda is.  That sum is
evaluated in float64 and lowered by a bound on its rounding error (``_ROUND`` x the sum
of absolute terms; 1e-12 covers n eps for n < 9,000 terms).

The stored constraints must hold at the true network, rounding included.  The layer maps
folded onto the LP's variables (``P_k = W_k P_{k-1}``) are computed in float64, so every
right-hand side is loosened by ``_ALLOW`` (1e-11) x the magnitude of its computation
(|W_k| |P_{k-1}| ... folded the same way, times the variables' bounds): the accumulated
relative error of six 50-wide products is below 1e-13.  The relaxation is
``a >= 0, a >= z`` and the chord ``a <= s (z - l')`` over pre-activation bounds [l', u']
widened by ``_WIDEN`` (relative) beyond CROWN's, with the chord's slope rounded up.  The
CROWN pass is in float64 without directed rounding, as the search's other float64 bounds
are; the widening (1e-9) is about 10^4 x its rounding error.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import highspy
import numpy as np

_WIDEN = 1e-9      # relative widening of the pre-activation bounds (see module doc)
_ROUND = 1e-12     # relative rounding allowance of the dual bound's evaluation
_ALLOW = 1e-11     # relative allowance for the rounding of the folded layer maps (see _term_bound)


@dataclass
class LPBound:
    """Safe lower bounds of one box's case objective, per term (n_terms,), and the
    minimum over terms; ``-inf`` where the LP failed (unbounded, infeasible, numerical)."""

    per_term: np.ndarray
    value: float
    unstable: int                 # ReLUs the relaxation had to relax


class ReluChainLP:
    """LP bounds of ``min_terms max_rows (C y(x) - d)`` over boxes for
    y = W_L relu(... relu(W_1 x + b_1) ...) + b_L.

    layers: [(W_k (n_k, n_{k-1}), b_k (n_k,)), ...] in float64, the last one affine
    (no ReLU after it).  C (M, n_out), d (M,), term_of_row (M,) ints in [0, n_terms).
    """

    def __init__(self, layers: Sequence[Tuple[np.ndarray, np.ndarray]], C: np.ndarray,
                 d: np.ndarray, term_of_row: np.ndarray, n_terms: int):
        if len(layers) < 1:
            raise ValueError("ReluChainLP: no layers")
        self.W = [np.asarray(W, np.float64) for W, _ in layers]
        self.b = [np.asarray(b, np.float64).reshape(-1) for _, b in layers]
        for k, (W, b) in enumerate(zip(self.W, self.b)):
            if W.ndim != 2 or b.shape[0] != W.shape[0]:
                raise ValueError(f"ReluChainLP: layer {k} has W {W.shape} and b {b.shape}")
            if k and W.shape[1] != self.W[k - 1].shape[0]:
                raise ValueError(f"ReluChainLP: layer {k} takes {W.shape[1]} inputs, "
                                 f"layer {k - 1} gives {self.W[k - 1].shape[0]}")
        self.n_in = self.W[0].shape[1]
        C = np.asarray(C, np.float64)
        # rows on the output: C y - d = (C W_L) a_{L-1} + (C b_L - d)
        self.rowW = C @ self.W[-1]
        self.rowb = C @ self.b[-1] - np.asarray(d, np.float64)
        self.rowW_abs = np.abs(C) @ np.abs(self.W[-1])
        self.term_of_row = np.asarray(term_of_row, np.int64)
        self.n_terms = int(n_terms)
        self.hidden = [W.shape[0] for W in self.W[:-1]]

    # -- pre-activation bounds ------------------------------------------------------
    def preactivation_bounds(self, lo: np.ndarray, hi: np.ndarray) -> List[Tuple[np.ndarray, np.ndarray]]:
        """CROWN back-substitution in float64 (adaptive lower slopes), widened by _WIDEN.
        lo, hi: (n_in,).  Returns [(l_k, u_k)] for the hidden layers."""
        c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
        out, relax = [], []
        for k in range(len(self.W) - 1):
            Al, Au = self.W[k].copy(), self.W[k].copy()
            cl, cu = self.b[k].copy(), self.b[k].copy()
            for j in range(k - 1, -1, -1):
                sl, su, iu = relax[j]
                pos, neg = np.maximum(Al, 0.0), np.minimum(Al, 0.0)
                cl = cl + neg @ iu
                Al = pos * sl + neg * su
                pos, neg = np.maximum(Au, 0.0), np.minimum(Au, 0.0)
                cu = cu + pos @ iu
                Au = pos * su + neg * sl
                cl, cu = cl + Al @ self.b[j], cu + Au @ self.b[j]
                Al, Au = Al @ self.W[j], Au @ self.W[j]
            l = cl + Al @ c - np.abs(Al) @ r
            u = cu + Au @ c + np.abs(Au) @ r
            l = l - _WIDEN * (1.0 + np.abs(l))
            u = u + _WIDEN * (1.0 + np.abs(u))
            out.append((l, u))
            unst = (l < 0) & (u > 0)
            su = np.where(u <= 0, 0.0, np.where(l >= 0, 1.0, u / np.where(unst, u - l, 1.0)))
            iu = np.where(unst, -l * su, 0.0)
            sl = np.where(u <= 0, 0.0, np.where(l >= 0, 1.0, (u > -l).astype(np.float64)))
            relax.append((sl, su, iu))
        return out

    # -- the LP -----------------------------------------------------------------------
    def bound(self, lo: np.ndarray, hi: np.ndarray) -> LPBound:
        """Safe lower bound of the case objective over the box [lo, hi] ((n_in,) each)."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        pre = self.preactivation_bounds(lo, hi)
        per = np.full(self.n_terms, -np.inf)
        unstable = int(sum(int(((l < 0) & (u > 0)).sum()) for l, u in pre))
        for t in range(self.n_terms):
            rows = np.nonzero(self.term_of_row == t)[0]
            per[t] = self._term_bound(lo, hi, pre, rows)
        return LPBound(per_term=per, value=float(per.min()), unstable=unstable)

    def _term_bound(self, lo, hi, pre, rows) -> float:
        # Variables: x (n0), one per unstable ReLU output, t.  Stable neurons are affine in
        # those, so every layer is written as h_k = P_k v + q_k and only unstable neurons
        # get constraints: a small dense LP (tens of variables, not hundreds).
        n0 = self.n_in
        unst = [np.nonzero((l < 0) & (u > 0))[0] for l, u in pre]
        n_u = [len(i) for i in unst]
        nv = n0 + sum(n_u) + 1
        tcol = nv - 1
        lb, ub = np.zeros(nv), np.zeros(nv)
        lb[:n0], ub[:n0] = lo, hi
        col = n0
        ucols = []
        for (l, u), i in zip(pre, unst):
            ucols.append(col + np.arange(len(i)))
            lb[col:col + len(i)], ub[col:col + len(i)] = 0.0, u[i]
            col += len(i)
        # |v| bound for the rounding allowance (t's bound is set below; it has coefficient
        # exactly +-1 where it appears)
        P = np.zeros((n0, nv)); P[:, :n0] = np.eye(n0)
        q = np.zeros(n0)
        Q = np.abs(P)            # |W| |P| folded: magnitude of each coefficient's computation
        qa = np.zeros(n0)
        rows_A, rows_b = [], []
        vmag = np.maximum(np.abs(lb), np.abs(ub))
        for k, ((l, u), i) in enumerate(zip(pre, unst)):
            W, b = self.W[k], self.b[k]
            Z, zc = W @ P, W @ q + b
            Qz, qz = np.abs(W) @ Q, np.abs(W) @ qa + np.abs(b)
            err = _ALLOW * (Qz @ vmag + qz)
            if len(i):
                E = np.zeros((len(i), nv)); E[np.arange(len(i)), ucols[k]] = 1.0
                # a >= z
                rows_A.append(Z[i] - E)
                rows_b.append(-zc[i] + err[i])
                # a <= s (z - l): the chord through (l, 0) and (u, u), slope rounded up
                s_ = np.nextafter(u[i] / (u[i] - l[i]), np.inf)
                rows_A.append(E - s_[:, None] * Z[i])
                rows_b.append(s_ * (zc[i] - l[i]) + s_ * err[i]
                              + _ALLOW * s_ * (np.abs(Z[i]) @ vmag + np.abs(zc[i]) + np.abs(l[i])))
            act = l >= 0
            P = np.where(act[:, None], Z, 0.0)
            q = np.where(act, zc, 0.0)
            Q = np.where(act[:, None], Qz, 0.0)
            qa = np.where(act, qz, 0.0)
            if len(i):
                P[i] = 0.0; q[i] = 0.0; Q[i] = 0.0; qa[i] = 0.0
                P[i, ucols[k]] = 1.0; Q[i, ucols[k]] = 1.0
        # rows: rowW h + rowb <= t
        R, rc = self.rowW[rows] @ P, self.rowW[rows] @ q + self.rowb[rows]
        Ra = self.rowW_abs[rows]
        errR = _ALLOW * ((Ra @ Q) @ vmag + Ra @ qa + np.abs(self.rowb[rows]))
        Rt = R.copy(); Rt[:, tcol] = -1.0
        rows_A.append(Rt)
        rows_b.append(-rc + errR)
        # t in [-B, B]: any finite B is sound for the question "is the minimum > 0" (a
        # point's t can always be max(rows, -B); a minimum above B > 0 is above 0 too)
        B = 2.0 * (1.0 + np.abs(R).sum(axis=1).max() * vmag[:tcol].max() + np.abs(rc).max())
        lb[tcol], ub[tcol] = -B, B
        A_ub, b_ub = np.concatenate(rows_A), np.concatenate(rows_b)
        c = np.zeros(nv)
        c[tcol] = 1.0
        lam = self._solve_duals(c, A_ub, b_ub, lb, ub)
        if lam is None:
            return -np.inf
        return safe_dual_bound(c, A_ub, b_ub, np.zeros((0, nv)), np.zeros(0), lb, ub, lam,
                               np.zeros(0))

    def _solve_duals(self, c, A, b, lb, ub) -> Optional[np.ndarray]:
        """Multipliers (>= 0) of the rows A v <= b from HiGHS's dual simplex, or None when it
        does not reach an optimum.  One Highs object per LP bounder, reused: through scipy's
        linprog the same LP took 2.7 ms against 1.7 ms here, most of it option checking."""
        h = getattr(self, "_highs", None)
        if h is None:
            h = self._highs = highspy.Highs()
            h.setOptionValue("output_flag", False)
            h.setOptionValue("threads", 1)
        m, nv = A.shape
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = nv, m
        lp.col_cost_, lp.col_lower_, lp.col_upper_ = c, lb, ub
        lp.row_lower_ = np.full(m, -highspy.kHighsInf)
        lp.row_upper_ = b
        rows, cols = np.nonzero(A)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
        lp.a_matrix_.start_ = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=m))]).astype(np.int32)
        lp.a_matrix_.index_ = cols.astype(np.int32)
        lp.a_matrix_.value_ = A[rows, cols]
        h.clearModel()
        h.passModel(lp)
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return None
        # HiGHS's row duals are d(objective)/d(row bound): <= 0 for an active upper bound of
        # a minimisation, so the multipliers are their negatives (clipped; any lambda >= 0
        # gives a valid bound, these just give the tight one)
        return np.maximum(-np.asarray(h.getSolution().row_dual, np.float64), 0.0)


def safe_dual_bound(c, A_ub, b_ub, A_eq, b_eq, lb, ub, lam, mu) -> float:
    """Weak-duality lower bound of min c.x s.t. A_ub x <= b_ub, A_eq x = b_eq, lb <= x <= ub
    (finite bounds) for multipliers lam >= 0, mu, lowered by its float64 rounding bound."""
    lam = np.maximum(np.asarray(lam, np.float64), 0.0)
    mu = np.asarray(mu, np.float64)
    r = c + A_ub.T @ lam + A_eq.T @ mu
    box = np.minimum(r * lb, r * ub)
    val = -(lam @ b_ub) - (mu @ b_eq) + box.sum()
    mag = np.maximum(np.abs(lb), np.abs(ub))
    r_abs = np.abs(c) + abs(A_ub).T @ lam + abs(A_eq).T @ np.abs(mu)
    err = _ROUND * (np.abs(lam) @ np.abs(b_ub) + np.abs(mu) @ np.abs(b_eq)
                    + np.abs(box).sum() + r_abs @ mag)
    out = float(val - err)
    return out if np.isfinite(out) else -np.inf
