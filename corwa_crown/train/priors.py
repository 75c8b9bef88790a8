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

import itertools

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


# -- modal vector prior ---------------------------------------------------------------
def _observation_jacobian(system, i: int, k: int) -> np.ndarray:
    """d w_i / d (state of neighbour slot k), (p, n_k), at the neighbours' equilibria."""
    nbs = system.neighbours(i)
    states = []
    for nb in nbs:
        if nb.exogenous:
            states.append(torch.as_tensor(system.exogenous_agents[nb.index].state_box.centre,
                                          dtype=torch.float64).reshape(1, -1))
        else:
            states.append(torch.as_tensor(system.equilibrium(nb.index), dtype=torch.float64).reshape(1, -1))

    def f(s: torch.Tensor) -> torch.Tensor:
        st = list(states)
        st[k] = s.reshape(1, -1)
        return system.observe(i, st).reshape(-1)

    return torch.autograd.functional.jacobian(f, states[k].reshape(-1)).detach().numpy().reshape(-1, states[k].numel())


def _input_jacobian(system, i: int) -> np.ndarray:
    """B = d x_i+ / d w_i at (x_i*, w_i*) under the nominal law, (n, p)."""
    x_star = torch.as_tensor(system.equilibrium(i), dtype=torch.float64).reshape(1, -1)
    w_star = torch.as_tensor(system.equilibrium_observation(i), dtype=torch.float64)

    def f(w: torch.Tensor) -> torch.Tensor:
        ww = w.reshape(1, -1)
        u = system.nominal_local(i, torch.cat([x_star, ww], dim=1))
        return system.step_local(i, x_star, ww, u).reshape(-1)

    return torch.autograd.functional.jacobian(f, w_star).detach().numpy().reshape(x_star.numel(), -1)


def modal_design(system, slack: float = 0.05, delta_floor: float = 1e-4) -> dict:
    """The modal vector certificate of the nominal law's linearisation.

    For agent i, rows l_k (left eigenvectors of A_i = d x+/d x, unit 1-norm) give
    l_k (x+ - x*) = mu_k l_k (x - x*) + l_k B_i (w - w*) in the unsaturated regime,
    so V_ik = |l_k (x - x*)| satisfies exactly
        V_ik+ <= mu_k V_ik + sum_l |l_k B_i O_ij L_j^-1 e_l| V_jl      (certified neighbour j)
        V_ik+ <= mu_k V_ik + sum_p |(l_k B_i)_p| max |w_p - w*_p|       (exogenous neighbour)
    with O_ij = d w_i / d x_j.  Returned (float64): rows {i: (n, n)}, moduli,
    Lambda (q n, q n) with 1 + T lam_kk = mu_k + slack (1 - mu_k) and off-diagonals
    (1 + slack) times the gains above divided by T, delta (q n) = (1 + slack) times
    the exogenous bound / T, at least delta_floor.  Raises ValueError for complex,
    repeated or non-contracting modes (no modal certificate)."""
    T, q = float(system.dt), system.q
    n = len(system.equilibrium(0))
    rows, mus, Linv = {}, {}, {}
    for i in range(q):
        A = closed_loop_jacobian(system, i)
        w, Lr = np.linalg.eig(A.T)
        if np.any(np.abs(w.imag) > 1e-10):
            raise ValueError(f"agent {i + 1}: complex closed-loop modes {w}; no real modal certificate")
        if np.any(np.abs(w.real) >= 1.0) or np.any(w.real <= 0):
            raise ValueError(f"agent {i + 1}: modes {w.real} must lie in (0, 1)")
        gaps = np.abs(w.real[:, None] - w.real[None, :]) + np.eye(len(w))
        if gaps.min() < 1e-6:
            raise ValueError(f"agent {i + 1}: repeated closed-loop mode {w.real} (a defective or repeated "
                             f"eigenvalue has no modal coordinates; change the nominal gains)")
        L = Lr.real.T
        L = L / np.abs(L).sum(axis=1, keepdims=True)
        if np.linalg.cond(L) > 1e8:
            raise ValueError(f"agent {i + 1}: the modal rows are nearly dependent (condition number "
                             f"{np.linalg.cond(L):.2g}); modes {w.real} are too close for modal coordinates")
        rows[i], mus[i], Linv[i] = L, w.real, np.linalg.inv(L)
    Lam = np.zeros((q * n, q * n))
    delta = np.full(q * n, float(delta_floor))
    for i in range(q):
        B = _input_jacobian(system, i)
        L, mu = rows[i], mus[i]
        for k in range(n):
            ik = i * n + k
            Lam[ik, ik] = -(1.0 - mu[k]) * (1.0 - slack) / T
            lB = L[k] @ B  # (p,)
            for slot, nb in enumerate(system.neighbours(i)):
                O = _observation_jacobian(system, i, slot)
                if nb.exogenous:
                    # w - w* is linear in the exogenous state: its largest deviation
                    # over the state box sits at a corner
                    box = system.exogenous_agents[nb.index].state_box
                    w_star = system.equilibrium_observation(i)
                    corners = np.array(list(itertools.product(*zip(box.lo, box.hi))), dtype=np.float64)
                    dev = np.abs(corners @ O.T - w_star[None, :]).max(axis=0)
                    delta[ik] += (1.0 + slack) * float(np.abs(lB) @ dev) / T
                else:
                    j = nb.index
                    gains = np.abs(lB @ O @ Linv[j])  # (n,) per predecessor component
                    Lam[ik, j * n:(j + 1) * n] = (1.0 + slack) * gains / T
    return {"rows": rows, "moduli": mus, "Lambda": Lam, "delta": delta}


@torch.no_grad()
def apply_modal_prior(system, nets, slack: float = 0.05, delta_floor: float = 1e-4,
                      phi_scale: float = 0.0) -> dict:
    """Set every V_i to the modal vector certificate (:func:`modal_design`): R rows =
    the modal rows in the net's normalised coordinates, phi's last layer scaled by
    phi_scale, Lambda and delta to the designed values.  Needs V_components = n,
    V_quad_rank = n and V_quad = "abs"; returns the design."""
    n = len(system.equilibrium(0))
    if nets.m != n:
        raise ValueError(f"modal prior needs nets.V_components = {n} (one per mode), got {nets.m}")
    des = modal_design(system, slack, delta_floor)
    for i in range(system.q):
        V = nets.V[i]
        if V.quad != "abs" or V.R.weight.shape != (n, n) or getattr(V, "state_dim", n) != n:
            raise ValueError(f"agent {i + 1}: modal prior needs V_quad 'abs', V_quad_rank {n} and state input")
        scale = 1.0 / V.norm.inv_scale.detach().double().numpy()
        V.R.weight.copy_(torch.as_tensor(des["rows"][i] * scale[None, :], dtype=V.R.weight.dtype))
        V.phi.body[-1].weight.mul_(float(phi_scale))
    # a non-cooperative Lambda (no edges) keeps only the designed diagonal: the
    # baseline then has to do without the coupling the design relies on
    set_coupling(nets.Lambda, des["Lambda"], strict=bool(nets.Lambda.edges))
    set_nonneg(nets.delta, des["delta"])
    return des


def set_coupling(cm, M: np.ndarray, strict: bool = True) -> None:
    """Write matrix M into CouplingMatrix cm (diagonal inside its range, edge entries > 0);
    strict=False drops entries off cm's graph instead of refusing them."""
    d = np.diag(M)
    if np.any(d <= cm.diag_lo) or np.any(d >= cm.diag_hi):
        raise ValueError(f"diagonal {d.tolist()} outside ({cm.diag_lo}, {cm.diag_hi})")
    frac = (d - cm.diag_lo) / (cm.diag_hi - cm.diag_lo)
    cm.diag_param.copy_(torch.as_tensor(np.log(frac / (1 - frac)), dtype=cm.diag_param.dtype))
    off = np.array([M[r, c] for r, c in cm.edges], dtype=np.float64)
    if off.size:
        if np.any(off <= 0):
            raise ValueError("edge entries must be > 0 (softplus)")
        cm.off_param.copy_(torch.as_tensor(off + np.log(-np.expm1(-off)), dtype=cm.off_param.dtype))
    mask = np.ones_like(M, dtype=bool)
    np.fill_diagonal(mask, False)
    for r, c in cm.edges:
        mask[r, c] = False
    if np.any(M[mask] != 0) and strict:
        raise ValueError("M has nonzero entries off the coupling graph")


def set_nonneg(vec, values: np.ndarray) -> None:
    """Write values (> 0) into a NonnegVector (softplus)."""
    v = np.asarray(values, dtype=np.float64)
    if np.any(v <= 0):
        raise ValueError("values must be > 0")
    vec.param.copy_(torch.as_tensor(v + np.log(-np.expm1(-v)), dtype=vec.param.dtype))
