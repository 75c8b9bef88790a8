"""Learned surrogate dynamics and their (estimated) error and Lipschitz constants.

Paper, "Verification Formulation": the continuous-time local dynamics
xdot_i = f_i(z_i) + g_i(z_i) u_i, z_i = (x_i, neighbourhood signal), are replaced
by small networks f~, g~ fitted to simulated transitions, the verification uses
x+ = x + T (f~(z) + g~(z) u), and Theorem 3 needs

* eps-hat: max over a rectangular grid D of (z, u) of ||F(z, u) - F~(z, u)||
  (F = f + g u).  A grid maximum is an *estimate* of the sup over the box, not a
  bound (the error between grid points is not controlled), so it is reported
  as such;
* Lipschitz constants L_x and the magnitude M_x = sup ||F||: here estimated by
  sampling (finite differences over random nearby pairs and Jacobian norms at
  random points).  A sampled Lipschitz constant is a *lower* estimate of the
  true one on the box; a certified margin needs a sound bound instead.

Shapes: z (N, d_z), u (N, m), xdot (N, n); f (N, n), g (N, n, m).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ..nets.mlp import MLP
from ..systems.base import Box

FG = Callable[[torch.Tensor], Tuple[torch.Tensor, torch.Tensor]]
"""z (N, d_z) -> (f (N, n), g (N, n, m)) of a control-affine model."""


class SurrogateDynamics(nn.Module):
    """xdot = f~(z) + g~(z) u with two MLPs (inputs normalised by ``z_box``)."""

    def __init__(self, z_dim: int, state_dim: int, control_dim: int, hidden: Sequence[int] = (64, 64),
                 act: str = "tanh", z_box: Optional[Box] = None) -> None:
        super().__init__()
        self.z_dim, self.state_dim, self.control_dim = int(z_dim), int(state_dim), int(control_dim)
        centre = None if z_box is None else z_box.centre
        scale = None if z_box is None else np.maximum(0.5 * z_box.width, 1e-6)
        self.f_net = MLP(z_dim, state_dim, hidden, act=act, centre=centre, scale=scale)
        self.g_net = MLP(z_dim, state_dim * control_dim, hidden, act=act, centre=centre, scale=scale)

    def fg(self, z: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        return self.f_net(z), self.g_net(z).reshape(-1, self.state_dim, self.control_dim)

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        f, g = self.fg(z)
        return f + torch.bmm(g, u.unsqueeze(-1)).squeeze(-1)

    def euler_step(self, x: torch.Tensor, z: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
        """The paper's discrete surrogate x + T (f~(z) + g~(z) u)."""
        return x + dt * self.forward(z, u)


def affine_rhs(fg: FG) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """F(z, u) = f(z) + g(z) u from an (f, g) model."""
    def F(z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        f, g = fg(z)
        return f + torch.bmm(g, u.unsqueeze(-1)).squeeze(-1)
    return F


# -- fitting -------------------------------------------------------------------
@dataclass
class FitReport:
    """MSE [(state units / s)^2] of the fitted xdot on the training and held-out transitions."""

    train_mse: float
    val_mse: float
    n_train: int
    n_val: int


def fit_surrogate(z: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor, hidden: Sequence[int] = (64, 64),
                  act: str = "tanh", steps: int = 1500, batch: int = 256, lr: float = 3e-3, val_frac: float = 0.2,
                  seed: int = 0) -> Tuple[SurrogateDynamics, FitReport]:
    """Fit f~, g~ to transitions (z, u, xdot) by MSE on f~(z) + g~(z) u - xdot (Adam, cosine decay)."""
    if not (z.shape[0] == u.shape[0] == xdot.shape[0]):
        raise ValueError(f"need as many z, u, xdot rows, got {z.shape[0]}, {u.shape[0]}, {xdot.shape[0]}")
    z, u, xdot = z.float(), u.float(), xdot.float()
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(z.shape[0], generator=g)
    n_val = int(round(val_frac * z.shape[0]))
    val, tr = perm[:n_val], perm[n_val:]
    box = Box(z[tr].amin(0).double().numpy(), z[tr].amax(0).double().numpy())
    torch.manual_seed(seed)
    model = SurrogateDynamics(z.shape[1], xdot.shape[1], u.shape[1], hidden, act, box)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))
    for _ in range(int(steps)):
        idx = tr[torch.randint(0, tr.numel(), (batch,), generator=g)]
        loss = torch.mean((model(z[idx], u[idx]) - xdot[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        mse = lambda ix: float(torch.mean((model(z[ix], u[ix]) - xdot[ix]) ** 2)) if ix.numel() else float("nan")  # noqa: E731
        rep = FitReport(train_mse=mse(tr), val_mse=mse(val), n_train=int(tr.numel()), n_val=int(val.numel()))
    return model, rep


# -- eps-hat on a grid -------------------------------------------------------------
@dataclass
class GridError:
    """Surrogate error on a rectangular grid (an estimate of the sup over the box, not a bound).

    eps_hat: max over grid points of ||F - F~||_2; eps_hat_per_dim (n,): max |F_d - F~_d|;
    worst: the (z, u) grid point (d_z + m,) where eps_hat is attained; n_points: grid size."""

    eps_hat: float
    eps_hat_per_dim: np.ndarray
    worst: np.ndarray
    n_points: int
    is_bound: bool = False


def grid_points(box: Box, points_per_dim: int | Sequence[int]) -> torch.Tensor:
    """(P, d) float64 grid over ``box``: per dimension ``points_per_dim`` evenly spaced
    values including both ends (1 point: the centre)."""
    ppd = [int(points_per_dim)] * box.dim if np.isscalar(points_per_dim) else [int(p) for p in points_per_dim]
    if len(ppd) != box.dim or min(ppd) < 1:
        raise ValueError(f"points_per_dim must be >= 1 for each of the {box.dim} dimensions, got {ppd}")
    axes = [torch.tensor([box.centre[d]], dtype=torch.float64) if p == 1 else
            torch.linspace(box.lo[d], box.hi[d], p, dtype=torch.float64) for d, p in enumerate(ppd)]
    return torch.cartesian_prod(*axes).reshape(-1, box.dim)


def surrogate_error_on_grid(F_true: Callable, F_sur: Callable, z_box: Box, u_box: Box,
                            points_per_dim: int | Sequence[int] = 3, chunk: int = 65536,
                            max_points: int = 5_000_000) -> GridError:
    """eps-hat of the paper's Assumption 2 on the grid over z_box x u_box.

    F_true, F_sur: (z (N, d_z), u (N, m)) -> xdot (N, n); evaluated in float64
    (the surrogate in its own dtype, cast back).  ``points_per_dim`` is one count or
    one per (z, u) dimension."""
    box = Box.product([z_box, u_box])
    ppd = [int(points_per_dim)] * box.dim if np.isscalar(points_per_dim) else list(points_per_dim)
    total = int(np.prod([max(1, int(p)) for p in ppd], dtype=np.float64))
    if total > max_points:
        raise ValueError(f"grid of {total} points exceeds max_points={max_points}; use fewer points per dimension")
    pts = grid_points(box, ppd)
    dz = z_box.dim
    best, per_dim, worst = -1.0, None, None
    with torch.no_grad():
        for a in range(0, pts.shape[0], chunk):
            p = pts[a:a + chunk]
            z, u = p[:, :dz], p[:, dz:]
            e = (_eval(F_true, z, u) - _eval(F_sur, z, u)).abs()
            nrm = torch.linalg.norm(e, dim=1)
            k = int(torch.argmax(nrm))
            if float(nrm[k]) > best:
                best, worst = float(nrm[k]), p[k].numpy().copy()
            m = e.amax(0).numpy()
            per_dim = m if per_dim is None else np.maximum(per_dim, m)
    return GridError(eps_hat=best, eps_hat_per_dim=per_dim, worst=worst, n_points=int(pts.shape[0]))


def _eval(F: Callable, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    dt = torch.float64
    if isinstance(F, nn.Module):
        dt = next(F.parameters()).dtype
    return F(z.to(dt), u.to(dt)).to(torch.float64)


# -- sampled Lipschitz / magnitude estimates -------------------------------------------
@dataclass
class LipschitzEstimate:
    """Sampled estimates over a box (lower estimates of the true constants, not bounds).

    lipschitz: max of ||F(a) - F(b)|| / ||a - b|| over nearby pairs and of the
    Jacobian spectral norm at random points; magnitude: max ||F|| (the paper's
    M_x); n_samples: points used."""

    lipschitz: float
    magnitude: float
    n_samples: int
    is_bound: bool = False


def estimate_lipschitz(F: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], z_box: Box, u_box: Box,
                       n: int = 2000, radius: float = 1e-3, seed: int = 0) -> LipschitzEstimate:
    """Estimate the Lipschitz constant of (z, u) -> F(z, u) and sup ||F|| on z_box x u_box.

    Pairs: a uniform in the box, b = a + radius * (box half-width) * random direction,
    projected back; Jacobians by autograd at the same points (float64)."""
    box = Box.product([z_box, u_box])
    g = torch.Generator().manual_seed(seed)
    dz = z_box.dim
    a = box.sample(n, g, torch.float64)
    lo, hi = torch.as_tensor(box.lo), torch.as_tensor(box.hi)
    step = torch.randn(a.shape, generator=g, dtype=torch.float64)
    step = step / torch.linalg.norm(step, dim=1, keepdim=True) * radius * torch.as_tensor(0.5 * box.width)
    b = torch.max(torch.min(a + step, hi), lo)
    with torch.no_grad():
        fa = _eval(F, a[:, :dz], a[:, dz:])
        fb = _eval(F, b[:, :dz], b[:, dz:])
    gap = torch.linalg.norm(a - b, dim=1)
    ok = gap > 0
    ratio = float((torch.linalg.norm(fa - fb, dim=1)[ok] / gap[ok]).max()) if bool(ok.any()) else 0.0
    jac = 0.0
    dt = next(F.parameters()).dtype if isinstance(F, nn.Module) else torch.float64
    for k in range(min(n, 256)):  # Jacobians are per point; a subsample suffices next to the pairs
        pt = a[k].to(dt)
        J = torch.autograd.functional.jacobian(lambda p: F(p[:dz].unsqueeze(0), p[dz:].unsqueeze(0))[0], pt)
        jac = max(jac, float(torch.linalg.matrix_norm(J.to(torch.float64), ord=2)))
    return LipschitzEstimate(lipschitz=max(ratio, jac), magnitude=float(torch.linalg.norm(fa, dim=1).max()),
                             n_samples=n)


# -- one call for the paper's quantities --------------------------------------------------
@dataclass
class SurrogateResult:
    """A fitted surrogate with its fit, grid error (estimate) and sampled constants (estimates)."""

    model: SurrogateDynamics
    fit: FitReport
    grid: GridError
    lipschitz_true: LipschitzEstimate
    lipschitz_surrogate: LipschitzEstimate
    z_box: Box
    u_box: Box


def fit_and_measure(z: torch.Tensor, u: torch.Tensor, xdot: torch.Tensor, true_fg: FG, z_box: Box, u_box: Box,
                    points_per_dim: int | Sequence[int] = 2, fit_kwargs: Optional[dict] = None,
                    lipschitz_samples: int = 1000, seed: int = 0) -> SurrogateResult:
    """Fit f~, g~ to (z, u, xdot), then eps-hat on the grid over z_box x u_box against
    ``true_fg`` and sampled Lipschitz / magnitude estimates of both models there."""
    model, rep = fit_surrogate(z, u, xdot, seed=seed, **(fit_kwargs or {}))
    F_true = affine_rhs(true_fg)
    grid = surrogate_error_on_grid(F_true, model, z_box, u_box, points_per_dim)
    lt = estimate_lipschitz(F_true, z_box, u_box, n=lipschitz_samples, seed=seed)
    ls = estimate_lipschitz(model, z_box, u_box, n=lipschitz_samples, seed=seed)
    return SurrogateResult(model=model, fit=rep, grid=grid, lipschitz_true=lt, lipschitz_surrogate=ls,
                           z_box=z_box, u_box=u_box)


# -- robot team helpers -----------------------------------------------------------------------
def robot_true_fg(system, i: int) -> FG:
    """The robot plant's continuous-time (f_i, g_i) on z = (x_i, w_i) (exact below the speed clip)."""
    def fg(z: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        x, w = z[:, :3], z[:, 3:]
        return system.drift(i, x, w), system.input_matrix(x)
    return fg


def robot_transitions(system, i: int, n_runs: int = 8, stride: int = 3, noise: float = 0.3,
                      heading_noise: float = 0.5, seed: int = 0) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Simulated transitions of robot i: (z (N, 3 + obs_dim), u (N, 3), xdot (N, 3)).

    Joint states from APF rollouts (every ``stride`` steps, positions jittered by
    ``noise`` [m], headings by ``heading_noise`` [rad]); robot i's wheels random in [-u_a, u_a], u_a the wheel bound
    below which the speed clip never acts (so the data are control-affine);
    xdot = (x_i+ - x_i) / dt from the true plant step."""
    g = torch.Generator().manual_seed(seed)
    x = system.initial_states(n_runs, g)
    ua = system.affine_wheel_limit()
    zs, us, ds = [], [], []
    for k in range(system.cfg.n_steps):
        if k % stride == 0:
            xn = x.clone()
            xn[..., :2] += noise * torch.randn(xn[..., :2].shape, generator=g, dtype=x.dtype)
            xn[..., 2] += heading_noise * torch.randn(xn[..., 2].shape, generator=g, dtype=x.dtype)
            u = (torch.rand(xn.shape, generator=g, dtype=x.dtype) * 2 - 1) * ua
            nxt = system.step(xn, None, u)
            zs.append(torch.cat([xn[:, i], system.observations(xn)[i]], dim=1))
            us.append(u[:, i])
            ds.append((nxt[:, i] - xn[:, i]) / system.dt)
        x = system.step(x, None, system.nominal_control(x))
    return torch.cat(zs), torch.cat(us), torch.cat(ds)
