"""Platoon performance metrics of a :class:`RolloutResult` (the paper's Table 1 and more).

Definitions (all over the T+1 sampled states k = 0..T of every run b and follower i):

* **Tracking error** (paper: "RMSE between actual and desired velocity").  In a
  platoon the desired velocity of every follower is the leader's speed v0(t)
  (it is v* only when the leader drives at v*), so
  ``tracking_rmse = sqrt(mean_{b,k,i} (v_i[b,k] - v0[b,k])^2)``.  The RMSE
  against the fixed set-point v* is reported too (``tracking_rmse_vstar``).
* **Time-to-collision** (Minderhoud & Bovy's TTC): follower i closes on its
  predecessor when its closing speed c = v_i - v_pred > ``closing_eps`` (v_pred =
  v0 for follower 1).  There TTC = s_i / c seconds, capped at ``ttc_cap_s``
  (so near-zero closing speeds do not dominate the mean); TTC = 0 where s_i <= 0.
  ``avg_ttc_s`` is the mean over all closing samples (pooled over runs, followers,
  steps); samples with c <= closing_eps have no TTC and are left out
  (``ttc_samples`` counts the included ones; avg_ttc_s is None when there are none).
* **Extended TTC measures** (Minderhoud & Bovy 2001), threshold TTC* =
  ``ttc_threshold_s`` (default 3 s): time exposed TET = dt * #{samples with
  TTC <= TTC*} and time integrated TIT = dt * sum (TTC* - TTC) over those samples,
  summed over followers and averaged over runs (``tet_s``, ``tit_s2``).
* **Spacing**: ``min_spacing_m``; ``unsafe_samples`` = samples with s < s_min
  (the certificate's unsafe set), ``collision_samples`` = samples with s <= 0.
* **Goal time** of a run: the first k such that every follower is in the goal box
  at every step k' >= k (to the end of the run); ``None`` if the run does not end
  in the goal box.  Reported in seconds (k * dt).
"""
from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from .rollout import RolloutResult

DEFAULT_TTC_CAP_S = 100.0
DEFAULT_CLOSING_EPS = 1e-6
DEFAULT_TTC_THRESHOLD_S = 3.0


def _pred_speeds(result: RolloutResult) -> np.ndarray:
    """(B, T+1, q) predecessor speed of each follower."""
    v = result.states[..., 1]
    return np.concatenate([result.v0[:, :, None], v[:, :, :-1]], axis=2)


def ttc_samples(result: RolloutResult, ttc_cap_s: float = DEFAULT_TTC_CAP_S,
                closing_eps: float = DEFAULT_CLOSING_EPS) -> np.ndarray:
    """(B, T+1, q) TTC in seconds where closing, NaN elsewhere (see module docstring)."""
    s = result.states[..., 0]
    closing = result.states[..., 1] - _pred_speeds(result)
    mask = closing > closing_eps
    ttc = np.full(s.shape, np.nan)
    ttc[mask] = np.clip(s[mask] / closing[mask], 0.0, ttc_cap_s)  # s <= 0 gives 0
    return ttc


def goal_steps(result: RolloutResult, goal_s, goal_v) -> np.ndarray:
    """(B,) first step k from which every follower stays in the goal box; -1 if never."""
    s, v = result.states[..., 0], result.states[..., 1]
    inside = np.all((s >= goal_s[0]) & (s <= goal_s[1]) & (v >= goal_v[0]) & (v <= goal_v[1]), axis=2)  # (B, T+1)
    # suffix-AND over time: stays[b, k] = inside[b, k:] all true
    stays = np.flip(np.logical_and.accumulate(np.flip(inside, axis=1), axis=1), axis=1)
    T1 = inside.shape[1]
    # stays is false up to some k0 then true to the end; count of trues gives k0
    n_true = stays.sum(axis=1)
    return np.where(n_true > 0, T1 - n_true, -1)


def compute_metrics(system, result: RolloutResult, ttc_cap_s: float = DEFAULT_TTC_CAP_S,
                    closing_eps: float = DEFAULT_CLOSING_EPS, per_run: bool = False,
                    ttc_threshold_s: float = DEFAULT_TTC_THRESHOLD_S) -> Dict[str, object]:
    """Metrics of a batch of runs (module docstring has the exact definitions).

    Returns a JSON-able dict of scalars; with per_run=True also ``per_run``:
    lists of length B (tracking_rmse, avg_ttc_s, min_spacing_m, unsafe, goal_time_s).
    """
    c = system.cfg
    s, v = result.states[..., 0], result.states[..., 1]
    B, T1, q = s.shape
    err = v - result.v0[:, :, None]
    err_star = v - float(c.v_star)
    ttc = ttc_samples(result, ttc_cap_s, closing_eps)
    has = ~np.isnan(ttc)
    with np.errstate(invalid="ignore"):
        low = has & (ttc <= ttc_threshold_s)
    tet = result.dt * low.sum(axis=(1, 2))  # (B,)
    tit = result.dt * np.where(low, ttc_threshold_s - np.nan_to_num(ttc), 0.0).sum(axis=(1, 2))
    unsafe = s < float(c.s_min)
    coll = s <= 0.0
    ks = goal_steps(result, c.goal.s, c.goal.v)
    reached = ks >= 0
    gt = ks[reached] * result.dt
    out: Dict[str, object] = {
        "runs": int(B), "steps": int(T1 - 1), "followers": int(q), "dt": float(result.dt),
        "tracking_rmse": float(np.sqrt(np.mean(err ** 2))),
        "tracking_rmse_vstar": float(np.sqrt(np.mean(err_star ** 2))),
        "avg_ttc_s": float(np.mean(ttc[has])) if has.any() else None,
        "min_ttc_s": float(np.min(ttc[has])) if has.any() else None,
        "ttc_cap_s": float(ttc_cap_s),
        "ttc_samples": int(has.sum()),
        "ttc_sample_fraction": float(has.mean()),
        "ttc_threshold_s": float(ttc_threshold_s),
        "tet_s": float(tet.mean()),
        "tit_s2": float(tit.mean()),
        "min_spacing_m": float(s.min()),
        "unsafe_samples": int(unsafe.sum()),
        "unsafe_runs": int(unsafe.any(axis=(1, 2)).sum()),
        "any_unsafe": bool(unsafe.any()),
        "collision_samples": int(coll.sum()),
        "collision_runs": int(coll.any(axis=(1, 2)).sum()),
        "any_collision": bool(coll.any()),
        "goal_reached_runs": int(reached.sum()),
        "goal_time_s_mean": float(gt.mean()) if gt.size else None,
        "goal_time_s_max": float(gt.max()) if gt.size else None,
        "max_abs_u": float(np.abs(result.u).max()) if result.u.size else 0.0,
    }
    if B == 1:
        out["goal_time_s"] = float(gt[0]) if gt.size else None
    if per_run:
        with np.errstate(invalid="ignore"):
            run_ttc = [float(np.mean(ttc[b][has[b]])) if has[b].any() else None for b in range(B)]
        out["per_run"] = {
            "tracking_rmse": np.sqrt(np.mean(err ** 2, axis=(1, 2))).tolist(),
            "avg_ttc_s": run_ttc,
            "min_spacing_m": s.min(axis=(1, 2)).tolist(),
            "unsafe": unsafe.any(axis=(1, 2)).tolist(),
            "goal_time_s": [float(k * result.dt) if k >= 0 else None for k in ks.tolist()],
        }
    return out


def in_box_all_time(result: RolloutResult, box_s, box_v) -> np.ndarray:
    """(B,) whether every follower stays in the box [s] x [v] at every sample."""
    s, v = result.states[..., 0], result.states[..., 1]
    return np.all((s >= box_s[0]) & (s <= box_s[1]) & (v >= box_v[0]) & (v <= box_v[1]), axis=(1, 2))


def goal_time_s(result: RolloutResult, system) -> Optional[float]:
    """Goal time of run 0 in seconds (None if it never settles in the goal box)."""
    k = int(goal_steps(result, system.cfg.goal.s, system.cfg.goal.v)[0])
    return None if k < 0 else k * result.dt
