"""Scalable side-condition checks (S1)-(S3) on sparse target couplings.

No dense N x N matrix and no eigendecomposition is ever formed.  Sign tests on
stored entries are exact.  Inequalities of the form M x + y <= 0 (or < 0) are
evaluated in float64 with a rigorous a-priori rounding bound; rows the bound
cannot decide are re-evaluated exactly in rational arithmetic
(:class:`fractions.Fraction`, which represents every float64 exactly), so
every verdict below is about the real numbers, not about rounding luck.

Hurwitz test (:func:`check_hurwitz`):

* acyclic off-diagonal graph (e.g. the predecessor chain): a symmetric
  permutation makes M triangular, so its eigenvalues are its diagonal entries;
  M is Hurwitz iff max_i m_ii < 0 (no Metzler assumption needed).
* otherwise, for Metzler M (off-diagonals >= 0): solve M p = -1 with a sparse LU
  and accept iff p > 0 and M p < 0 (checked rigorously, as above).  Why that
  certifies Hurwitz: with D = diag(p), D^{-1} M D has the same eigenvalues as M,
  diagonal m_ii and nonnegative off-diagonals m_ij p_j / p_i.  Gershgorin's
  theorem puts every eigenvalue z in some disc |z - m_ii| <= sum_{j != i}
  m_ij p_j / p_i, so Re z <= m_ii + sum_{j != i} m_ij p_j / p_i = (M p)_i / p_i
  < 0.  Any p > 0 with M p < 0 works, so the LU's rounding errors in p do not
  matter: only the final residual check must be exact.  Conversely, if Metzler
  M is Hurwitz then -M is a nonsingular M-matrix, (-M)^{-1} >= 0, and
  p = (-M)^{-1} 1 > 0 exists: the test is complete up to the conditioning of
  the solve (a nearly singular M can be refused although Hurwitz; never the
  other way round).
"""
from __future__ import annotations

from fractions import Fraction
from typing import Dict, Optional

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

_U = 2.0 ** -53


def _gamma(n: int) -> float:
    return n * _U / (1.0 - n * _U)


def _offdiag(M: sp.csr_matrix) -> sp.csr_matrix:
    off = M.tocoo()
    keep = off.row != off.col
    return sp.csr_matrix((off.data[keep], (off.row[keep], off.col[keep])), shape=M.shape)


def affine_sign(M: sp.csr_matrix, x: np.ndarray, y: np.ndarray, strict: bool) -> Dict[str, object]:
    """Decide (M x + y)_i <= 0 (or < 0 if strict) for every row i, rigorously.

    Float64 r = M x + y has |r - exact| <= gamma_{k+2} (|M| |x| + |y|) with k the
    largest row length; the bound is inflated (gamma_{2k+6}, plus 1e-300 for
    underflow) to cover its own rounding.  Undecided rows go to exact rationals.
    Returns {"ok", "max" (float max of r), "bound_max", "n_exact", "worst_row"}."""
    M = sp.csr_matrix(M)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r = M @ x + y
    k = int(np.diff(M.indptr).max()) if M.shape[0] else 0
    err = _gamma(2 * k + 6) * (abs(M) @ np.abs(x) + np.abs(y)) + 1e-300
    if strict:
        good, bad = r + err < 0, r - err >= 0
    else:
        good, bad = r + err <= 0, r - err > 0
    unclear = np.flatnonzero(~good & ~bad)
    ok_rows = good.copy()
    for i in unclear.tolist():
        a, b = M.indptr[i], M.indptr[i + 1]
        v = sum((Fraction(float(M.data[t])) * Fraction(float(x[M.indices[t]])) for t in range(a, b)), Fraction(0))
        v += Fraction(float(y[i]))
        ok_rows[i] = v < 0 if strict else v <= 0
    worst = int(np.argmax(r)) if r.size else -1
    return {"ok": bool(np.all(ok_rows)), "max": float(r.max()) if r.size else 0.0,
            "bound_max": float(err.max()) if r.size else 0.0, "n_exact": int(unclear.size),
            "n_failing_rows": int((~ok_rows).sum()), "worst_row": worst}


def check_metzler(M: sp.csr_matrix) -> Dict[str, object]:
    """Off-diagonal entries >= 0 (exact sign test on the stored entries)."""
    off = _offdiag(M)
    mn = float(off.data.min()) if off.nnz else 0.0
    return {"metzler": bool(mn >= 0.0), "min_offdiag": mn, "n_offdiag": int(off.nnz)}


def check_order_preserving(M: sp.csr_matrix, dt: np.ndarray) -> Dict[str, object]:
    """I + T M >= 0 elementwise, T = dt of each row's agent (N,) [s].  Off
    diagonal: sign of m_ij (T > 0).  Diagonal: 1 + T_i m_ii >= 0, decided
    exactly where float64 is within 1e-9 of zero.  Unstored entries are 0."""
    dt = np.broadcast_to(np.asarray(dt, dtype=np.float64), (M.shape[0],))
    d = M.diagonal()
    val = 1.0 + dt * d
    ok = val >= 0
    for i in np.flatnonzero(np.abs(val) <= 1e-9).tolist():
        ok[i] = Fraction(1) + Fraction(float(dt[i])) * Fraction(float(d[i])) >= 0
    off = _offdiag(M)
    off_min = float((dt[off.tocoo().row] * off.tocoo().data).min()) if off.nnz else 0.0
    return {"order_preserving": bool(np.all(ok) and off_min >= 0.0),
            "min_I_plus_TM_diag": float(val.min()) if val.size else 1.0, "min_TM_offdiag": off_min}


def check_hurwitz(M: sp.csr_matrix, metzler: Optional[bool] = None,
                  p_hint: Optional[np.ndarray] = None) -> Dict[str, object]:
    """Hurwitz test by structure (module docstring).  Keys: hurwitz, method,
    diag_max, and for the p-vector method p_min, p_max, residual (affine_sign of
    M p < 0) or a failure message.

    ``p_hint`` (N,): a candidate p tried before the LU solve, e.g. the levels b
    (Lambda b + delta <= 0 with delta > 0 makes b itself a certificate)."""
    M = sp.csr_matrix(M)
    N = M.shape[0]
    d = M.diagonal()
    out: Dict[str, object] = {"diag_max": float(d.max()) if N else 0.0}
    off = _offdiag(M)
    n_comp, _ = connected_components(off, directed=True, connection="strong") if N else (0, None)
    out["acyclic"] = bool(n_comp == N)
    if out["acyclic"]:
        out["method"] = "triangular: acyclic graph, eigenvalues = diagonal entries"
        out["hurwitz"] = bool(N == 0 or d.max() < 0)
        return out
    out["method"] = "p-vector: p > 0 with M p < 0 (M Metzler), p from a sparse LU solve of M p = -1"
    if metzler is None:
        metzler = check_metzler(M)["metzler"]
    if not metzler:
        out.update(hurwitz=False, message="cyclic graph and not Metzler: no p-vector certificate applies")
        return out
    if p_hint is not None:
        ph = np.asarray(p_hint, dtype=np.float64)
        if ph.shape == (N,) and np.all(np.isfinite(ph)) and ph.min() > 0:
            res = affine_sign(M, ph, np.zeros(N), strict=True)
            if res["ok"]:
                out.update(hurwitz=True, method="p-vector: p = the given hint (the levels b) has M p < 0, M Metzler",
                           p_min=float(ph.min()), p_max=float(ph.max()), residual=res)
                return out
    try:
        p = splu(sp.csc_matrix(M)).solve(-np.ones(N))
    except RuntimeError as e:  # exactly singular factor
        out.update(hurwitz=False, message=f"sparse LU failed: {e} (a zero pivot: M is singular or numerically singular; no certificate)")
        return out
    if not np.all(np.isfinite(p)):
        out.update(hurwitz=False, message="solve of M p = -1 gave non-finite entries (singular or ill-conditioned)")
        return out
    out["p_min"], out["p_max"] = float(p.min()), float(p.max())
    if p.min() <= 0:
        out.update(hurwitz=False, message=f"the solution of M p = -1 has min p = {p.min():.6g} <= 0: "
                                          "no positive p exists, so the Metzler matrix is not Hurwitz")
        return out
    res = affine_sign(M, p, np.zeros(N), strict=True)
    out["residual"] = res
    out["hurwitz"] = bool(res["ok"])
    if not res["ok"]:
        out["message"] = f"M p < 0 fails on {res['n_failing_rows']} row(s) (max (M p)_i = {res['max']:.3g})"
    return out


def check_levels(L: sp.csr_matrix, delta: np.ndarray, b: np.ndarray) -> Dict[str, object]:
    """(S3): delta >= 0, b >= 0 and Lambda b + delta <= 0 (rigorous)."""
    r = affine_sign(L, b, delta, strict=False)
    out = {"delta_nonneg": bool(np.all(delta >= 0)), "b_nonneg": bool(np.all(b >= 0)),
           "levels_invariant": bool(r["ok"]), "residual_max": r["max"], "rounding_bound": r["bound_max"],
           "rows_decided_exactly": r["n_exact"]}
    out["ok"] = bool(out["delta_nonneg"] and out["b_nonneg"] and out["levels_invariant"])
    return out


def check_goal_level(L: sp.csr_matrix, delta: np.ndarray, c_hat: np.ndarray, hurwitz_metzler: bool) -> Dict[str, object]:
    """c_hat >= c = (-Lambda)^{-1} delta.  First the sufficient, rigorous test
    Lambda c_hat + delta <= 0 (valid when Lambda is Metzler and Hurwitz: then
    (-Lambda)^{-1} >= 0 and c_hat - c = (-Lambda)^{-1} (-(Lambda c_hat + delta)) >= 0);
    else c from a sparse LU solve, compared with relative tolerance 1e-12 (numerical)."""
    if not hurwitz_metzler:
        return {"ok": False, "method": "none", "message": "needs Lambda Metzler and Hurwitz"}
    r = affine_sign(L, c_hat, delta, strict=False)
    if r["ok"]:
        return {"ok": True, "method": "Lambda c_hat + delta <= 0 (rigorous, sufficient)", "residual_max": r["max"]}
    try:
        c = splu(sp.csc_matrix(-L)).solve(np.asarray(delta, dtype=np.float64))
    except RuntimeError as e:
        return {"ok": False, "method": "solve", "message": f"sparse LU failed: {e}"}
    gap = c_hat - c
    ok = bool(np.all(gap >= -1e-12 * (1.0 + np.abs(c))))
    return {"ok": ok, "method": "solve (numerical, relative tol 1e-12)", "min_c_hat_minus_c": float(gap.min()),
            "residual_max": r["max"]}
