"""The paper's Theorem 3 constants and margins for the robot certificate (issue #6).

:func:`robot_theorem3_margins` fills in every constant of
e^V = T (L_V L_x + L_Vdot) Mbar_x / 2 + L_V eps_hat (and e^h likewise) for a
:class:`~corwa_crown.scenarios.robots.certificate.RobotCertificate`, each tagged
"bound" or "estimate" (:class:`~corwa_crown.scenarios.robots.margins.Constant`):

* M_x (bound): sup ||xdot_i|| from the policy's clamps; the proof of Theorem 3
  needs Mbar_x = (sum over i and its K neighbours of M_x^2)^(1/2) where the
  statement writes M_x (an inconsistency of the paper); Mbar_x is used.
* L_x (bound): Lipschitz constant of xbar_i -> f_i + g_i(theta_i) u_i with u_i held
  over the period, from the interaction term's Jacobian (k / eps per neighbour)
  and the rotation (||(B u)_xy|| <= v_bar, the largest speed of the twist envelope).
* L_V, L_h (bounds): gradient bounds from the networks' weights (spectral norms;
  tanh and ReLU are 1-Lipschitz) on the Lyapunov box E_L and on X.
* L_Vdot, L_hdot (estimates): largest finite-difference ratio of Vdot, hdot along
  the certified closed loop over random pairs at distance ``radius`` (relative to
  the box).  V has the kink eps |e|_1 and h is an L-inf distance, so Vdot and hdot
  jump and the ratio grows like 1/radius: Assumption 1 (iii)-(iv) of the paper does
  not hold for these certificates and no finite constant exists.  Both radii's
  values are reported to show it.
* eps_hat (estimate): grid maximum of ||F - F~|| for a surrogate f~, g~ fitted to
  simulated transitions (:mod:`corwa_crown.train.surrogate`), on the bounding box of
  its training states.

These margins are reported, and subtracted from the decrease queries only when asked
(``margins="theorem3"`` in the demo); the default certificate covers the continuous
plant by the sound sampled-data bound instead (:mod:`.robots_margins`).
"""
from __future__ import annotations

import math
from typing import Dict

import numpy as np
import torch

from ...nets.lyapunov import LyapunovNet
from ...nets.mlp import MLP
from ...systems.base import Box
from .certificate import RobotCertificate
from .margins import Constant, Theorem3Margins, combine_theorem3
from .policy import twist_norm_bound
from .queries import prior_twist


def _spec(W: torch.Tensor) -> float:
    return float(torch.linalg.matrix_norm(W.detach().to(torch.float64), ord=2))


def mlp_lipschitz_bound(mlp: MLP) -> float:
    """Product of the Linear layers' spectral norms times the input normalisation's
    largest inverse scale: a sound L2 Lipschitz bound (tanh / ReLU are 1-Lipschitz)."""
    L = float(mlp.norm.inv_scale.abs().max())
    for layer in mlp.body:
        if isinstance(layer, torch.nn.Linear):
            L *= _spec(layer.weight)
    return L


def lyapunov_gradient_bound(V: LyapunovNet, box: Box) -> float:
    """Sound bound on ||grad V(x)||_2 over ``box`` (V's input units).

    z = (x - x*) inv_scale, |z|_2 <= rho on the box; phi(0) = 0 (bias-free), so
    |phi(z)| <= L_phi rho.  Square forms: ||grad |phi|^2|| <= 2 L_phi^2 rho,
    ||grad |R z|^2|| <= 2 ||R||^2 rho; abs forms: L_phi sqrt(F), ||R|| sqrt(rows);
    eps |z|_1: eps sqrt(n); the sum, times max inv_scale, bounds every component."""
    inv = V.norm.inv_scale.detach().to(torch.float64).numpy()
    c = V.norm.centre.detach().to(torch.float64).numpy()
    far = np.maximum(np.abs(box.lo - c), np.abs(box.hi - c)) * inv
    rho = float(np.linalg.norm(far))
    L_phi = 1.0
    for layer in V.phi.body:
        if isinstance(layer, torch.nn.Linear):
            L_phi *= _spec(layer.weight)
    F = int(V.phi.out_dim)
    R = _spec(V.R.weight)
    g = (2.0 * L_phi ** 2 * rho) if V.phi_form == "square" else L_phi * math.sqrt(F)
    g += (2.0 * R ** 2 * rho) if V.quad == "square" else R * math.sqrt(V.R.weight.shape[0])
    g += V.eps * math.sqrt(V.state_dim)
    return g * float(inv.max())


def _fd_ratio(fn, box: Box, n: int, radius: float, seed: int) -> float:
    """max |fn(a) - fn(b)| / |a - b| over n random a in box, b = a + radius * half-width * unit."""
    g = torch.Generator().manual_seed(seed)
    a = box.sample(n, g, torch.float64)
    step = torch.randn(a.shape, generator=g, dtype=torch.float64)
    step = step / torch.linalg.norm(step, dim=1, keepdim=True) * radius * torch.as_tensor(0.5 * box.width)
    b = a + step
    gap = torch.linalg.norm(b - a, dim=1)
    return float((torch.abs(fn(a) - fn(b)) / gap).max())


def _grad_dot(f, x: torch.Tensor, xdot: torch.Tensor) -> torch.Tensor:
    x = x.detach().requires_grad_(True)
    y = f(x).sum()
    (gr,) = torch.autograd.grad(y, x)
    return (gr * xdot).sum(dim=1)


def robot_theorem3_margins(cert: RobotCertificate, eps_hat: Constant, n: int = 4000,
                           radii=(1e-2, 1e-3), seed: int = 0) -> Theorem3Margins:
    """Every constant of Theorem 3 for ``cert`` (see the module docstring); eps_hat is
    passed in (from :func:`surrogate_eps_hat`, or a Constant of the caller's)."""
    c, sysm = cert.cfg, cert.system
    T, K = float(sysm.dt), int(cert.K)
    k, eps = float(sysm.cfg.interaction_gain), float(sysm.cfg.interaction_eps)
    vmax = twist_norm_bound(c.v_box, c.v_sum)   # the largest ||v|| of the policy's twist envelope
    Mx = math.sqrt((vmax + K * k) ** 2 + c.omega_max ** 2)
    Lf = k / eps   # ||d/dr (r / (|r| + eps))|| <= 1 / eps, at r = 0
    Lx = math.sqrt(vmax ** 2 + (K * Lf) ** 2 + K * Lf ** 2)
    E = Box(np.full(2, -c.e_box), np.full(2, c.e_box))
    X = cert.geom.X
    LV = lyapunov_gradient_bound(cert.V, E)
    Lh = 1.0 + (mlp_lipschitz_bound(cert.h.net) if cert.h.net is not None else 0.0)
    # closed loops the decrease queries are about: follower e' = v(e) + w; barrier p' = clamp(push + a) + d
    w = 2 * K * k + c.v_box   # drift, leader speed bound: the follower query's w box (sampled: + 2 eta)
    EW = Box(np.r_[E.lo, -w, -w], np.r_[E.hi, w, w])
    XAD = Box(np.r_[X.lo, -c.v_box, -c.v_box, -K * k, -K * k], np.r_[X.hi, c.v_box, c.v_box, K * k, K * k])

    def vdot(z: torch.Tensor) -> torch.Tensor:
        e, ww = z[:, :2], z[:, 2:]
        with torch.no_grad():
            v = prior_twist(cert.core, e.float(), 1.0, c.v_box, K).to(torch.float64)
        return _grad_dot(lambda x: cert.V(x.float()).to(torch.float64), e, v + ww)

    def hdot(z: torch.Tensor) -> torch.Tensor:
        p, a, d = z[:, :2], z[:, 2:4], z[:, 4:6]
        with torch.no_grad():
            v = cert.core.clamp(cert.core.push(p.float()).to(torch.float64) + a)   # the policy's envelope
        return _grad_dot(lambda x: cert.h(x.float()).to(torch.float64), p, v + d)

    LVd = {r: _fd_ratio(vdot, EW, n, r, seed) for r in radii}
    Lhd = {r: _fd_ratio(hdot, XAD, n, r, seed + 1) for r in radii}
    rmin = min(radii)
    fmt = lambda d: ", ".join(f"{v:.3g} at radius {r:g}" for r, v in sorted(d.items(), reverse=True))  # noqa: E731
    consts: Dict[str, Constant] = {
        "M_x": Constant(math.sqrt(K + 1) * Mx, "bound",
                        f"Mbar_x = sqrt(K + 1) M_x, M_x = sqrt((v_bar + K k)^2 + omega_max^2) = {Mx:.4g} m/s "
                        "from the policy clamps (the proof of Theorem 3 needs Mbar_x over i and its neighbours)"),
        "L_x": Constant(Lx, "bound", "sqrt(v_bar^2 + (K k/eps)^2 + K (k/eps)^2): Jacobian blocks of f_i + "
                                     "R(theta) B u in theta_i, p_i, p_j, u held over the period"),
        "L_V": Constant(LV, "bound", "gradient bound of V on E_L from its weights' spectral norms"),
        "L_h": Constant(Lh, "bound", "1 for the L-inf distance prior plus the h net's weight-norm product"),
        "L_Vdot": Constant(LVd[rmin], "estimate",
                           f"finite-difference maximum of Vdot = grad V . (v(e) + w) over E_L x W, {n} pairs: "
                           f"{fmt(LVd)}; grows with 1/radius (V has the kink eps |e|_1): no finite constant exists"),
        "L_hdot": Constant(Lhd[rmin], "estimate",
                           f"finite-difference maximum of hdot = grad h . (clamp(push + a) + d) over X x A x D, {n} "
                           f"pairs: {fmt(Lhd)}; grows with 1/radius (h is an L-inf distance): no finite constant "
                           "exists"),
        "eps_hat": eps_hat,
    }
    return combine_theorem3(T, consts)


def surrogate_eps_hat(system, i: int = 1, n_runs: int = 4, steps: int = 1500, hidden=(64, 64),
                      seed: int = 0) -> tuple:
    """Fit f~, g~ for robot i to simulated transitions and measure eps_hat on a grid over
    the bounding box of the training states (2 points per state / neighbour dimension,
    3 per wheel).  Returns (Constant, details dict)."""
    from ...train.surrogate import (affine_rhs, fit_surrogate, robot_transitions, robot_true_fg,
                                    surrogate_error_on_grid)
    z, u, xd = robot_transitions(system, i, n_runs=n_runs, seed=seed)
    model, fit = fit_surrogate(z, u, xd, hidden=hidden, steps=steps, seed=seed)
    zn = z.numpy()
    zb = Box(zn.min(0), zn.max(0))
    ua = system.affine_wheel_limit()
    ub = Box(np.full(3, -ua), np.full(3, ua))
    ppd = [2 if w > 0 else 1 for w in zb.width] + [3, 3, 3]
    grid = surrogate_error_on_grid(affine_rhs(robot_true_fg(system, i)), model, zb, ub, ppd)
    # for contrast: the largest error on fresh transitions drawn like the training ones
    zt, ut, xt = robot_transitions(system, i, n_runs=2, seed=seed + 1)
    mdt = next(model.parameters()).dtype
    with torch.no_grad():
        held = float(torch.linalg.norm(model(zt.to(mdt), ut.to(mdt)).double() - xt, dim=1).max())
    det = {"robot": i, "n_transitions": int(z.shape[0]), "train_mse": fit.train_mse, "val_mse": fit.val_mse,
           "grid_points": grid.n_points, "eps_hat": grid.eps_hat,
           "eps_hat_per_dim": [float(v) for v in grid.eps_hat_per_dim], "max_error_fresh_transitions": held,
           "grid_box": {"lo": zb.lo.tolist() + ub.lo.tolist(), "hi": zb.hi.tolist() + ub.hi.tolist()}}
    const = Constant(grid.eps_hat, "estimate",
                     f"max ||F - F~||_2 over a {grid.n_points}-point grid on the bounding box of {z.shape[0]} "
                     f"simulated transitions of robot {i} (a grid maximum, not a sup over the box)")
    return const, det
