"""Batched closed-loop rollouts of any :class:`~corwa_crown.systems.base.InterconnectedSystem`.

Shapes: B runs, q agents, n state dim, m control dim, T steps.  A controller maps
(x (B, q, n), e (B, n_exo)) to u (B, q, m); ``system.step`` saturates u and advances
the certified agents; each exogenous agent moves by its own ``step(e, d)`` with the
disturbance d drawn uniformly from its disturbance box (a random admissible
profile, inside the set every certificate assumes).  States are float64.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional

import numpy as np
import torch

Controller = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class ClosedLoopRun:
    """x: (B, T+1, q, n) certified agents' states; e: (B, T+1, n_exo); u: (B, T, q, m)
    controls after saturation; dt: period [s]."""

    x: np.ndarray
    e: np.ndarray
    u: np.ndarray
    dt: float


def _sample(box, n: int, gen: torch.Generator) -> torch.Tensor:
    lo = torch.as_tensor(box.lo, dtype=torch.float64)
    hi = torch.as_tensor(box.hi, dtype=torch.float64)
    return lo + (hi - lo) * torch.rand((n, lo.numel()), generator=gen, dtype=torch.float64)


def initial_states(system, n_runs: int, seed: int = 0):
    """(x0 (B, q, n), e0 (B, n_exo)) uniform in the initial boxes."""
    gen = torch.Generator().manual_seed(int(seed))
    x0 = torch.stack([_sample(system.initial_box(i), n_runs, gen) for i in range(system.q)], dim=1)
    es = [_sample(a.initial_box, n_runs, gen) for a in system.exogenous_agents]
    e0 = torch.cat(es, dim=1) if es else torch.zeros((n_runs, 0), dtype=torch.float64)
    return x0, e0


def closed_loop(system, controller: Controller, n_steps: int, n_runs: int = 1, seed: int = 0,
                x0: Optional[torch.Tensor] = None, e0: Optional[torch.Tensor] = None) -> ClosedLoopRun:
    """Roll ``controller`` out on ``system`` for ``n_steps`` steps from x0 (default:
    uniform in the initial boxes)."""
    if n_steps < 0 or n_runs < 1:
        raise ValueError(f"need n_steps >= 0 and n_runs >= 1, got {n_steps}, {n_runs}")
    if x0 is None or e0 is None:
        sx, se = initial_states(system, n_runs, seed)
        x0 = sx if x0 is None else x0
        e0 = se if e0 is None else e0
    gen = torch.Generator().manual_seed(int(seed) + 1)
    x, e = torch.as_tensor(x0, dtype=torch.float64), torch.as_tensor(e0, dtype=torch.float64)
    xs, es, us = [x], [e], []
    sl = system.exogenous_slices()
    with torch.no_grad():
        for _ in range(int(n_steps)):
            u = system.clip_control(controller(x, e).to(torch.float64))
            x_next = system.step(x, e, u)
            parts = [a.step(e[:, sl[k]], _sample(a.disturbance_box, x.shape[0], gen))
                     for k, a in enumerate(system.exogenous_agents)]
            e = torch.cat(parts, dim=1) if parts else e
            x = x_next
            xs.append(x), es.append(e), us.append(u)
    u_all = torch.stack(us, dim=1) if us else torch.zeros((x.shape[0], 0, system.q, system.control_dim))
    return ClosedLoopRun(torch.stack(xs, 1).numpy(), torch.stack(es, 1).numpy(), u_all.numpy(), float(system.dt))


def policy_controller(system, policies) -> Controller:
    """u_i = pi_i(x_i, w_i) for each agent (policies: one torch module per agent on (N, n + obs_dim))."""
    def ctrl(x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        ws = system.observations(x, e)
        out = []
        for i, pi in enumerate(policies):
            dtype = next(pi.parameters()).dtype if any(True for _ in pi.parameters()) else torch.float32
            y = torch.cat([x[:, i, :], ws[i]], dim=1).to(dtype)
            out.append(pi(y).to(torch.float64))
        return torch.stack(out, dim=1)
    return ctrl


def _in_box(pts: np.ndarray, box) -> np.ndarray:
    return np.all((pts >= box.lo) & (pts <= box.hi), axis=-1)


def reach_avoid_metrics(system, run: ClosedLoopRun) -> Dict[str, object]:
    """Per-run safety and reach facts (counts over the B runs): entered an unsafe box,
    left the operating box, reached every goal box by the end (and the first step at
    which all agents were in their goal boxes)."""
    B, T1 = run.x.shape[0], run.x.shape[1]
    unsafe = np.zeros(B, dtype=bool)
    left = np.zeros(B, dtype=bool)
    in_goal = np.ones((B, T1), dtype=bool)
    for i in range(system.q):
        xi = run.x[:, :, i, :]
        for ub in system.unsafe_boxes(i):
            unsafe |= _in_box(xi, ub).any(axis=1)
        left |= ~_in_box(xi, system.operating_box(i)).all(axis=1)
        in_goal &= _in_box(xi, system.goal_box(i))
    first = np.where(in_goal.any(axis=1), in_goal.argmax(axis=1), -1)
    return {"runs": int(B), "steps": int(T1 - 1), "unsafe_runs": int(unsafe.sum()),
            "left_operating_box_runs": int(left.sum()), "goal_at_end_runs": int(in_goal[:, -1].sum()),
            "max_first_goal_step": int(first.max()) if (first >= 0).all() else None}
