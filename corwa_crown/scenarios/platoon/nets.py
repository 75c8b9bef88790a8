"""Platoon certificate nets: the headway barrier prior, the linear follower law as
policy prior, and the nets config fields they need."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from ...nets.factory import CertificateNets, NetsConfig, build_nets


@dataclass
class PlatoonNetsConfig(NetsConfig):
    """NetsConfig plus the headway barrier prior's constants (HeadwayPrior)."""

    headway_tau: float = 1.0
    headway_margin: float = 0.5
    headway_unit: float = 10.0


class HeadwayPrior(nn.Module):
    """Platoon prior on y = (s, v, v_pred): (s - s_min - margin - tau relu(v - v_pred)) / unit.

    Negative on s <= s_min (for margin >= 0), positive with slack when the gap is
    large and the follower is not closing in.  unit rescales metres to O(1)."""

    def __init__(self, s_min: float, tau: float = 1.0, margin: float = 0.5, unit: float = 10.0) -> None:
        super().__init__()
        if tau < 0 or unit <= 0:
            raise ValueError(f"need tau >= 0 and unit > 0, got tau={tau}, unit={unit}")
        self.s_min, self.tau, self.margin, self.unit = float(s_min), float(tau), float(margin), float(unit)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        s, v, vp = y[:, 0:1], y[:, 1:2], y[:, 2:3]
        closing = torch.relu(v - vp)
        return (s - (self.s_min + self.margin) - self.tau * closing) * (1.0 / self.unit)

    def kink_coeff(self) -> float:
        """c >= 0 of :meth:`kink_form`."""
        return self.tau / self.unit

    def kink_form(self, y: torch.Tensor) -> tuple:
        """(base, t), each (N, 1), with forward(y) = base - kink_coeff() * relu(t) (the same
        function up to float rounding): base = (s - s_min - margin) / unit, t = v - v_pred.
        Lets a barrier condition split the concave kink -c relu(t) into min(0, -c t)
        (certificate.conditions.BarrierInvariance.enable_split)."""
        s, v, vp = y[:, 0:1], y[:, 1:2], y[:, 2:3]
        return (s - (self.s_min + self.margin)) * (1.0 / self.unit), v - vp



def build_platoon_nets(system, cfg: Optional[NetsConfig] = None) -> CertificateNets:
    """Platoon nets: headway barrier prior and the linear follower law as policy prior.
    A plain NetsConfig takes the headway prior's default constants."""
    cfg = cfg or PlatoonNetsConfig()
    if not isinstance(cfg, PlatoonNetsConfig):
        cfg = PlatoonNetsConfig(**dataclasses.asdict(cfg))
    c = system.cfg
    return build_nets(system, cfg,
                      barrier_prior=lambda i: HeadwayPrior(c.s_min, cfg.headway_tau, cfg.headway_margin,
                                                           cfg.headway_unit),
                      policy_prior=lambda i: type(system.nominal_law)(c.nominal.k_s, c.nominal.k_v, c.s_star,
                                                                       c.nominal.headway, c.v_star))
