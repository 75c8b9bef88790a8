"""Plots of the robot-team ablation (issue #6): trajectories, obstacle and inter-agent
distances, certificate slices, and the dense check of the sampled-data bound.
All write PNG files (matplotlib, Agg backend)."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

from .margins import sampled_data_bound
from .continuous import SampledRobotTeam, period_mean_deviation
from .metrics import plot_robots
from .policy import twist_clamp


def plot_inter_agent(out: Path, rollouts: Dict[str, object], plt) -> Path:
    """Inter-agent distance statistics: the closest pair over time (every seed: median line,
    min-max band) and the distribution of every pairwise distance over all seeds and steps."""
    fig, axs = plt.subplots(1, 2, figsize=(12, 3.8), gridspec_kw={"width_ratios": [2, 1]})
    dists = {}
    for name, r in rollouts.items():
        p = r.positions                                   # (B, T + 1, q, 2)
        q = p.shape[2]
        iu = np.triu_indices(q, 1)
        d = np.linalg.norm(p[:, :, :, None, :] - p[:, :, None, :, :], axis=-1)[:, :, iu[0], iu[1]]
        closest = d.min(axis=2)                           # (B, T + 1)
        t = np.arange(closest.shape[1]) * r.dt
        line, = axs[0].plot(t, np.median(closest, axis=0), lw=1, label=name)
        axs[0].fill_between(t, closest.min(axis=0), closest.max(axis=0), color=line.get_color(), alpha=0.2)
        dists[name] = d.ravel()
    axs[0].set_yscale("log")
    axs[0].set_xlabel("t [s]")
    axs[0].set_ylabel("closest pair distance [m]")
    axs[0].legend(fontsize=7)
    axs[0].grid(alpha=0.3)
    axs[1].boxplot(list(dists.values()), whis=(0, 100))
    axs[1].set_xticks(range(1, len(dists) + 1), list(dists), rotation=30, fontsize=8)
    axs[1].set_yscale("log")
    axs[1].set_ylabel("pairwise distance [m] (all pairs, seeds, steps)")
    axs[1].grid(alpha=0.3)
    fig.tight_layout()
    path = out / "inter_agent_distance.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def ablation_plots(out: Path, system, rollouts: Dict[str, object], cert, files: List[str]) -> None:
    """Trajectories (deepsets, noncoop, apf), min obstacle distance over time, inter-agent
    distance statistics and the h / V contour slices of ``cert``; appends the PNG paths to files."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    for name in ("deepsets", "noncoop", "apf"):
        if name in rollouts:
            p = plot_robots(system, rollouts[name], out / f"trajectory_{name}.png", title=f"{name}: paths and formation")
            files.append(str(p))
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name, r in rollouts.items():
        p = r.positions[0]
        od = np.linalg.norm(p[:, :, None, :] - system.obstacle_centres, axis=-1) - system.obstacle_radii
        ax.plot(np.arange(p.shape[0]) * r.dt, od.min(axis=(1, 2)), label=name, lw=1)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("min obstacle distance [m]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "min_obstacle_distance.png", dpi=110)
    plt.close(fig)
    files.append(str(out / "min_obstacle_distance.png"))
    files.append(str(plot_inter_agent(out, rollouts, plt)))
    fig, axs = plt.subplots(1, 2, figsize=(12, 3.8))
    X = cert.geom.X
    gx, gy = np.meshgrid(np.linspace(X.lo[0], X.hi[0], 281), np.linspace(X.lo[1], X.hi[1], 101))
    with torch.no_grad():
        hv = cert.h(torch.tensor(np.stack([gx.ravel(), gy.ravel()], 1), dtype=torch.float32)).numpy().reshape(gx.shape)
    cs = axs[0].contourf(gx, gy, hv, levels=20, cmap="RdYlGn")
    axs[0].contour(gx, gy, hv, levels=[0.0], colors="k")
    for c, rad in zip(system.obstacle_centres, system.obstacle_radii):
        axs[0].add_patch(plt.Circle(c, rad, fill=False, color="k", lw=0.8))
    axs[0].set_aspect("equal")
    axs[0].set_title("h(p) [m] (black: h = 0)")
    fig.colorbar(cs, ax=axs[0])
    E = cert.cfg.e_box
    ex, ey = np.meshgrid(np.linspace(-E, E, 121), np.linspace(-E, E, 121))
    with torch.no_grad():
        vv = cert.V(torch.tensor(np.stack([ex.ravel(), ey.ravel()], 1), dtype=torch.float32)).numpy().reshape(ex.shape)
    cs = axs[1].contourf(ex, ey, vv, levels=20)
    axs[1].contour(ex, ey, vv, levels=[cert.cfg.c, cert.cfg.b], colors=["w", "k"])
    axs[1].set_aspect("equal")
    axs[1].set_title("V(e) of one agent (white: c, black: b)")
    axs[1].set_xlabel("e_x [m]")
    axs[1].set_ylabel("e_y [m]")
    fig.colorbar(cs, ax=axs[1])
    fig.tight_layout()
    fig.savefig(out / "certificate_slices.png", dpi=110)
    plt.close(fig)
    files.append(str(out / "certificate_slices.png"))


def plot_sampled_deviation(out: Path, system, cfg, n: int = 20000, seed: int = 0) -> dict:
    """Dense check of the sampled-data bound, with a PNG: random joint states (robots within
    +-1.5 m of each other, any heading) and twists anywhere in the policy's envelope, one
    period of the continuous plant.  Returns the measured maxima next to the bounds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sd = sampled_data_bound(system, cfg)
    g = torch.Generator().manual_seed(seed)
    B, q = n, system.q
    x = torch.zeros((B, q, 3), dtype=torch.float64)
    x[..., :2] = torch.tensor([10.0, 0.0], dtype=torch.float64) + 1.5 * (2 * torch.rand((B, q, 2), generator=g,
                                                                                         dtype=torch.float64) - 1)
    x[..., 2] = np.pi * (2 * torch.rand((B, q), generator=g, dtype=torch.float64) - 1)
    tw = (2 * torch.rand((B, q, 3), generator=g, dtype=torch.float64) - 1) * \
        torch.tensor([cfg.v_box, cfg.v_box, cfg.omega_max], dtype=torch.float64)
    # into the policy's octagonal envelope: twists outside it are ones the policy never commands
    # (the box's corners exceed the wheel limits, where the plant saturates and eta does not apply)
    tw = torch.cat([twist_clamp(tw[..., :2].reshape(-1, 2), cfg.v_box, cfg.v_sum).reshape(B, q, 2), tw[..., 2:]], -1)
    quiet = SampledRobotTeam(dataclasses.replace(system.cfg, interaction_gain=0.0))
    rot = period_mean_deviation(quiet, x, tw).norm(dim=-1).flatten().numpy()
    tot = period_mean_deviation(SampledRobotTeam(system.cfg), x, tw).abs().amax(dim=-1).flatten().numpy()
    Kk = system.n_slots * float(system.cfg.interaction_gain)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    axs[0].hist(rot, bins=80, color="tab:blue")
    axs[0].axvline(sd.eta, color="k", ls="--", label=f"eta = {sd.eta:.2e} m/s (bound)")
    axs[0].set_xlabel("||mean twist - sampled twist|| [m/s] (no interaction)")
    axs[0].legend()
    axs[1].hist(tot, bins=80, color="tab:orange")
    axs[1].axvline(Kk + sd.eta, color="k", ls="--", label=f"K k + eta = {Kk + sd.eta:.3f} m/s (query box)")
    axs[1].set_xlabel("per-axis |mean velocity - sampled twist| [m/s]")
    axs[1].legend()
    fig.suptitle(f"continuous plant, one period, {n} random team states x {q} robots")
    fig.tight_layout()
    path = out / "sampled_data_deviation.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return {"samples": int(rot.size), "max_rotation_deviation": float(rot.max()), "eta": sd.eta,
            "max_axis_deviation": float(tot.max()), "query_drift_half_width": Kk + sd.eta, "plot": str(path),
            "kind": "sampled check of the bounds (the bounds themselves are analytic)"}
