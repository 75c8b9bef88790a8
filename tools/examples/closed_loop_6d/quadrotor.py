"""A planar quadrotor in closed loop with a learned controller, and its Lyapunov condition.

State s = (x, z, theta, vx, vz, omega): deviations from hover at the origin, in
m, m, rad, m/s, m/s, rad/s.  Inputs u = (u1, u2): rotor thrusts minus the hover thrust
m g / 2 each, in N.  One forward-Euler step of dt seconds (the plant step):

    T        = m g + u1 + u2                        total thrust [N]
    vx'      = vx + dt * (-T sin(theta) / m)
    vz'      = vz + dt * ( T cos(theta) / m - g)
    omega'   = omega + dt * arm (u1 - u2) / inertia
    (x, z, theta)' = (x, z, theta) + dt * (vx, vz, omega)

What is designed and what is learned:
* designed: the plant constants, the LQR gain K of the linearised discrete plant (the
  teacher), the Lyapunov function V(s) = |L s|^2 with L^T L = P, the discrete Riccati
  matrix of that LQR problem (forms plain / difference / reference), and the controller's
  output offset (its value at the origin is subtracted so that hover is an equilibrium);
* learned: the controller's weights, a 6-16-16-2 LeakyReLU network trained with Adam to
  imitate the clipped LQR law clip(-K s, -U_MAX, U_MAX) on the state box; and, for the
  "network" form, the Lyapunov network V(s) = |(L s, psi(s))|^2 (LyapunovNet: L and a
  6-16-6 tanh psi, trained on the decrease condition with the controller fixed).

The condition module maps s (N, 6) to (N, 1): (1 - kappa) V(s) - V(s'), which must be
> 0 wherever the certificate claims decrease (the VNN-LIB asserts the violation <= 0).
It is written so that its TorchScript ONNX export contains Gather, Slice, Unsqueeze,
Concat, ConstantOfShape, Shape (a batch-sized reshape), Sin, Cos, Div, LeakyRelu, Mul,
MatMul/Gemm and ReduceSum.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np
import scipy.linalg
import torch
from torch import nn


@dataclass(frozen=True)
class Plant:
    """Constants of the planar quadrotor (SI units) and the Euler step dt [s]."""

    mass: float = 0.5        # kg
    g: float = 9.81          # m/s^2
    arm: float = 0.15        # m, rotor to centre of mass
    inertia: float = 0.005   # kg m^2, about the pitch axis
    dt: float = 0.05         # s

    def linear(self) -> Tuple[np.ndarray, np.ndarray]:
        """(A (6, 6), B (6, 2)) of the Euler step linearised at hover."""
        ac = np.zeros((6, 6))
        ac[0, 3] = ac[1, 4] = ac[2, 5] = 1.0
        ac[3, 2] = -self.g
        bc = np.zeros((6, 2))
        bc[4, :] = 1.0 / self.mass
        bc[5, 0], bc[5, 1] = self.arm / self.inertia, -self.arm / self.inertia
        return np.eye(6) + self.dt * ac, self.dt * bc


# LQR weights of the teacher: Q on (x, z, theta, vx, vz, omega), R on (u1, u2).
Q_DIAG = (10.0, 10.0, 1.0, 1.0, 1.0, 0.1)
R_DIAG = (0.5, 0.5)
U_MAX = 2.0  # N: the teacher's clip on each rotor's thrust deviation


def lqr(plant: Plant) -> Tuple[np.ndarray, np.ndarray]:
    """(K (2, 6), P (6, 6)): discrete LQR gain (u = -K s) and Riccati matrix."""
    a, b = plant.linear()
    q, r = np.diag(Q_DIAG), np.diag(R_DIAG)
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    return k, p


class Controller(nn.Module):
    """u = net(s) - net(0): (N, 6) -> (N, 2) thrust deviations [N]; 6-16-16-2 LeakyReLU."""

    def __init__(self, hidden: int = 16, slope: float = 0.1):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(6, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 2)
        self.slope = slope

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        act = nn.functional.leaky_relu
        h = act(self.l1(s), self.slope)
        h = act(self.l2(h), self.slope)
        return self.l3(h)

    @torch.no_grad()
    def centre(self) -> None:
        """Fold -net(0) into the last bias, so that u(0) = 0 (hover is an equilibrium)."""
        self.l3.bias -= self(torch.zeros(1, 6, dtype=self.l3.bias.dtype))[0]


def train_controller(plant: Plant, box: np.ndarray, seed: int = 0, steps: int = 3000,
                     lr: float = 3e-3) -> Tuple[Controller, float]:
    """Imitate clip(-K s, -U_MAX, U_MAX) for s uniform in [-box, box] (box: (6,) half
    widths).  Returns the centred controller and its RMS imitation error [N] on fresh
    samples."""
    k, _ = lqr(plant)
    kt = torch.as_tensor(k, dtype=torch.float32)
    half = torch.as_tensor(box, dtype=torch.float32)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = Controller()
    opt = torch.optim.Adam(net.parameters(), lr=lr)

    def batch(n):
        s = (torch.rand(n, 6, generator=gen) * 2 - 1) * half
        return s, torch.clamp(-s @ kt.T, -U_MAX, U_MAX)

    for _ in range(steps):
        s, u = batch(512)
        # the centred output is what is deployed, so train that (u(0) = 0 throughout)
        loss = ((net(s) - net(torch.zeros(1, 6)) - u) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.centre()
    with torch.no_grad():
        s, u = batch(20000)
        rms = float(((net(s) - u) ** 2).mean().sqrt())
    return net, rms


class LyapunovNet(nn.Module):
    """A learned Lyapunov function V(s) = |N(s)|^2 with features N(s) = (L s, psi(s)):
    (N, 6) -> (N, 6 + k).  L (6 x 6, no bias) starts at the LQR Cholesky factor; psi is a
    6-hidden-k tanh net with psi(0) = 0 (its output bias is centred after training,
    as the controller's is), so V(0) = 0 and V(s) >= |L s|^2 > 0 elsewhere while L is
    nonsingular.  tanh, not LeakyReLU: a smooth V's relaxation error shrinks with the
    square of a box's width, a kinked one's only linearly (measured: roa at kappa 0.1,
    LeakyReLU psi 80.8 % certified in 400k boxes)."""

    def __init__(self, p: np.ndarray, hidden: int = 16, k: int = 6, psi_scale: float = 0.3,
                 act: str = "tanh"):
        super().__init__()
        if act not in ("tanh", "leaky_relu"):
            raise ValueError(f"act must be 'tanh' or 'leaky_relu', got {act!r}")
        self.act = act
        self.L = nn.Linear(6, 6, bias=False)
        with torch.no_grad():
            self.L.weight.copy_(torch.as_tensor(np.linalg.cholesky(p).T, dtype=torch.float32))
        self.l1, self.l2 = nn.Linear(6, hidden), nn.Linear(hidden, k)
        with torch.no_grad():
            self.l2.weight.mul_(psi_scale)

    def psi(self, s: torch.Tensor) -> torch.Tensor:
        h = self.l1(s)
        return self.l2(torch.tanh(h) if self.act == "tanh" else nn.functional.leaky_relu(h, 0.1))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """(..., 6) -> (..., 6 + k)."""
        return torch.cat([self.L(s), self.psi(s)], dim=-1)

    @torch.no_grad()
    def centre(self) -> None:
        """Fold -psi(0) into the output bias (psi(0) = 0)."""
        self.l2.bias -= self.psi(torch.zeros(1, 6, dtype=self.l2.bias.dtype))[0]

    @torch.no_grad()
    def zero_psi(self) -> None:
        """The ablation: psi = 0, V(s) = |L s|^2 (the learned quadratic part alone)."""
        self.l2.weight.zero_()
        self.l2.bias.zero_()


def train_lyapunov(plant: Plant, controller: Controller, p: np.ndarray, box: np.ndarray,
                   inner: float, kappa: float, seed: int = 0, steps: int = 3000,
                   lr: float = 3e-3, margin: float = 0.02, act: str = "tanh") -> Tuple[LyapunovNet, dict]:
    """Train V = |N(s)|^2 (LyapunovNet, from the LQR V) so that the closed loop decreases it,
    (1 - kappa) V(s) - V(s') >= margin V(s), for s uniform in [-box, box] (box: (6,) half
    widths) outside the inner box inner x box; the controller stays fixed.  Loss: the mean
    hinge of that ratio.  Returns the centred net and the minimum ratio on fresh samples
    (with psi and with psi zeroed)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    lyap = LyapunovNet(p, act=act)
    for q in controller.parameters():
        q.requires_grad_(False)
    half = torch.as_tensor(box, dtype=torch.float32)
    probe = ClosedLoopCondition(plant, controller, p, kappa, form="plain")

    def sample(n):
        s = (torch.rand(n, 6, generator=gen) * 2 - 1) * half
        return s[~(s.abs() <= half * inner).all(dim=1)]

    def ratio(s):
        f0 = lyap(s) - lyap(torch.zeros(1, 6))
        f1 = lyap(probe.step(s)) - lyap(torch.zeros(1, 6))
        v0, v1 = (f0 * f0).sum(1), (f1 * f1).sum(1)
        return ((1 - kappa) * v0 - v1) / v0

    opt = torch.optim.Adam(lyap.parameters(), lr=lr)
    for _ in range(steps):
        loss = torch.relu(margin - ratio(sample(4096))).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    lyap.centre()
    with torch.no_grad():
        s = sample(200000)
        stats = {"min_ratio": float(ratio(s).min())}
        keep = [t.clone() for t in (lyap.l2.weight, lyap.l2.bias)]
        lyap.zero_psi()
        stats["min_ratio_psi_zeroed"] = float(ratio(s).min())
        lyap.l2.weight.copy_(keep[0])
        lyap.l2.bias.copy_(keep[1])
    return lyap, stats


GRAM_SLACK = 1e-5  # fraction of V given up in the reference form's designed quadratic


class ClosedLoopCondition(nn.Module):
    """(N, 6) states -> (N, 1): (1 - kappa) V(s) - V(step(s, controller(s))).

    ``controller_gain`` scales the controller's output (1 for the deployed controller;
    other values give the perturbed variants used as known-sat checks).

    ``form`` says how the two values of V are combined; the first three give the same
    function (the reference form up to GRAM_SLACK x V(s), on the safe side, see gram_gap),
    "network" another V:
    * "network": the plain form with a learned V(s) = |N(s)|^2 (``lyapunov``, a
      LyapunovNet) in place of the LQR quadratic;
    * "plain": (1 - kappa) |y|^2 - |y'|^2, with y = L s and y' = L s' (one square per
      coordinate of each; CROWN relaxes each square with an error of order width^2,
      while the decrease it must resolve is of order dt |s|^2);
    * "difference": (y - y') . (y + y') - kappa |y|^2, the same value by
      a^2 - b^2 = (a - b)(a + b): the factor y - y' = -L (s' - s) is of order dt, so the
      product's relaxation error is of order dt width^2, like the decrease itself;
    * "reference": the step split around the designed linear closed loop A_cl = A - B K
      (the teacher's, linearised at hover): with r = L A_cl s and e = y' - r (the Lyapunov
      layer on the next state minus its linear prediction),
          (1 - kappa) |y|^2 - |y'|^2 = |G s|^2 - 2 r . e - |e|^2,
      G^T G = (1 - kappa - GRAM_SLACK) P - A_cl^T P A_cl (positive definite for kappa below
      the LQR decrease rate, 5.8 % per step here).  The large quadratic part is one designed sum of squares and only
      the small nonlinear remainder e (controller imitation error, trigonometry, thrust
      products; of order dt) enters products, so relaxation errors shrink with e.
    """

    FORMS = ("plain", "difference", "reference", "network")

    def __init__(self, plant: Plant, controller: Controller, p: np.ndarray, kappa: float,
                 controller_gain: float = 1.0, form: str = "reference",
                 lyapunov: "LyapunovNet | None" = None):
        super().__init__()
        if form not in self.FORMS:
            raise ValueError(f"form must be one of {self.FORMS}, got {form!r}")
        if (form == "network") != (lyapunov is not None):
            raise ValueError("form 'network' takes a LyapunovNet (lyapunov=...), the others none")
        self.plant, self.controller, self.kappa = plant, controller, float(kappa)
        self.gain, self.form = float(controller_gain), form
        self.lyapunov = lyapunov
        chol = np.linalg.cholesky(p).T  # upper: P = chol^T chol, so V(s) = |chol s|^2
        self.v_layer = nn.Linear(6, 6, bias=False)
        with torch.no_grad():
            self.v_layer.weight.copy_(torch.as_tensor(chol, dtype=torch.float32))
        self.mix = nn.Linear(2, 1, bias=False)  # (V(s), V(s')) -> (1 - kappa) V(s) - V(s')
        with torch.no_grad():
            self.mix.weight.copy_(torch.tensor([[1.0 - self.kappa, -1.0]]))
        if form == "reference":
            a, b = plant.linear()
            k, _ = lqr(plant)
            acl = a - b @ k
            # GRAM_SLACK x P less than the identity needs: the float32 weights are rounded,
            # and this keeps reference <= plain for the rounded weights too (gram_gap()).
            m = (1.0 - self.kappa - GRAM_SLACK) * p - acl.T @ p @ acl
            m = (m + m.T) / 2
            if np.linalg.eigvalsh(m)[0] <= 0:
                raise ValueError(f"kappa {kappa} is not below the LQR decrease rate: "
                                 "(1 - kappa) P - A_cl^T P A_cl is not positive definite")
            self.ref_layer = nn.Linear(6, 6, bias=False)   # s -> L A_cl s
            self.gram_layer = nn.Linear(6, 6, bias=False)  # s -> G s
            with torch.no_grad():
                self.ref_layer.weight.copy_(torch.as_tensor(chol @ acl, dtype=torch.float32))
                self.gram_layer.weight.copy_(torch.as_tensor(np.linalg.cholesky(m).T,
                                                             dtype=torch.float32))

    def step(self, s: torch.Tensor) -> torch.Tensor:
        """(N, 6) -> (N, 6): the closed-loop Euler step."""
        pl = self.plant
        u = self.controller(s) * self.gain if self.gain != 1.0 else self.controller(s)
        pos, vel = s[:, 0:3], s[:, 3:6]                      # Slice
        theta = s[:, 2]                                       # Gather (scalar index)
        n = s.shape[0]                                        # Shape + Gather
        # hover thrust as a batch-sized column: ConstantOfShape fed by the batch size
        hover = torch.zeros(n, 1, dtype=s.dtype) + pl.mass * pl.g
        thrust = hover + u[:, 0:1] + u[:, 1:2]
        sin_t = torch.sin(theta).unsqueeze(1)                 # Unsqueeze
        cos_t = torch.cos(theta).unsqueeze(1)
        acc_x = -(thrust * sin_t) / pl.mass                   # Div by the mass
        acc_z = (thrust * cos_t) / pl.mass - pl.g
        acc_w = (u[:, 0:1] - u[:, 1:2]) * (pl.arm / pl.inertia)
        acc = torch.cat([acc_x, acc_z, acc_w], dim=1)         # Concat
        return torch.cat([pos + pl.dt * vel, vel + pl.dt * acc], dim=1)

    def lyapunov_layer(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """(N, 6), (N, 6) -> (N, 2, F): the Lyapunov features of both states, (L s, L s')
        (F = 6), or for the "network" form N(s), N(s') of the LyapunovNet."""
        n = s.shape[0]
        pair = torch.cat([s, s_next], dim=1).reshape(n, 2, 6)  # batch-sized reshape
        if self.form == "network":
            return self.lyapunov(pair)          # one net on both states, (N, 2, 6 + k)
        return self.v_layer(pair)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        y = self.lyapunov_layer(s, self.step(s))
        if self.form in ("plain", "network"):
            return self.mix((y * y).sum(dim=2))                # ReduceSum: (V(s), V(s'))
        y0, y1 = y[:, 0], y[:, 1]                              # Gather
        if self.form == "reference":
            r = self.ref_layer(s)
            e = y1 - r
            g = self.gram_layer(s)
            return ((g * g).sum(dim=1, keepdim=True) - 2.0 * (r * e).sum(dim=1, keepdim=True)
                    - (e * e).sum(dim=1, keepdim=True))
        dec = ((y0 - y1) * (y0 + y1)).sum(dim=1, keepdim=True)
        return dec - self.kappa * (y0 * y0).sum(dim=1, keepdim=True)


def gram_gap(ref: ClosedLoopCondition, plain: ClosedLoopCondition) -> float:
    """Largest eigenvalue of D, where reference(s) - plain(s) = s^T D s exactly for the
    stored (float32) weights of the two modules; computed in float64.

    Both forms run the same controller and plant step, so with y = L s, y' = L s',
    r = L_ref s: reference - plain = |G s|^2 + |r|^2 - (1 - kappa) |L s|^2.  D <= 0
    (a result <= 0) means reference(s) > 0 implies plain(s) > 0 for every s."""
    g = ref.gram_layer.weight.detach().double()
    r = ref.ref_layer.weight.detach().double()
    if not torch.equal(ref.v_layer.weight, plain.v_layer.weight):
        raise ValueError("gram_gap: the two modules have different Lyapunov layers")
    lw = plain.v_layer.weight.detach().double()
    mix = plain.mix.weight.detach().double()[0, 0]
    d = g.T @ g + r.T @ r - mix * (lw.T @ lw)
    return float(torch.linalg.eigvalsh((d + d.T) / 2).max())


def v_value(p: np.ndarray, s: np.ndarray) -> np.ndarray:
    """V(s) = s^T P s for s (N, 6) -> (N,)."""
    return np.einsum("ni,ij,nj->n", s, p, s)
