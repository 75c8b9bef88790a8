"""PNG plots of platoon rollouts and of learned certificates (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import matplotlib

matplotlib.use("Agg")  # files only, no display (headless CI / servers)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from .rollout import RolloutResult  # noqa: E402


def _check_values(name: str, a: Optional[np.ndarray], shape: tuple) -> Optional[np.ndarray]:
    if a is None:
        return None
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape} (T+1, q), got {a.shape}")
    return a


def plot_rollout(result: RolloutResult, system, path, V: Optional[np.ndarray] = None,
                 h: Optional[np.ndarray] = None, run: int = 0, title: str = "") -> Path:
    """Spacing and speed of every follower over time for run ``run`` (+ leader
    speed and the s_min / s* lines).  With V, h (T+1, q) (e.g. from
    :func:`rollout_values`), two more panels: V_p(t) per agent with their max and
    sum, and h_p(t) per agent with their min (safety needs every h_p >= 0)."""
    r = result.run(run)
    t = r.times
    x = r.states[0]
    q = r.q
    V = _check_values("V", V, (t.size, q))
    h = _check_values("h", h, (t.size, q))
    n_pan = 2 + (V is not None) + (h is not None)
    fig, axes = plt.subplots(n_pan, 1, figsize=(8, 2.4 * n_pan), sharex=True)
    c = system.cfg
    ax = axes[0]
    for i in range(q):
        ax.plot(t, x[:, i, 0], label=f"s_{i + 1}")
    ax.axhline(c.s_min, color="red", ls="--", lw=1, label="s_min")
    ax.axhline(c.s_star, color="gray", ls=":", lw=1, label="s*")
    ax.set_ylabel("spacing [m]")
    ax.legend(loc="upper right", fontsize=7, ncol=q + 2)
    ax = axes[1]
    ax.plot(t, r.v0[0], color="k", lw=1, label="v_0 (leader)")
    for i in range(q):
        ax.plot(t, x[:, i, 1], label=f"v_{i + 1}")
    ax.set_ylabel("speed [m/s]")
    ax.legend(loc="upper right", fontsize=7, ncol=q + 1)
    k = 2
    if V is not None:
        ax = axes[k]
        for i in range(q):
            ax.plot(t, V[:, i], lw=1, label=f"V_{i + 1}")
        ax.plot(t, V.max(axis=1), "k--", lw=1, label="max")
        ax.plot(t, V.sum(axis=1), "k:", lw=1, label="sum")
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_ylabel("V_p(t)")
        ax.legend(loc="upper right", fontsize=7, ncol=q + 2)
        k += 1
    if h is not None:
        ax = axes[k]
        for i in range(q):
            ax.plot(t, h[:, i], lw=1, label=f"h_{i + 1}")
        ax.plot(t, h.min(axis=1), "k--", lw=1, label="min")
        ax.axhline(0.0, color="red", lw=0.8)
        ax.set_ylabel("h_p(t)")
        ax.legend(loc="upper right", fontsize=7, ncol=q + 1)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_contours(nets, system, agent: int, path, n_grid: int = 81, levels: int = 20,
                  pred_speed: Optional[float] = None, V_levels: Optional[Sequence[float]] = None) -> Path:
    """Contours of V_agent(s, v) (one panel per Lyapunov component) and
    h_agent(s, v, v_pred) over the agent's
    operating box, with the predecessor speed fixed at its equilibrium v*
    (or ``pred_speed``).  Marks the unsafe strip s < s_min, the initial and goal
    boxes, the zero level of h and (optionally) V level sets ``V_levels``."""
    if not (0 <= agent < system.q):
        raise IndexError(f"agent {agent} out of range 0..{system.q - 1}")
    c = system.cfg
    op = system.operating_box(agent)
    s = np.linspace(op.lo[0], op.hi[0], n_grid)
    v = np.linspace(op.lo[1], op.hi[1], n_grid)
    S, Vg = np.meshgrid(s, v)
    vp = float(c.v_star if pred_speed is None else pred_speed)
    try:
        dtype = next(nets.parameters()).dtype
    except StopIteration:
        dtype = torch.float32
    xs = torch.as_tensor(np.stack([S.ravel(), Vg.ravel()], axis=1), dtype=dtype)
    y = torch.cat([xs, torch.full((xs.shape[0], 1), vp, dtype=dtype)], dim=1)
    with torch.no_grad():
        Vall = nets.V_value(agent, xs, y[:, 2:]).double().numpy()      # (N, m)
        hv = nets.h[agent](y).double().numpy().reshape(S.shape)
    m = Vall.shape[1]
    Vs = [Vall[:, k].reshape(S.shape) for k in range(m)]
    tail = f", v_pred={vp:g}" if nets.V_on_neighbourhood else ""
    vnames = [f"V_{agent + 1}(s, v){tail}"] if m == 1 else \
        [f"V_{agent + 1},{k + 1}(s, v){tail} (component {k + 1})" for k in range(m)]
    fig, axes = plt.subplots(1, m + 1, figsize=(5.5 * (m + 1), 4.2))
    panels = list(zip(axes[:m], Vs, vnames)) + [(axes[m], hv, f"h_{agent + 1}(s, v, v_pred={vp:g})")]
    for ax, Z, name in panels:
        cs = ax.contourf(S, Vg, Z, levels=levels, cmap="viridis")
        fig.colorbar(cs, ax=ax)
        ax.axvspan(op.lo[0], c.s_min, color="red", alpha=0.15, label="unsafe s < s_min")
        boxes = ((system.initial_box(agent), "white", "initial"), (system.goal_box(agent), "orange", "goal"))
        for box, col, lab in boxes:
            ax.add_patch(plt.Rectangle((box.lo[0], box.lo[1]), box.width[0], box.width[1], fill=False,
                                       ec=col, lw=1.2, ls="--", label=lab))
        ax.plot([c.s_star], [c.v_star], "r*", ms=8, label="(s*, v*)")
        ax.set_xlabel("spacing s [m]")
        ax.set_ylabel("speed v [m/s]")
        ax.set_title(name, fontsize=9)
    if np.nanmin(hv) < 0.0 < np.nanmax(hv):
        axes[m].contour(S, Vg, hv, levels=[0.0], colors="red", linewidths=1.5)
    if V_levels:
        # one level per component (agent-major, as the certificate's b or c)
        lv = np.asarray([float(a) for a in V_levels]).reshape(-1)
        for k in range(m):
            vals = sorted(lv[k::m]) if lv.size == m else sorted(lv)
            axes[k].contour(S, Vg, Vs[k], levels=vals, colors="white", linewidths=1.0)
    axes[0].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, format="png", dpi=110)
    plt.close(fig)
    return p
