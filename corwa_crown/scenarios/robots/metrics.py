"""Closed-loop rollouts, metrics and a trajectory plot for the robot team.

Shapes: B runs, T steps, q robots; states (x, y [m], theta [rad]), wheel speeds
[rad/s].  A controller maps the joint state x (B, q, 3) to wheel speeds u
(B, q, 3) (the APF nominal law by default); :func:`simulate` applies the true
plant ``system.step`` (wheel saturation, speed clip, interaction drift) T times in
float64.  The metrics are the paper's Table (ablation): mean speed, minimum
obstacle distance (centre distance minus radius), minimum inter-agent distance,
plus formation error and whether the leader reached its target.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Optional

import matplotlib

matplotlib.use("Agg")  # files only, no display (headless CI / servers)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from .system import RobotTeamSystem  # noqa: E402

Controller = Callable[[torch.Tensor], torch.Tensor]
"""x (B, q, 3) float64 -> u (B, q, 3) wheel speeds [rad/s]."""


@dataclass
class RobotRollout:
    """Trajectories of B runs (float64 numpy).

    states: (B, T+1, q, 3) at t = k dt, k = 0..T;  u: (B, T, q, 3) wheel speeds
    actually applied (after saturation to [-u_max, u_max]);  dt [s]."""

    states: np.ndarray
    u: np.ndarray
    dt: float

    @property
    def batch(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[1])

    @property
    def positions(self) -> np.ndarray:
        """(B, T+1, q, 2) [m]."""
        return self.states[..., :2]


def simulate(system: RobotTeamSystem, controller: Optional[Controller] = None, x0: Optional[torch.Tensor] = None,
             n_steps: Optional[int] = None, batch: int = 1, seed: int = 0) -> RobotRollout:
    """Roll the team out for ``n_steps`` (default ``cfg.n_steps`` = 600) steps.

    x0 (B, q, 3) or (q, 3); default: the nominal start (leader at ``start``,
    followers at their offsets, heading 0) for run 0 and uniform draws from the
    initial boxes for runs 1..batch-1.  controller defaults to the APF law."""
    T = int(system.cfg.n_steps if n_steps is None else n_steps)
    if x0 is None:
        nominal = np.stack([np.concatenate([system.cfg._start_xy(i), [0.0]]) for i in range(system.q)])
        x = torch.as_tensor(nominal, dtype=torch.float64).unsqueeze(0)
        if batch > 1:
            x = torch.cat([x, system.initial_states(batch - 1, torch.Generator().manual_seed(seed))], dim=0)
    else:
        x = torch.as_tensor(x0, dtype=torch.float64)
        if x.dim() == 2:
            x = x.unsqueeze(0)
    if x.shape[1:] != (system.q, 3):
        raise ValueError(f"x0 must be (B, {system.q}, 3), got {tuple(x.shape)}")
    ctrl = controller if controller is not None else (lambda z: system.nominal_control(z))
    states, us = [x], []
    with torch.no_grad():
        for _ in range(T):
            u = torch.as_tensor(ctrl(x), dtype=torch.float64)
            if u.shape != x.shape:
                raise ValueError(f"controller must return (B, {system.q}, 3), got {tuple(u.shape)}")
            u = torch.clamp(u, -system.cfg.u_max, system.cfg.u_max)
            x = system.step(x, None, u)
            states.append(x)
            us.append(u)
    return RobotRollout(states=torch.stack(states, 1).numpy(), u=torch.stack(us, 1).numpy(), dt=system.dt)


@dataclass
class RobotMetrics:
    """Per-run metrics, each a (B,) array.

    mean_speed [m/s]: mean over robots and steps of ||p(k+1) - p(k)|| / dt;
    mean_speed_episode [m/s]: the same over the first ``cfg.n_steps`` steps only (600 steps,
    30 s: the paper's episode, over which its Table 3 speeds are taken; a longer rollout
    mostly adds time parked at the goal, which mean_speed averages in);
    min_obstacle_distance [m]: min over robots, obstacles, times of centre distance
    minus radius (< 0: inside an obstacle); min_inter_agent_distance [m]: min centre
    distance between two robots; formation_error [m]: mean over time and followers
    of ||p_k - (p_0 + o_k)||; final_formation_error [m]: the same at the last step;
    leader_final_distance [m]: ||p_0(T) - p*||; leader_reached: that distance <=
    tolerance; reach_step: first step from which the leader stays within the
    tolerance (-1 if never)."""

    mean_speed: np.ndarray
    mean_speed_episode: np.ndarray
    min_obstacle_distance: np.ndarray
    min_inter_agent_distance: np.ndarray
    formation_error: np.ndarray
    final_formation_error: np.ndarray
    leader_final_distance: np.ndarray
    leader_reached: np.ndarray
    reach_step: np.ndarray

    def summary(self) -> Dict[str, float]:
        """Means over runs (and the std where B > 1), plus the fraction of runs that reached."""
        out: Dict[str, float] = {}
        for name in ("mean_speed", "mean_speed_episode", "min_obstacle_distance", "min_inter_agent_distance", "formation_error",
                     "final_formation_error", "leader_final_distance"):
            a = getattr(self, name)
            out[name] = float(np.mean(a))
            out[name + "_std"] = float(np.std(a))
        out["leader_reached_frac"] = float(np.mean(self.leader_reached))
        return out


def robot_metrics(system: RobotTeamSystem, r: RobotRollout, tolerance: Optional[float] = None) -> RobotMetrics:
    """Metrics of rollout ``r``; ``tolerance`` [m] defaults to ``cfg.goal_tolerance``."""
    tol = float(system.cfg.goal_tolerance if tolerance is None else tolerance)
    p = r.positions
    speed = np.linalg.norm(np.diff(p, axis=1), axis=-1) / r.dt          # (B, T, q)
    cen, rad = system.obstacle_centres, system.obstacle_radii
    if rad.size:
        od = np.linalg.norm(p[..., None, :] - cen, axis=-1) - rad        # (B, T+1, q, n_obs)
        min_obs = od.reshape(r.batch, -1).min(axis=1)
    else:
        min_obs = np.full(r.batch, np.inf)
    diff = p[:, :, :, None, :] - p[:, :, None, :, :]
    dd = np.linalg.norm(diff, axis=-1)
    q = system.q
    dd[:, :, np.arange(q), np.arange(q)] = np.inf
    min_ag = dd.reshape(r.batch, -1).min(axis=1)
    off = np.asarray(system.cfg.formation_offsets, dtype=np.float64)   # (q-1, 2)
    ferr = np.linalg.norm(p[:, :, 1:] - (p[:, :, :1] + off), axis=-1)  # (B, T+1, q-1)
    lead = np.linalg.norm(p[:, :, 0] - np.asarray(system.cfg.target), axis=-1)  # (B, T+1)
    inside = lead <= tol
    # first step after which the leader never leaves the tolerance disc
    outside_after = np.flip(np.cumsum(np.flip(~inside, axis=1), axis=1), axis=1)  # count of later exits
    reach = np.where(inside[:, -1], np.argmax(outside_after == 0, axis=1), -1)
    ep = max(1, min(int(system.cfg.n_steps), speed.shape[1]))
    return RobotMetrics(mean_speed=speed.mean(axis=(1, 2)), mean_speed_episode=speed[:, :ep].mean(axis=(1, 2)),
                        min_obstacle_distance=min_obs,
                        min_inter_agent_distance=min_ag, formation_error=ferr.mean(axis=(1, 2)),
                        final_formation_error=ferr[:, -1].mean(axis=1), leader_final_distance=lead[:, -1],
                        leader_reached=inside[:, -1], reach_step=reach)


def plot_robots(system: RobotTeamSystem, r: RobotRollout, path, run: int = 0, title: str = "",
                formation_every: int = 150) -> Path:
    """PNG of run ``run``: each robot's path, the obstacles, the target, and the
    formation (leader -> followers) every ``formation_every`` steps and at the end."""
    if not (0 <= run < r.batch):
        raise IndexError(f"run {run} out of range 0..{r.batch - 1}")
    p = r.positions[run]
    fig, ax = plt.subplots(figsize=(10, 4))
    for c, rad in zip(system.obstacle_centres, system.obstacle_radii):
        ax.add_patch(plt.Circle(c, rad, color="0.6", alpha=0.6, zorder=1))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i in range(system.q):
        lab = "leader" if i == 0 else f"follower {i}"
        ax.plot(p[:, i, 0], p[:, i, 1], color=colours[i % len(colours)], lw=1.2, label=lab, zorder=2)
        ax.plot(p[0, i, 0], p[0, i, 1], "o", color=colours[i % len(colours)], ms=4, zorder=3)
    steps = sorted(set(list(range(0, p.shape[0], max(1, formation_every))) + [p.shape[0] - 1]))
    for k in steps:
        for i in range(1, system.q):
            ax.plot([p[k, 0, 0], p[k, i, 0]], [p[k, 0, 1], p[k, i, 1]], color="k", lw=0.5, alpha=0.5, zorder=2)
    t = system.cfg.target
    ax.plot(t[0], t[1], "*", color="k", ms=12, label="target", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"robot team, {r.n_steps} steps of {r.dt} s")
    ax.legend(loc="upper left", fontsize=7, ncol=5)
    ax.grid(alpha=0.3)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
