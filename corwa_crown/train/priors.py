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


def eigen_lyapunov_directions(A: np.ndarray, inv_scale: np.ndarray) -> np.ndarray:
    """Rows l_k (n, n) with |l_k^T z| contracting under z+ = D A D^-1 z,
    D = diag(inv_scale); each row has unit 1-norm.  Complex pairs give their
    real and imaginary parts (a polyhedral bound, no longer exact)."""
    D = np.diag(inv_scale)
    Az = D @ A @ np.linalg.inv(D)
    w, L = np.linalg.eig(Az.T)
    rows, k = [], 0
    while k < len(w):
        v = L[:, k]
        if abs(w[k].imag) > 1e-12:
            rows += [v.real, v.imag]
            k += 2
        else:
            rows.append(v.real)
            k += 1
    R = np.array(rows[: len(w)])
    return R / np.abs(R).sum(axis=1, keepdims=True)


@torch.no_grad()
def apply_lyapunov_prior(system, nets, scale: float = 1.0, phi_scale: float = 0.0) -> None:
    """Set every V_i to the eigen-direction prior (R = scale * rows, phi's last
    layer multiplied by phi_scale).  Needs V_i.R with n rows (quad_rank = n)."""
    for i in range(system.q):
        V = nets.V[i]
        A = closed_loop_jacobian(system, i)
        R = eigen_lyapunov_directions(A, V.norm.inv_scale.detach().double().numpy())
        if V.R.weight.shape != R.shape:
            raise ValueError(f"agent {i + 1}: Lyapunov prior needs V_quad_rank = {R.shape[0]}, "
                             f"the net has {V.R.weight.shape[0]}")
        V.R.weight.copy_(torch.as_tensor(scale * R, dtype=V.R.weight.dtype))
        V.phi.body[-1].weight.mul_(float(phi_scale))
