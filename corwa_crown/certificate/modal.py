"""Queries in modal coordinates (``certificate.coordinates: modal``).

With one Lyapunov component per closed-loop mode (nets.V_components = n, the
modal prior of train/priors.py), agent j's components are
V_jk(x) = |r_jk(x)| + rest_jk(x) >= |r_jk(x)|, r_j = R_j (x - x_j*) / scale_j linear
and invertible.  So the domain D_j = {x_j in X_j, V_jk <= b_jk for all k} lies in
the parallelogram P_j = {|r_jk| <= b_jk}, a box in the coordinates y_j = r_j(x_j).
The on-D queries (lyapunov, barrier, domain) are then stated over y for every
certified agent's state (inputs x_j = x_j* + scale_j R_j^-1 y_j via a fixed linear
input map), on P_j split at y_jk = 0 into orthants, without the D-guard: a
statement on all of P_j is stronger than one on D_j, so the theorem of
docs/theory.md still applies (section 5.10).  Why: V's kinks r_jk = 0 are then
box faces, so on each orthant V is linear in y, and (with the Lyapunov outputs
split as rhs - rest -+ r) CROWN bounds the Lyapunov query exactly wherever the
policy does not saturate; in state coordinates the same kinks cut every box
obliquely and branch-and-bound needs 10^5 boxes or more.
"""
from __future__ import annotations

import itertools
from typing import List

import numpy as np
import torch

MODAL_KINDS = ("lyapunov", "barrier", "domain")  # on-D queries; "goal" becomes GoalInclusion


def modal_map(nets, j: int) -> tuple:
    """(M, x*) with x_j = x* + M y_j, M = diag(scale) R_j^-1 (n, n) float64."""
    V = nets.V[j]
    if getattr(V, "quad", None) != "abs" or getattr(V, "components", 1) != V.R.weight.shape[0]:
        raise ValueError(f"agent {j + 1}: modal coordinates need V_quad 'abs' and one R row per "
                         f"component (nets.V_components = nets.V_quad_rank = state dimension)")
    R = V.R.weight.detach().double().cpu().numpy()
    if R.shape[0] != R.shape[1]:
        raise ValueError(f"agent {j + 1}: modal coordinates need a square R (V_quad_rank = state dim), got {R.shape}")
    if abs(np.linalg.det(R)) < 1e-12:
        raise ValueError(f"agent {j + 1}: R is singular; no modal coordinates")
    inv_scale = V.norm.inv_scale.detach().double().cpu().numpy()
    centre = V.norm.centre.detach().double().cpu().numpy()
    return np.diag(1.0 / inv_scale) @ np.linalg.inv(R), centre


def _group_alternatives(layout, boxes, name: str) -> List[tuple]:
    """Distinct (lo, hi) restrictions of the boxes to one input group."""
    sl = layout.groups[name]
    out = []
    for lo, hi in boxes:
        pair = (tuple(np.asarray(lo)[sl]), tuple(np.asarray(hi)[sl]))
        if pair not in out:
            out.append(pair)
    return out


def to_modal(cond, system, nets, layout, b: np.ndarray) -> None:
    """Restate ``cond`` (built on ``layout``) over modal coordinates in place:
    input map, orthant boxes |y_jk| <= b_jk, input names; guard off; Lyapunov
    outputs split.  b: the domain levels (the goal query passes c_hat)."""
    mod, m = cond.module, nets.m
    groups = [("x", cond.agent)] + [(f"nbr{k}", nb.index) for k, nb in enumerate(system.neighbours(cond.agent))
                                    if not nb.exogenous]
    n_in = cond.n_in
    W, off = np.eye(n_in), np.zeros(n_in)
    names = list(cond.input_names)
    parts = []  # per group in column order: list of (lo, hi) alternatives
    modal_groups = {g: j for g, j in groups}
    for gname, sl in sorted(layout.groups.items(), key=lambda kv: kv[1].start):
        if gname in modal_groups:
            j = modal_groups[gname]
            M, centre = modal_map(nets, j)
            if M.shape[0] != sl.stop - sl.start:
                raise ValueError(f"{cond.name}: group {gname} has {sl.stop - sl.start} inputs, "
                                 f"agent {j + 1}'s modal map {M.shape[0]}")
            W[sl, sl], off[sl] = M, centre
            bj = np.asarray(b, dtype=np.float64)[j * m:(j + 1) * m]
            if np.any(bj <= 0) or not np.all(np.isfinite(bj)):
                raise ValueError(f"{cond.name}: levels b of agent {j + 1} must be finite and > 0, got {bj}")
            names[sl] = [f"y{k + 1}_{j + 1}" for k in range(m)]
            # the input map is stored in float32: widen the boxes a little so that
            # every point of D still maps inside them after rounding (a larger box
            # only claims more)
            bj = bj * (1.0 + 1e-6) + 1e-9
            parts.append([tuple(zip(*sides)) for sides in itertools.product(*[[(-bk, 0.0), (0.0, bk)] for bk in bj])])
        else:
            parts.append(_group_alternatives(layout, cond.boxes, gname))
    boxes = []
    for combo in itertools.product(*parts):
        lo = np.concatenate([np.asarray(c[0], dtype=np.float64) for c in combo])
        hi = np.concatenate([np.asarray(c[1], dtype=np.float64) for c in combo])
        boxes.append((lo, hi))
    mod.set_input_map(W, off)
    mod.guard = False
    if cond.kind == "lyapunov":
        mod.enable_split()
    cond.boxes, cond.input_names = boxes, names


def to_state(cond, y: torch.Tensor) -> torch.Tensor:
    """State-coordinate inputs z = W y + offset of a (possibly modal) condition."""
    W = getattr(cond.module, "in_W", None)
    return y if W is None else y @ W + cond.module.in_b
