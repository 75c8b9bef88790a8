"""Numerical checks of the certificate's matrix/vector side conditions.

Each check returns a dict of named booleans and numbers plus "ok" (all required
booleans true).  Everything is float64 numpy; tolerances are explicit.
"""
from __future__ import annotations

from typing import Iterable, Optional, Sequence, Tuple

import numpy as np


def _arr(M) -> np.ndarray:
    try:
        import torch

        if isinstance(M, torch.Tensor):
            M = M.detach().double().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    return np.asarray(M, dtype=np.float64)


def hurwitz_certificate(M: np.ndarray) -> Tuple[bool, Optional[np.ndarray]]:
    """For Metzler M: solve M p = -1; M is Hurwitz iff that p exists and p > 0
    (then M p < 0 with p > 0 certifies it).  Returns (hurwitz, p)."""
    M = _arr(M)
    try:
        p = np.linalg.solve(M, -np.ones(M.shape[0]))
    except np.linalg.LinAlgError:
        return False, None
    ok = bool(np.all(np.isfinite(p)) and np.all(p > 0) and np.all(M @ p < 0))
    return ok, p


def check_coupling(M, dt: float, edges: Optional[Iterable[Tuple[int, int]]] = None,
                   require_hurwitz: bool = True, tol: float = 0.0) -> dict:
    """Properties of a coupling matrix M (q, q) for the discrete-time comparison argument.

    metzler: off-diagonals >= -tol.  order_preserving: I + dt*M >= -tol elementwise.
    pattern_ok: non-zero off-diagonals only on ``edges`` (if given).
    hurwitz: by a positive vector p with M p < 0 (valid for Metzler M), cross-checked
    with eigenvalues (spectral_abscissa).  lower_triangular / diag_max: the cheap
    structural test (triangular Metzler: Hurwitz iff diag < 0).
    rho_discrete: spectral radius of I + dt*M (< 1 iff the comparison system contracts).
    """
    M = _arr(M)
    q = M.shape[0]
    if M.shape != (q, q):
        raise ValueError(f"coupling matrix must be square, got {M.shape}")
    off = M[~np.eye(q, dtype=bool)]
    P = np.eye(q) + dt * M
    eig = np.linalg.eigvals(M)
    out = {
        "metzler": bool(off.size == 0 or off.min() >= -tol),
        "min_offdiag": float(off.min()) if off.size else 0.0,
        "order_preserving": bool(P.min() >= -tol),
        "min_I_plus_dtM": float(P.min()),
        "lower_triangular": bool(np.allclose(np.triu(M, 1), 0.0)),
        "diag_max": float(np.diag(M).max()),
        "spectral_abscissa": float(eig.real.max()),
        "rho_discrete": float(np.abs(np.linalg.eigvals(P)).max()),
    }
    hw, p = hurwitz_certificate(M)
    out["hurwitz"] = bool(hw and out["metzler"])
    out["hurwitz_p"] = None if p is None else p.tolist()
    if edges is not None:
        allowed = np.zeros((q, q), dtype=bool)
        for i, j in edges:
            allowed[i, j] = True
        stray = (~allowed) & (~np.eye(q, dtype=bool)) & (np.abs(M) > tol)
        out["pattern_ok"] = bool(not stray.any())
    need = ["metzler", "order_preserving"] + (["hurwitz"] if require_hurwitz else []) + \
        (["pattern_ok"] if edges is not None else [])
    out["ok"] = bool(all(out[k] for k in need))
    return out


def goal_levels(Lambda, delta) -> np.ndarray:
    """c = (-Lambda)^{-1} delta: where the comparison system z+ = (I+dt Λ) z + dt δ
    settles.  c >= 0 for Metzler Hurwitz Λ and δ >= 0."""
    L, d = _arr(Lambda), _arr(delta).reshape(-1)
    if np.allclose(np.triu(L, 1), 0.0, atol=0.0, rtol=0.0) and np.all(np.diag(L) != 0):
        # forward substitution: c_i then depends only on rows <= i, bit for bit, so
        # training a later agent cannot change the goal level (and with it the
        # proof fingerprint) of an agent already certified and frozen
        c = np.zeros_like(d)
        for i in range(d.shape[0]):
            c[i] = (d[i] + L[i, :i] @ c[:i]) / (-L[i, i])
        return c
    return np.linalg.solve(-L, d)


def check_levels(Lambda, delta, b, tol: float = 0.0, c_hat=None) -> dict:
    """Domain levels b: need b >= 0 and Λ b + δ <= 0 (then {V <= b} is invariant
    wherever the Lyapunov condition holds); implies b >= c.  If an explicit goal
    level c_hat is used by the goal queries, it must satisfy c_hat >= c."""
    L, d, b = _arr(Lambda), _arr(delta).reshape(-1), _arr(b).reshape(-1)
    r = L @ b + d
    c = goal_levels(L, d)
    out = {
        "delta_nonneg": bool(d.min() >= -tol),
        "b_nonneg": bool(b.min() >= -tol),
        "residual_max": float(r.max()),
        "levels_invariant": bool(r.max() <= tol),
        "c": c.tolist(),
        "b_ge_c": bool(np.all(b >= c - max(tol, 1e-12) * (1 + np.abs(c)))),
    }
    need = ["delta_nonneg", "b_nonneg", "levels_invariant"]
    if c_hat is not None:
        ch = _arr(c_hat).reshape(-1)
        out["c_hat_ge_c"] = bool(np.all(ch >= c - tol))
        need.append("c_hat_ge_c")
    out["ok"] = bool(all(out[k] for k in need))
    return out


def steps_to_goal(Lambda, delta, b, dt: float, goal_margin: Sequence[float] | float,
                  max_steps: int = 10 ** 6, c_hat=None) -> Optional[int]:
    """Smallest K with (I + dt Λ)^K (b - c) <= goal_margin + (c_hat - c): after K
    steps every trajectory starting in {V <= b} has V < c_hat + goal_margin, so it
    lies in the goal if the goal queries proved V_i > c_hat_i + goal_margin on
    X_i minus int G_i (c_hat = c by default).  None if not reached in max_steps."""
    L, d, b = _arr(Lambda), _arr(delta).reshape(-1), _arr(b).reshape(-1)
    c = goal_levels(L, d)
    m = np.broadcast_to(np.asarray(goal_margin, dtype=np.float64), c.shape)
    if c_hat is not None:
        m = m + (_arr(c_hat).reshape(-1) - c)
    if np.any(m <= 0):
        raise ValueError("need goal_margin + (c_hat - c) > 0 (otherwise no finite bound exists)")
    P = np.eye(L.shape[0]) + dt * L
    z = b - c
    for k in range(max_steps + 1):
        if np.all(z <= m):
            return k
        z = P @ z
    return None


def check_all(Lambda, Upsilon, delta, b, dt: float, edges=None, c_hat=None, lambda_edges=None) -> dict:
    """Side conditions (S1)-(S3) of docs/theory.md's theorem in one dict (key 'ok').
    lambda_edges: Lambda's own edge set when it differs from the agent graph
    ``edges`` (several Lyapunov components per agent)."""
    out = {"Lambda": check_coupling(Lambda, dt, edges if lambda_edges is None else lambda_edges,
                                    require_hurwitz=True),
           "Upsilon": check_coupling(Upsilon, dt, edges, require_hurwitz=False),
           "levels": check_levels(Lambda, delta, b, c_hat=c_hat)}
    out["ok"] = bool(out["Lambda"]["ok"] and out["Upsilon"]["ok"] and out["levels"]["ok"])
    return out


def check_domains(system, n_samples: int = 2000, seed: int = 0) -> dict:
    """(S4) of docs/theory.md for any InterconnectedSystem: initial and goal boxes
    inside the operating box, each unsafe box inside it, the equilibrium in the
    goal box, and w_i = observe(i, neighbour states) inside observation_box(i)
    (resp. initial_observation_box) whenever the neighbours are in their operating
    (resp. initial) boxes.  The last two are checked on box corners plus
    ``n_samples`` random points: a proof when observe is a coordinate selection
    (as in the platoon), a sampled check otherwise (reported as such)."""
    import itertools

    import torch

    from ..systems.base import Box

    gen = torch.Generator().manual_seed(seed)
    out = {"initial_in_operating": True, "goal_in_operating": True, "unsafe_in_operating": True,
           "equilibrium_in_goal": True, "observation_ok": True, "initial_observation_ok": True,
           "observation_check": "corners+samples", "failures": []}

    def nbr_box(nb, initial: bool) -> Box:
        if nb.exogenous:
            a = system.exogenous_agents[nb.index]
            return a.initial_box if initial else a.state_box
        return system.initial_box(nb.index) if initial else system.operating_box(nb.index)

    for i in range(system.q):
        op = system.operating_box(i)
        for key, ok in (("initial_in_operating", op.contains_box(system.initial_box(i))),
                        ("goal_in_operating", op.contains_box(system.goal_box(i))),
                        ("unsafe_in_operating", all(op.contains_box(u) for u in system.unsafe_boxes(i))),
                        ("equilibrium_in_goal", bool(system.goal_box(i).contains(system.equilibrium(i))[0]))):
            if not ok:
                out[key] = False
                out["failures"].append(f"agent {i + 1}: {key}")
        for initial, key, wbox in ((False, "observation_ok", system.observation_box(i)),
                                   (True, "initial_observation_ok", system.initial_observation_box(i))):
            boxes = [nbr_box(nb, initial) for nb in system.neighbours(i)]
            joint = Box.product(boxes)
            if joint.dim <= 12:
                corners = np.array(list(itertools.product(*zip(joint.lo, joint.hi))))
            else:
                corners = np.empty((0, joint.dim))
            pts = np.concatenate([corners, joint.sample(n_samples, gen, torch.float64).numpy()])
            cols, k = [], 0
            for b in boxes:
                cols.append(torch.as_tensor(pts[:, k:k + b.dim]))
                k += b.dim
            with torch.no_grad():
                w = system.observe(i, cols).numpy()
            if not bool(np.all(wbox.contains(w, tol=1e-12))):
                out[key] = False
                out["failures"].append(f"agent {i + 1}: w outside {key.replace('_ok', '')} box")
    out["ok"] = not out["failures"]
    return out
