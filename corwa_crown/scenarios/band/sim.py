"""Closed-loop runs of a long platoon under the band-chain certificate's law.

``simulate_band_chain`` runs N followers (true platoon dynamics, corwa_crown.scenarios.platoon.sim.rollout)
from initial states drawn in the verified initial box, for one leader profile, and
reports safety, spacing errors, time-to-collision statistics and whether the certified
per-component bounds (reuse/band.py's b_bar) held along every run.
``plot_band_chain`` draws |e| (the headway spacing error) and |v_i - v_0| over vehicle
index and time.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Dict, Optional

import numpy as np

from .queries import BandConstants, band_controller, band_values
from ..platoon.system import PlatoonConfig


def simulate_band_chain(k: BandConstants, platoon: PlatoonConfig, n: int, leader_kind: str, steps: int = 1200,
                        runs: int = 4, seed: int = 0, b_bar: Optional[Dict[str, float]] = None) -> Dict[str, object]:
    """Summary dict (JSON-ready) plus ``_states`` (runs, steps+1, n, 2) for plotting.

    TTC = s_i / (v_i - v_{i-1}) over the steps where follower i closes in on its
    predecessor (v_i > v_{i-1}); reported as min and percentiles [s]."""
    from ..platoon.sim.rollout import rollout, sample_initial_states
    from ...systems import make
    from ..platoon.leader import make_leader

    cfg = dataclasses.replace(platoon, n_followers=int(n), leader=dataclasses.replace(platoon.leader, kind=leader_kind))
    system = make("platoon", config=cfg)
    leader = make_leader(cfg.leader, cfg.dt)
    x0 = sample_initial_states(system, runs, seed=seed)
    t = time.perf_counter()
    res = rollout(system, band_controller(k), leader, x0, n_steps=steps, seed=seed)
    wall = time.perf_counter() - t
    x = res.states
    s, v = x[..., 0], x[..., 1]
    vp = np.concatenate([res.v0[:, :, None], v[:, :, :-1]], axis=2)
    closing = v - vp
    ttc = np.where(closing > 1e-9, s / np.maximum(closing, 1e-300), np.inf)
    finite = ttc[np.isfinite(ttc)]
    a, g = band_values(k, x)
    per_vehicle = np.sqrt((a ** 2).mean(axis=(0, 1)))
    out: Dict[str, object] = {
        "N": int(n), "leader": leader_kind, "runs": int(runs), "steps": int(steps), "seconds": wall,
        "collision_runs": int(np.any(s < cfg.s_min, axis=(1, 2)).sum()), "min_spacing_m": float(s.min()),
        "max_headway_error_m": float(a.max()), "max_band_distance_mps": float(g.max()),
        "final_max_headway_error_m": float(a[:, -1].max()),
        "rms_headway_error_first_last_m": [float(per_vehicle[0]), float(per_vehicle[-1])],
        "max_abs_u": float(np.abs(res.u).max()),
        "ttc_s": {"closing_fraction": float(np.isfinite(ttc).mean()),
                  "min": float(finite.min()) if finite.size else None,
                  "p1": float(np.percentile(finite, 1)) if finite.size else None,
                  "median": float(np.median(finite)) if finite.size else None},
    }
    if b_bar is not None:
        out["certified_bounds_held"] = bool(a.max() <= b_bar["a"] and g.max() <= b_bar["g"])
    out["_states"], out["_v0"] = x, res.v0
    return out


def plot_band_chain(k: BandConstants, result: Dict[str, object], png) -> str:
    """Two heat maps (run 0): |e| and |v_i - v_0| over time and vehicle index."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = result["_states"][0]
    a, _ = band_values(k, x)
    err = np.abs(x[..., 1] - result["_v0"][0][:, None])
    T = x.shape[0] - 1
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    # |e| decays by (1 - T h k_s) per step whatever the predecessor does: show its first 20 s
    Te = min(T, int(round(20.0 / k.dt)))
    for ax, data, title, n_t in ((axes[0], a[:Te + 1], "headway error |e| [m], first 20 s", Te),
                                 (axes[1], err, "|v_i - v_0| [m/s]", T)):
        im = ax.imshow(data.T, aspect="auto", origin="lower", cmap="viridis", extent=[0, n_t * k.dt, 1, x.shape[1]])
        ax.set_xlabel("time [s]")
        ax.set_ylabel("vehicle index")
        ax.set_title(f"{title}, leader {result['leader']}, run 0")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return str(png)
