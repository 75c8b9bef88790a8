"""Nominal controller of the robot team: artificial potential fields -> wheel speeds.

Desired world velocity of robot i (paper, "Simulation Settings"; gains in
:class:`~corwa_crown.scenarios.robots.system.APFGains`):

    v_i = k_target (p* - p_i)                         leader (i = 0)
        = k_form (p_0 + o_i - p_i)                     follower i (o_i its offset)
        + sum_obstacles k_obs (1/d - 1/d_obs) / d^2 n       if d < d_obs   (d: distance to the rim)
        + sum_slots     k_agent (1/d - 1/d_agent) / d^2 n   if d < d_agent (d: centre distance)
        + sum_slots     k_cpl (eps_cpl - d) n                if d < eps_cpl (spring coupling)

n the unit vector pointing away from the obstacle / neighbour; only present
slots (mask 1) contribute.  The translational part is clipped to v_max, the
heading is regulated by omega = -k_heading wrap(theta), the known interaction
drift f_i is subtracted (so the commanded wheels produce v_i overall), and the
twist is mapped to wheel speeds u = R_w^{-1} J^T R(theta)^T v, scaled down
uniformly (direction kept) so that |u_k| <= u_max.

:func:`fit_apf_policy` trains a bounded neural policy to imitate it on states the
nominal closed loop visits (the paper's "imitation learning of a potential
controller"); :func:`fit_apf_team` does so for every robot with DAgger-style
data aggregation.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import torch

from .system import RobotTeamSystem, interaction_drift, wheels_from_body

Controller = Callable[[torch.Tensor], torch.Tensor]
"""x (B, q, 3) -> wheel speeds u (B, q, 3) [rad/s]."""


def _away(diff: torch.Tensor, floor: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """(unit vector along diff, its length) for diff (..., 2); zero vector at zero length."""
    dist = torch.sqrt(torch.sum(diff * diff, dim=-1, keepdim=True))
    return diff / torch.clamp(dist, min=floor), dist


def apf_velocity(system: RobotTeamSystem, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Desired world twist (N, 3) [m/s, m/s, rad/s] of robot i for x (N, 3), w (N, obs_dim(i))."""
    c, gk = system.cfg, system.cfg.nominal
    slots, mask, lead = system.split_obs(i, w)
    p = x[:, :2]
    if i == 0:
        goal = torch.as_tensor(c.target, dtype=x.dtype, device=x.device)
        v = gk.k_target * (goal - p)
    else:
        off = torch.as_tensor(c.formation_offsets[i - 1], dtype=x.dtype, device=x.device)
        v = gk.k_form * (lead + off - p)
    # obstacles: Khatib-type repulsion inside d_obs of the rim
    if system.obstacle_radii.size:
        cen = torch.as_tensor(system.obstacle_centres, dtype=x.dtype, device=x.device)
        rad = torch.as_tensor(system.obstacle_radii, dtype=x.dtype, device=x.device)
        n, dc = _away(p.unsqueeze(1) - cen, 1e-9)
        d = dc.squeeze(-1) - rad
        de = torch.clamp(d, min=gk.d_floor)
        mag = torch.where(d < gk.d_obs, gk.k_obs * (1.0 / de - 1.0 / gk.d_obs) / de ** 2, torch.zeros_like(d))
        v = v + torch.sum(mag.unsqueeze(-1) * n, dim=1)
    # neighbours in the slots: short-range repulsion and spring coupling
    if system.n_slots:
        n, dist = _away(p.unsqueeze(1) - slots[:, :, :2], 1e-9)
        dist = dist.squeeze(-1)
        de = torch.clamp(dist, min=gk.d_floor)
        rep = torch.where(dist < gk.d_agent, gk.k_agent * (1.0 / de - 1.0 / gk.d_agent) / de ** 2,
                          torch.zeros_like(dist))
        spring = torch.where(dist < gk.eps_cpl, gk.k_cpl * (gk.eps_cpl - dist), torch.zeros_like(dist))
        v = v + torch.sum((mask * (rep + spring)).unsqueeze(-1) * n, dim=1)
    speed = torch.sqrt(torch.sum(v * v, dim=1, keepdim=True))
    v = v * torch.clamp(c.v_max / torch.clamp(speed, min=1e-12), max=1.0)
    theta = torch.atan2(torch.sin(x[:, 2]), torch.cos(x[:, 2]))
    omega = -gk.k_heading * theta
    if gk.compensate_drift:
        v = v - interaction_drift(p, slots[:, :, :2], mask, c.interaction_gain, c.interaction_eps)
    return torch.cat([v, omega.unsqueeze(1)], dim=1)


def wheel_speeds(system: RobotTeamSystem, theta: torch.Tensor, twist: torch.Tensor) -> torch.Tensor:
    """Wheel speeds (N, 3) [rad/s] producing world twist (N, 3) at heading theta (N,),
    scaled down uniformly so that max_k |u_k| <= u_max (the direction is kept)."""
    c, s = torch.cos(theta), torch.sin(theta)
    # R(theta)^T: world -> body
    bx = c * twist[:, 0] + s * twist[:, 1]
    by = -s * twist[:, 0] + c * twist[:, 1]
    body = torch.stack([bx, by, twist[:, 2]], dim=1)
    W = torch.as_tensor(wheels_from_body(system.cfg.wheel_radius, system.cfg.wheel_distance),
                        dtype=twist.dtype, device=twist.device)
    u = body @ W.T
    peak = torch.amax(torch.abs(u), dim=1, keepdim=True)
    u = u * torch.clamp(system.cfg.u_max / torch.clamp(peak, min=1e-12), max=1.0)
    return torch.clamp(u, -system.cfg.u_max, system.cfg.u_max)


def apf_local(system: RobotTeamSystem, i: int, y: torch.Tensor) -> torch.Tensor:
    """Nominal wheel speeds (N, 3) of robot i from y = (x_i, w_i) (N, 3 + obs_dim(i))."""
    if y.dim() != 2 or y.shape[1] != 3 + system.obs_dim(i):
        raise ValueError(f"y must be (N, {3 + system.obs_dim(i)}) for robot {i}, got {tuple(y.shape)}")
    x, w = y[:, :3], y[:, 3:]
    return wheel_speeds(system, x[:, 2], apf_velocity(system, i, x, w))


def apf_controller(system: RobotTeamSystem) -> Controller:
    """The APF law for the whole team as a controller x (B, q, 3) -> u (B, q, 3)."""
    return lambda x: system.nominal_control(x)


def policies_controller(system: RobotTeamSystem, policies: Sequence[torch.nn.Module]) -> Controller:
    """Per-robot policies pi_i(y_i) (float32 nets) as a team controller."""
    if len(policies) != system.q:
        raise ValueError(f"need {system.q} policies, got {len(policies)}")

    core = getattr(policies[0], "core", None)
    shared = core is not None and all(getattr(p, "core", None) is core and getattr(p, "system", None) is system
                                      for p in policies) and [p.i for p in policies] == list(range(system.q))

    def ctrl(x: torch.Tensor) -> torch.Tensor:
        ws = system.observations(x)
        if shared:   # one core call for the whole team (policy.team_wheels: the same function)
            from .policy import team_wheels
            return team_wheels(policies, x, ws)
        us = []
        for i, pol in enumerate(policies):
            y = torch.cat([x[:, i], ws[i]], dim=1)
            dt = next(pol.parameters()).dtype
            us.append(pol(y.to(dt)).to(x.dtype))
        return torch.stack(us, dim=1)
    return ctrl


def visited_states(system: RobotTeamSystem, controller: Optional[Controller] = None, n_runs: int = 16,
                   noise: float = 0.3, stride: int = 5, seed: int = 0) -> torch.Tensor:
    """Joint states (N, q, 3) the closed loop under ``controller`` (default: APF) visits
    from random initial states, every ``stride`` steps, with Gaussian noise ``noise`` [m]
    on every position and 0.2 rad on every heading (so imitation also sees states just
    off the path)."""
    ctrl = controller if controller is not None else (lambda z: system.nominal_control(z))
    g = torch.Generator().manual_seed(seed)
    x = system.initial_states(n_runs, g)
    out = []
    with torch.no_grad():
        for k in range(system.cfg.n_steps):
            if k % stride == 0:
                xn = x.clone()
                xn[..., :2] += noise * torch.randn(xn[..., :2].shape, generator=g, dtype=x.dtype)
                xn[..., 2] += 0.2 * torch.randn(xn[..., 2].shape, generator=g, dtype=x.dtype)
                out.append(xn)
            x = system.step(x, None, ctrl(x))
    return torch.cat(out, dim=0)


def local_inputs(system: RobotTeamSystem, i: int, x: torch.Tensor) -> torch.Tensor:
    """y = (x_i, w_i) (N, 3 + obs_dim(i)) of robot i at joint states x (N, q, 3)."""
    return torch.cat([x[:, i], system.observations(x)[i]], dim=1)


def visited_observations(system: RobotTeamSystem, i: int, n_runs: int = 16, noise: float = 0.3,
                         stride: int = 5, seed: int = 0) -> torch.Tensor:
    """y = (x_i, w_i) on states the APF closed loop visits (see :func:`visited_states`)."""
    return local_inputs(system, i, visited_states(system, None, n_runs, noise, stride, seed))


def fit_apf_policy(system: RobotTeamSystem, i: int, hidden: Sequence[int] = (128, 128), act: str = "tanh",
                   steps: int = 4000, batch: int = 512, lr: float = 5e-3, n_runs: int = 16, seed: int = 0,
                   data: Optional[torch.Tensor] = None):
    """A :class:`~corwa_crown.nets.policy.BoundedPolicy` for robot i imitating the APF law.

    Inputs are drawn from :func:`visited_observations` (or ``data`` (N, 3 + obs_dim)),
    normalised by the range of that pool.  Returns (policy, mse [(rad/s)^2] on the pool).

    Layering: this is the one place in systems/ that uses nets/ (imitation belongs
    to train/ in the design notes; it lives here because the issue asked for it
    next to the law), hence the import inside the function."""
    from ...nets.policy import BoundedPolicy, imitate
    pool = (visited_observations(system, i, n_runs=n_runs, seed=seed) if data is None else data).to(torch.float32)
    lo, hi = pool.amin(0).numpy(), pool.amax(0).numpy()
    centre, scale = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1e-3)
    ub = system.control_box(i)
    pol = BoundedPolicy(pool.shape[1], ub.lo, ub.hi, prior=None, hidden=hidden, act=act, bound="clamp",
                        centre=centre, scale=scale, net_scale=1.0)
    g = torch.Generator().manual_seed(seed)
    target = lambda y: apf_local(system, i, y.to(torch.float64)).to(torch.float32)  # noqa: E731
    sampler = lambda n: pool[torch.randint(0, pool.shape[0], (n,), generator=g)]  # noqa: E731
    imitate(pol, target, sampler, steps=steps, batch=batch, lr=lr, seed=seed)
    with torch.no_grad():
        mse = float(torch.mean((pol(pool) - target(pool)) ** 2))
    return pol, mse


def fit_apf_team(system: RobotTeamSystem, rounds: int = 3, n_runs: int = 16, seed: int = 0, **fit_kwargs):
    """Policies for every robot imitating the APF law, with DAgger-style data aggregation.

    Round 1 imitates on APF-visited states; each further round rolls the current
    policies out, labels the states they visit with the APF law and refits on all
    data so far (behaviour cloning alone drifts into states the APF never visits).
    Returns (policies, mses) with each robot's final MSE [(rad/s)^2] on its pool."""
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    xs = visited_states(system, None, n_runs=n_runs, seed=seed)
    pols, mses = [], []
    for r in range(rounds):
        if r:
            xs = torch.cat([xs, visited_states(system, policies_controller(system, pols), n_runs=n_runs,
                                               seed=seed + r)], dim=0)
        fitted = [fit_apf_policy(system, i, data=local_inputs(system, i, xs), seed=seed, **fit_kwargs)
                  for i in range(system.q)]
        pols, mses = [p for p, _ in fitted], [m for _, m in fitted]
    return pols, mses
