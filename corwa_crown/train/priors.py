"""Initial certificates that already almost hold: a good start for CEGIS.

Lyapunov prior: linearise agent i's nominal closed loop at its equilibrium,
x+ ~ x* + A (x - x*) (w held at the centre of the observation box), and set the
LyapunovNet's linear part R to the left eigenvectors of A in the net's
normalised coordinates z.  Then |R z|_1 is a polyhedral Lyapunov function of the
linearisation: each |l_k^T z| contracts by |mu_k| per step.  The MLP part phi is
scaled down (phi_scale) so V starts close to that function.
The policy already starts as the clipped nominal law (pi_net_scale = 0) and the
barrier as the system's prior, so no imitation phase is needed for them.
"""
from __future__ import annotations

import numpy as np
import torch


def closed_loop_jacobian(system, i: int) -> np.ndarray:
    """A = d x+ / d x at the equilibrium under the nominal law, (n, n) float64."""
    x_star = torch.as_tensor(system.equilibrium(i), dtype=torch.float64).reshape(1, -1)
    w = torch.as_tensor(system.observation_box(i).centre, dtype=torch.float64).reshape(1, -1)

    def f(x: torch.Tensor) -> torch.Tensor:
        xx = x.reshape(1, -1)
        u = system.nominal_local(i, torch.cat([xx, w], dim=1))
        return system.step_local(i, xx, w, u).reshape(-1)

    J = torch.autograd.functional.jacobian(f, x_star.reshape(-1))
    return J.detach().numpy()


def eigen_lyapunov_directions(A: np.ndarray, inv_scale: np.ndarray, return_moduli: bool = False):
    """Rows l_k (n, n) with |l_k^T z| contracting under z+ = D A D^-1 z,
    D = diag(inv_scale); each row has unit 1-norm.  Complex pairs give their
    real and imaginary parts (a polyhedral bound, no longer exact).
    return_moduli: also return |mu_k| (n,) for each row."""
    D = np.diag(inv_scale)
    Az = D @ A @ np.linalg.inv(D)
    w, L = np.linalg.eig(Az.T)
    rows, mods, k = [], [], 0
    while k < len(w):
        v = L[:, k]
        if abs(w[k].imag) > 1e-12:
            rows += [v.real, v.imag]
            mods += [abs(w[k])] * 2
            k += 2
        else:
            rows.append(v.real)
            mods.append(abs(w[k]))
            k += 1
    R = np.array(rows[: len(w)])
    R = R / np.abs(R).sum(axis=1, keepdims=True)
    return (R, np.array(mods[: len(w)])) if return_moduli else R


def neighbourhood_jacobian(system, i: int) -> np.ndarray:
    """d y+ / d y at (x*, w*) for y = (x_i, w_i) with the neighbours held (w+ = w),
    (n + p, n + p).  The w block is the identity: eigenvalue 1, whose left
    eigenvector measures how far the neighbourhood cruises from its nominal point;
    the other left eigenvectors vanish along the shifted equilibria."""
    y_star = np.concatenate([system.equilibrium(i), system.equilibrium_observation(i)])
    n = len(system.equilibrium(i))

    def f(y: torch.Tensor) -> torch.Tensor:
        yy = y.reshape(1, -1)
        xx, w = yy[:, :n], yy[:, n:]
        u = system.nominal_local(i, yy)
        return torch.cat([system.step_local(i, xx, w, u), w], dim=1).reshape(-1)

    J = torch.autograd.functional.jacobian(f, torch.as_tensor(y_star, dtype=torch.float64))
    return J.detach().numpy()


@torch.no_grad()
def apply_lyapunov_prior(system, nets, scale: float = 1.0, phi_scale: float = 0.0,
                         marginal_scale: float = 0.3) -> None:
    """Set every V_i to the eigen-direction prior (R = scale * rows, phi's last
    layer multiplied by phi_scale).  Needs V_i.R with one row per input dimension.
    For neighbourhood-input V the eigenvalue-1 row (neighbours off their nominal
    point) is multiplied by marginal_scale: V must grow there only as much as the
    coupling to the neighbours' V can pay for."""
    nbhd = bool(getattr(nets, "V_on_neighbourhood", False))
    for i in range(system.q):
        V = nets.V[i]
        A = neighbourhood_jacobian(system, i) if nbhd else closed_loop_jacobian(system, i)
        R, mods = eigen_lyapunov_directions(A, V.norm.inv_scale.detach().double().numpy(), return_moduli=True)
        if nbhd:
            R = R * np.where(np.isclose(mods, 1.0, atol=1e-9), float(marginal_scale), 1.0)[:, None]
        if V.R.weight.shape != R.shape:
            raise ValueError(f"agent {i + 1}: Lyapunov prior needs V_quad_rank = {R.shape[0]}, "
                             f"the net has {V.R.weight.shape[0]}")
        V.R.weight.copy_(torch.as_tensor(scale * R, dtype=V.R.weight.dtype))
        V.phi.body[-1].weight.mul_(float(phi_scale))
