"""The robot team's continuous-time plant under sampled-data control (issue #6).

:class:`RobotTeamSystem` steps the paper's forward-Euler model.  The physical plant
is continuous: xdot_i = f_i(xbar_i) + clip_v(g_i(theta_i) u_i), with the wheel
speeds u_i computed at the sample instants kT and *held* over [kT, (k+1)T] (zero-
order hold).  Under the hold the heading keeps turning, so the world-frame twist
R(theta(s)) B u rotates during the period, and the neighbours keep moving, so f_i
changes; Euler ignores both.  :class:`SampledRobotTeam` integrates that plant
instead (classical RK4, ``substeps`` per period), so that simulations and tests
can run the certified policy on the plant the sampled-data certificate is about
(:func:`corwa_crown.scenarios.robots.margins.sampled_data_bound`).

Modelling assumption (stated because the continuous plant needs one): the Top-(M-1)
neighbour *selection* and its masks are sensed at kT and held over the period,
like the control; the interaction term f_i then acts continuously with the held
neighbours' current positions.  (The certificate's k = K barrier query covers any
selection anyway, because every f_i(s) lies in the same box D_K.)

RK4 is a numerical integrator, not the exact flow; with the default 20 substeps its
error over one period is below 1e-12 m for this plant (a test compares 20 and 80
substeps), far below every margin it is used against.
"""
from __future__ import annotations

from typing import Optional

import torch

from ...systems.neighbourhood import gather_slots
from .system import RobotTeamConfig, RobotTeamSystem, clip_speed, interaction_drift, wheels_for_twist


class SampledRobotTeam(RobotTeamSystem):
    """Same team, same configuration; :meth:`step` integrates the continuous plant
    over one period with the wheel speeds and the neighbour selection held."""

    def __init__(self, cfg: RobotTeamConfig | None = None, substeps: int = 20) -> None:
        super().__init__(cfg)
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.substeps = int(substeps)

    def rhs(self, x: torch.Tensor, u: torch.Tensor, nbh, mask: torch.Tensor) -> torch.Tensor:
        """xdot (B, q, 3) at joint state x (B, q, 3) for held wheel speeds u and held
        neighbour selection ``nbh`` (its slot mask ``mask`` (B, q, K))."""
        slots = gather_slots(x, nbh, self.cfg.pad_state)
        fxy = interaction_drift(x[..., :2], slots[..., :2], mask, self.cfg.interaction_gain,
                                self.cfg.interaction_eps)
        fx = torch.cat([fxy, torch.zeros_like(x[..., 2:3])], dim=-1)
        return fx + clip_speed(self.wheel_velocity(x, u), self.cfg.v_max)

    def step(self, x: torch.Tensor, e: Optional[torch.Tensor] = None, u: Optional[torch.Tensor] = None
             ) -> torch.Tensor:
        """x((k+1)T) (B, q, 3) from x(kT) (B, q, 3) and held wheel speeds u (B, q, 3) [rad/s]."""
        u = self.saturated_wheels(x, u)
        nbh = self.neighbourhood(x)
        mask = nbh.slot_mask(x.dtype)
        h = self.dt / self.substeps
        y = x
        for _ in range(self.substeps):
            k1 = self.rhs(y, u, nbh, mask)
            k2 = self.rhs(y + 0.5 * h * k1, u, nbh, mask)
            k3 = self.rhs(y + 0.5 * h * k2, u, nbh, mask)
            k4 = self.rhs(y + h * k3, u, nbh, mask)
            y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return y


def period_mean_deviation(plant: SampledRobotTeam, x: torch.Tensor, twist: torch.Tensor) -> torch.Tensor:
    """(B, q, 2): the period-mean position velocity of the continuous plant from x (B, q, 3)
    with the wheels held at the speeds for ``twist``, minus the sampled twist's (v_x, v_y):
    the drift's mean plus the rotation error the sampled-data bound eta covers [m/s]."""
    x1 = plant.step(x, None, wheels_for_twist(plant, x, twist))
    return (x1[..., :2] - x[..., :2]) / plant.dt - twist[..., :2]
