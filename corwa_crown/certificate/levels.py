"""Domain levels b chosen from the initial set ("init" rule).

The default rule b = beta c ties the domain D = {V <= b} to the goal level
c = (-Λ)^{-1} δ: raising the slack δ (which the Lyapunov query at a disturbed
equilibrium needs) also inflates D, and the Lyapunov / domain / barrier queries
must then hold on a larger set.  The "init" rule decouples them: b is the
smallest vector with

    b_i >= factor * max_{x in grid(X_I,i)} V_i(x)     (init_level then has room)
    Λ b + δ <= 0                                       (S3: D is invariant)

computed by the monotone fixed-point iteration
b_i <- max(m_i, (sum_{j != i} λ_ij b_j + δ_i) / (-λ_ii)), which converges for a
Metzler Hurwitz Λ (for the platoon's lower-triangular chain one sweep is exact).

The grid maximum is *not* a bound on max V_i over X_I; it does not need to be:
the `init_level_i` query proves V_i < b_i on all of X_I, so a too-small b shows
up as a `sat` query, never as a wrong certificate.  The grid is fixed (corners,
centre and a regular lattice), so the same nets always give the same b.
"""
from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np
import torch

from ..systems.base import Box


def lattice(box: Box, per_dim: int) -> torch.Tensor:
    """Regular lattice with ``per_dim`` points per dimension (corners included),
    (per_dim^d, d) float64."""
    axes = [np.linspace(lo, hi, max(2, int(per_dim))) for lo, hi in zip(box.lo, box.hi)]
    pts = np.array(list(itertools.product(*axes)), dtype=np.float64)
    return torch.as_tensor(pts)


@torch.no_grad()
def init_set_maxima(system, nets, per_dim: int = 33) -> np.ndarray:
    """m_i = max of V_i over a lattice of X_I,i (x W_I,i for neighbourhood-input V), (q,) float64;
    (q*m,) with m Lyapunov components per agent (agent-major)."""
    out = []
    nbhd = bool(getattr(nets, "V_on_neighbourhood", False))
    for i in range(system.q):
        box = system.initial_box(i)
        if nbhd:
            box = Box.product([box, system.initial_observation_box(i)])
        x = lattice(box, per_dim)
        V = nets.V[i]
        p = next(V.parameters(), None)
        dt = p.dtype if p is not None else torch.float32
        out.extend(V(x.to(dt)).max(dim=0).values.double().tolist())  # one maximum per component
    return np.asarray(out, dtype=np.float64)


def smallest_invariant_levels(Lambda: np.ndarray, delta: np.ndarray, floor: Sequence[float],
                              rel_slack: float = 1e-9, sweeps: int = 200) -> np.ndarray:
    """Smallest b >= floor with Λ b + δ <= 0 (Λ Metzler with negative diagonal), (q,).

    Raises ValueError if the iteration does not settle (Λ not Hurwitz: no such b)."""
    L = np.asarray(Lambda, dtype=np.float64)
    d = np.asarray(delta, dtype=np.float64).reshape(-1)
    m = np.asarray(floor, dtype=np.float64).reshape(-1)
    diag = np.diag(L).copy()
    if np.any(diag >= 0):
        raise ValueError(f"Lambda needs a negative diagonal for the level rule, got {diag.tolist()}")
    off = L - np.diag(diag)
    b = np.maximum(m, 0.0)
    for _ in range(int(sweeps)):
        nb = np.maximum(m, (off @ b + d) / (-diag))
        if np.all(nb <= b * (1 + 1e-15) + 1e-300):
            b = np.maximum(b, nb)
            break
        b = nb
    else:
        raise ValueError("domain levels did not settle: Lambda b + delta <= 0 has no solution (Lambda not Hurwitz?)")
    # a hair above the fixed point so that Λ b + δ <= 0 survives rounding
    return b * (1.0 + rel_slack)


def init_rule_levels(system, nets, Lambda: np.ndarray, delta: np.ndarray, factor: float,
                     per_dim: int = 33) -> np.ndarray:
    """The "init" rule: b (q,) as described in the module docstring."""
    if factor <= 1.0:
        raise ValueError(f"init level factor must be > 1, got {factor}")
    return smallest_invariant_levels(Lambda, delta, factor * init_set_maxima(system, nets, per_dim))
