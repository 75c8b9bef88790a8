"""The training loss: sigma_ctrl L_ctrl + sigma_clf L_DL-VCLF + sigma_cbf L_DL-VCBF.

Every certificate condition is a module whose outputs y (N, k) must be > 0
(corwa_crown.certificate.conditions; built with live=True so gradients reach
Lambda, Upsilon and delta).  Its hinge term is

    H(c, z) = mean_n sum_k relu(m_c - y_k(z_n)) / s_c

with the kind's margin m_c (the paper's slacks eps_1..eps_5) and scale s_c.
The Lie-derivative terms of the paper are these one-step differences
(h(x+) - h(x), V(x+) - V(x)), exactly the quantities that are verified.
L_DL-VCLF averages H over the Lyapunov-side kinds (lyapunov, init_level, goal,
domain), L_DL-VCBF over the barrier kinds; L_ctrl keeps pi_i close to the
nominal law (mean squared difference / u_max^2).
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Tuple

import torch

from ..certificate.conditions import Condition
from .config import FAMILY, LossConfig


def hinge(y: torch.Tensor, margin: float, scale: float = 1.0) -> torch.Tensor:
    """mean_n sum_k relu(margin - y[n, k]) / scale for y (N, k); 0 for N = 0."""
    if y.shape[0] == 0:
        return y.sum() * 0.0
    return torch.relu(margin - y).sum(dim=1).mean() / scale


def condition_loss(cond: Condition, z: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Hinge term of one condition on inputs z (N, n_in)."""
    return hinge(cond(z), cfg.margin(cond.kind), cfg.scale(cond.kind))


def ctrl_loss(system, nets, samples: Mapping[int, torch.Tensor]) -> torch.Tensor:
    """mean_i mean_n |pi_i(y) - nominal_i(y)|^2 / u_range_i^2 on local samples
    y (N, n + obs) per agent i (u_range: half-width of the control box)."""
    terms = []
    for i, y in samples.items():
        ub = system.control_box(i)
        half = float(max(0.5 * (ub.hi - ub.lo).max(), 1e-9))
        with torch.no_grad():
            target = system.nominal_local(i, y)
        terms.append(torch.mean((nets.pi[i](y) - target) ** 2) / half ** 2)
    if not terms:
        return torch.zeros(())
    return torch.stack(terms).mean()


def total_loss(conditions: List[Condition], batches: Mapping[str, torch.Tensor], cfg: LossConfig,
               cex_batches: Optional[Mapping[str, torch.Tensor]] = None, system=None, nets=None,
               ctrl_samples: Optional[Mapping[int, torch.Tensor]] = None) -> Tuple[torch.Tensor, Dict[str, float]]:
    """The full loss and its parts (as floats: ctrl, clf, cbf, total).

    batches / cex_batches: condition name -> inputs (N, n_in); conditions absent
    from ``batches`` are skipped (e.g. those of frozen agents)."""
    fam: Dict[str, List[torch.Tensor]] = {"clf": [], "cbf": []}
    for c in conditions:
        if c.name not in batches:
            continue
        term = condition_loss(c, batches[c.name], cfg)
        if cex_batches is not None and cex_batches.get(c.name) is not None and cfg.cex_weight > 0:
            term = term + cfg.cex_weight * condition_loss(c, cex_batches[c.name], cfg)
        fam[FAMILY[c.kind]].append(term)
    zero = torch.zeros(())
    clf = torch.stack(fam["clf"]).mean() if fam["clf"] else zero
    cbf = torch.stack(fam["cbf"]).mean() if fam["cbf"] else zero
    ctrl = ctrl_loss(system, nets, ctrl_samples) if (ctrl_samples and cfg.sigma_ctrl > 0) else zero
    loss = cfg.sigma_ctrl * ctrl + cfg.sigma_clf * clf + cfg.sigma_cbf * cbf
    return loss, {k: float(v.detach()) for k, v in (("ctrl", ctrl), ("clf", clf), ("cbf", cbf), ("total", loss))}
