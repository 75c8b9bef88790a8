"""A PNG of closed-loop states over time, one panel per state coordinate (matplotlib, Agg)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np


def plot_states(run, path, labels: Optional[Sequence[str]] = None, title: str = "", max_runs: int = 20) -> Path:
    """Agents' states of ``run`` (a ClosedLoopRun) over time; returns the PNG path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = run.x[:max_runs]
    n = x.shape[-1]
    t = np.arange(x.shape[1]) * run.dt
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n), sharex=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k in range(n):
        ax = axes[k, 0]
        for i in range(x.shape[2]):
            for b in range(x.shape[0]):
                ax.plot(t, x[b, :, i, k], color=colours[i % len(colours)], lw=0.8, alpha=0.6,
                        label=f"agent {i + 1}" if b == 0 else None)
        ax.set_ylabel(labels[k] if labels and k < len(labels) else f"x[{k}]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
