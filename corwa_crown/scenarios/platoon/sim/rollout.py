"""Batched closed-loop rollouts of the platoon under its true dynamics (``system.step``).

Shapes: B runs, q followers, T steps.  A controller maps (x (B, q, 2), v0 (B,)) to
accelerations u (B, q) in m/s^2; ``rollout`` applies ``system.step`` (which
saturates u to [-u_max, u_max]) T times with the leader speeds drawn from a
leader profile.  States are kept in float64 so metrics over 2000 steps are not
dominated by float32 rounding; neural controllers are evaluated in their own
dtype (float32) and their outputs cast back.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, Optional

import numpy as np
import torch

Controller = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(x (B, q, 2) float64, v0 (B,) float64) -> u (B, q) accelerations [m/s^2]."""


@dataclass
class RolloutResult:
    """One batch of closed-loop trajectories (all float64 numpy).

    states: (B, T+1, q, 2) follower states (s [m], v [m/s]) at t = k*dt, k = 0..T.
    v0:     (B, T+1) leader speed [m/s] at the same times.
    u:      (B, T, q) accelerations actually applied at steps k = 0..T-1 (after
            saturation to [-u_max, u_max]).
    dt:     sampling period [s].
    info:   system facts needed by metrics/plots (s_min, v_star, s_star, u_max, boxes).
    """

    states: np.ndarray
    v0: np.ndarray
    u: np.ndarray
    dt: float
    info: Dict[str, object] = field(default_factory=dict)

    @property
    def batch(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[1])

    @property
    def q(self) -> int:
        return int(self.states.shape[2])

    @property
    def times(self) -> np.ndarray:
        """(T+1,) seconds."""
        return np.arange(self.n_steps + 1) * self.dt

    def run(self, b: int) -> "RolloutResult":
        """The single run b as a batch of one."""
        if not (0 <= b < self.batch):
            raise IndexError(f"run {b} out of range 0..{self.batch - 1}")
        return RolloutResult(self.states[b:b + 1], self.v0[b:b + 1], self.u[b:b + 1], self.dt, dict(self.info))


def system_info(system) -> Dict[str, object]:
    """Plain-number facts about a PlatoonSystem (JSON-able)."""
    c = system.cfg
    return {"q": int(system.q), "dt": float(system.dt), "s_min": float(c.s_min), "s_star": float(c.s_star),
            "v_star": float(c.v_star), "u_max": float(c.u_max),
            "operating": {"s": list(c.operating.s), "v": list(c.operating.v)},
            "initial": {"s": list(c.initial.s), "v": list(c.initial.v)},
            "goal": {"s": list(c.goal.s), "v": list(c.goal.v)}}


def _as_x0(system, x0) -> torch.Tensor:
    x = torch.as_tensor(np.asarray(x0, dtype=np.float64) if not isinstance(x0, torch.Tensor) else x0)
    x = x.to(torch.float64)
    if x.dim() == 2:  # a single initial state (q, 2)
        x = x.unsqueeze(0)
    if x.dim() != 3 or x.shape[1:] != (system.q, 2):
        raise ValueError(f"x0 must be (B, {system.q}, 2) or ({system.q}, 2), got {tuple(x.shape)}")
    if not torch.all(torch.isfinite(x)):
        raise ValueError("x0 has non-finite entries")
    return x


def rollout(system, controller: Controller, leader, x0, n_steps: int = 2000, seed: int = 0,
            v0: Optional[np.ndarray] = None, threads: Optional[int] = 1) -> RolloutResult:
    """Simulate ``n_steps`` steps of the true platoon dynamics from x0 (B, q, 2).

    Leader speeds come from ``leader.speeds(n_steps, B, seed)`` unless ``v0``
    (B, n_steps+1) is given.  At step k: u_k = controller(x_k, v0_k), x_{k+1} =
    system.step(x_k, v0_k, u_k).  The controller sees states, never the future.

    ``threads``: torch intra-op threads during the loop (restored afterwards;
    None leaves them alone).  The per-step tensors are tiny (B x 16), so extra
    threads only add synchronisation: measured on the shared 2-core machine, 1000
    runs x 2000 steps of the nets policy took 3.2 s with 1 thread, 114 s with 2.
    """
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    x = _as_x0(system, x0)
    B, q = x.shape[0], system.q
    if v0 is None:
        v0 = leader.speeds(int(n_steps), B, seed)
    v0 = np.asarray(v0, dtype=np.float64)
    if v0.shape != (B, n_steps + 1):
        raise ValueError(f"leader speeds must be ({B}, {n_steps + 1}), got {v0.shape}")
    v0_t = torch.as_tensor(v0)
    states = torch.empty((B, n_steps + 1, q, 2), dtype=torch.float64)
    u_all = torch.empty((B, n_steps, q), dtype=torch.float64)
    states[:, 0] = x
    u_max = float(system.cfg.u_max)
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        _loop(system, controller, x, v0_t, states, u_all, u_max)
    finally:
        torch.set_num_threads(old_threads)
    return RolloutResult(states.numpy(), v0, u_all.numpy(), float(system.dt), system_info(system))


def _loop(system, controller: Controller, x: torch.Tensor, v0_t: torch.Tensor, states: torch.Tensor,
          u_all: torch.Tensor, u_max: float) -> None:
    """The time loop of :func:`rollout`; fills states (B, T+1, q, 2) and u_all (B, T, q) in place."""
    B, q = x.shape[0], system.q
    with torch.no_grad():
        for k in range(u_all.shape[1]):
            e = v0_t[:, k]
            u = torch.as_tensor(controller(x, e)).to(torch.float64)
            if u.dim() == 3:
                u = u[..., 0]
            if u.shape != (B, q):
                raise ValueError(f"controller returned shape {tuple(u.shape)}, expected ({B}, {q})")
            u = torch.clamp(u, -u_max, u_max)  # the same saturation system.step applies
            x = system.step(x, e, u)
            states[:, k + 1] = x
            u_all[:, k] = u


def sample_initial_states(system, n: int, seed: int = 0) -> torch.Tensor:
    """(n, q, 2) float64 states, each follower uniform in its initial box (seeded)."""
    g = torch.Generator().manual_seed(int(seed))
    return torch.stack([system.initial_box(i).sample(n, g, dtype=torch.float64) for i in range(system.q)], dim=1)


def nominal_controller(system) -> Controller:
    """The system's clipped linear follower law as a Controller."""

    def ctrl(x: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        return system.nominal_control(x, v0)[..., 0]

    return ctrl


def nets_controller(system, nets) -> Controller:
    """The learned decentralised policies pi_i of CertificateNets as a Controller.

    The nets run in their parameter dtype (float32 by default); the state is cast
    to it and the controls cast back to float64."""
    try:
        dtype = next(nets.parameters()).dtype
    except StopIteration:
        dtype = torch.float32

    def ctrl(x: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return nets.act(system, x.to(dtype), v0.to(dtype))[..., 0].to(torch.float64)

    return ctrl


def policies_controller(system, policies) -> Controller:
    """Per-agent policy modules pi_i(y_i), y_i = (x_i, w_i) (N, n + obs_dim) -> (N, m),
    as a Controller (e.g. the imitation-trained nominal of ``fit_nominal_policy``).
    Evaluated in the first policy's parameter dtype (float32 by default)."""
    if len(policies) != system.q:
        raise ValueError(f"need {system.q} policies (one per follower), got {len(policies)}")
    try:
        dtype = next(policies[0].parameters()).dtype
    except StopIteration:
        dtype = torch.float32

    def ctrl(x: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        xd = x.to(dtype)
        ws = system.observations(xd, v0.to(dtype).unsqueeze(1))
        with torch.no_grad():
            u = [policies[i](torch.cat([xd[:, i, :], ws[i]], dim=1))[:, 0] for i in range(system.q)]
        return torch.stack(u, dim=1).to(torch.float64)

    return ctrl


def rollout_values(system, nets, result: RolloutResult, run: int = 0) -> tuple:
    """(V (T+1, q), h (T+1, q)) numpy, the learned certificates along one run."""
    r = result.run(run)
    try:
        dtype = next(nets.parameters()).dtype
    except StopIteration:
        dtype = torch.float32
    x = torch.as_tensor(r.states[0]).to(dtype)
    e = torch.as_tensor(r.v0[0]).to(dtype)
    with torch.no_grad():
        V, h = nets.values(system, x, e)
    return V.double().numpy(), h.double().numpy()
