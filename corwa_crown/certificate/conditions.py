"""Certificate conditions as torch modules: every output must be > 0.

One module per (agent, condition).  Input: flat z (N, n_in) laid out as in
:mod:`corwa_crown.certificate.domains`; output (N, k).  The condition *holds* on
its boxes iff every output is > 0 there; all margins are already subtracted
inside the module, so the verifier's job is exactly "prove y_j > 0 on the boxes"
(:func:`condition_spec`).  The formulas (T = dt, agent i, certified neighbours
j, D-guard g explained below) are, with outputs >= margin written as out > 0:

  lyapunov        (1 + T λ_ii) V_i(x_i) + T Σ_j λ_ij V_j(x_j) + T δ_i - T e^V - V_i(x_i+)
  barrier         h_i(y_i+) - (1 + T μ_ii) h_i(y_i) - T Σ_j μ_ij h_j(y_j) - T e^h
  barrier_init    h_i(y_i) - eps0                      on X_{I,i} x W_{I,i}
  barrier_unsafe  -h_i(y_i) - m_unsafe                 on (X_{U,i} n X_i) x W_i
  domain          (x_i+ - lo_i, hi_i - x_i+) - m_dom   (2n outputs; X_i = [lo_i, hi_i])
  init_level      b_i - V_i(x_i) - m_lvl               on X_{I,i}
  goal            V_i(x_i) - c_i - m_goal              on X_i minus int G_i

(with neighbourhood-input V, V_i(x_i) reads V_i(y_i) throughout: lyapunov then also
steps the neighbours, init_level ranges over X_{I,i} x W_{I,i}, goal over
(X_i minus int G_i) x W_{G,i}, the box of w_i once the neighbours are in their goal boxes)

with y_i = (x_i, w_i), u_i = pi_i(y_i), x_i+ = f_i + g_i u_i, neighbours'
successors from their own policies (or e+ = e + T d for the leader), and
c = (-Λ)^{-1} δ.  With guard=True the first four "on D" conditions
(lyapunov, barrier, domain, barrier_unsafe) are relaxed to max(out, g) with
g = max_j (V_j(x_j) - b_j) over the agents whose states are inputs: the
condition is only claimed where every such V_j <= b_j (the domain D).
See docs/theory.md for what the whole set proves.

Coefficients come from a source: :class:`FixedCoefficients` (numpy constants,
baked into the graph as Python floats: what is exported and verified) or
:class:`LiveCoefficients` (read from the CertificateNets parameters at every
forward, so training can differentiate through Λ, Υ, δ).
"""
from __future__ import annotations

import hashlib

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Dict, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn

from ..nets.factory import CertificateNets
from ..systems.base import Box, InterconnectedSystem
from .domains import (QueryLayout, barrier_layout, goal_complement_boxes, local_layout, lyapunov_layout,
                      sample_boxes, state_layout)
from .checks import goal_levels
from .modal import MODAL_KINDS, to_modal

if TYPE_CHECKING:  # spec is imported lazily in condition_spec
    from ..spec.spec import Spec  # noqa: F401

KINDS = ("lyapunov", "barrier", "barrier_init", "barrier_unsafe", "domain", "init_level", "goal")


@dataclass
class Margins:
    """Amounts subtracted from outputs (all >= 0).  e_V, e_h: the paper's Theorem 3
    error terms (0 for the exact discrete model); eps0: barrier level on the
    initial set; the rest are numerical safety margins of each condition."""

    e_V: float = 0.0
    e_h: float = 0.0
    eps0: float = 0.01
    unsafe: float = 0.0
    domain: float = 0.0
    init_level: float = 0.0
    goal: float = 0.0

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if v < 0:
                raise ValueError(f"margin {k} must be >= 0, got {v}")


@dataclass
class CertificateConfig:
    """How the conditions are built.  beta: domain levels b = beta * c (beta >= 1
    gives Λ b + δ = (1 - beta) δ <= 0); guard: restrict on-D conditions to
    {V <= b}; kinds: which conditions to build."""

    beta: float = 4.0
    guard: bool = True
    levels: str = "beta"        # "beta": b = beta c; "init": certificate.levels (b from X_I and S3);
                                # "fixed": b = level_values (constant while training; certify fills it in
                                # from the prior with the "init" rule when it is null)
    level_values: Optional[List[float]] = None
    init_factor: float = 1.05   # "init": b_i >= init_factor * max V_i on a lattice of X_I
    init_grid: int = 33         # "init": lattice points per dimension
    # goal level c_hat = goal_factor * c (>= c is all the theorem needs); > 1 keeps a
    # follower's level deep inside its goal box.  A list gives one factor per agent:
    # an upstream V_j that is large wherever agent j is far from its goal is what
    # pays for the coupling term of its successor (docs/training.md).
    goal_factor: Union[float, List[float]] = 1.0
    margins: Margins = field(default_factory=Margins)
    kinds: List[str] = field(default_factory=lambda: list(KINDS))
    # "modal": lyapunov / barrier / domain queries over modal coordinates of the
    # certified agents' states (certificate/modal.py; needs the modal vector V)
    coordinates: str = "state"
    # modal goal query: "inclusion" (the parallelogram {|y| <= c_hat} inside the goal box)
    # or "reach" (inside the goal box or some V component above its level; certificate/goal_reach.py)
    goal_form: str = "inclusion"
    # barrier query with the successor's concave kink split into two outputs (their minimum
    # is the barrier output exactly; BarrierInvariance.enable_split): needs a barrier prior
    # with a ``kink_form`` (the platoon's HeadwayPrior).  Off: the one-output graph that the
    # shipped benchmark was exported with.
    barrier_split: bool = False

    def __post_init__(self) -> None:
        if self.beta < 1.0:
            raise ValueError(f"beta must be >= 1 (Λ b + δ <= 0), got {self.beta}")
        gf = self.goal_factor if isinstance(self.goal_factor, (list, tuple)) else [self.goal_factor]
        if not gf or min(gf) < 1.0:
            raise ValueError(f"goal_factor must be >= 1 (c_hat >= c), got {self.goal_factor}")
        if self.coordinates not in ("state", "modal"):
            raise ValueError(f"coordinates must be 'state' or 'modal', got {self.coordinates!r}")
        if self.goal_form not in ("inclusion", "reach"):
            raise ValueError(f"goal_form must be 'inclusion' or 'reach', got {self.goal_form!r}")
        if self.levels not in ("beta", "init", "fixed"):
            raise ValueError(f"levels must be 'beta', 'init' or 'fixed', got {self.levels!r}")
        if self.level_values is not None and (self.levels != "fixed" or min(self.level_values) <= 0):
            raise ValueError(f"level_values needs levels 'fixed' and values > 0, got {self.level_values}")
        if self.levels == "init" and self.init_factor <= 1.0:
            raise ValueError(f"init_factor must be > 1, got {self.init_factor}")
        bad = [k for k in self.kinds if k not in KINDS]
        if bad:
            raise ValueError(f"unknown condition kinds {bad}; allowed {list(KINDS)}")

    def goal_factors(self, q: int) -> np.ndarray:
        """(q,) factors c_hat_i / c_i; a list must have one entry per agent."""
        if isinstance(self.goal_factor, (list, tuple)):
            if len(self.goal_factor) != q:
                raise ValueError(f"certificate.goal_factor has {len(self.goal_factor)} entries, "
                                 f"the system has {q} agents")
            return np.asarray(self.goal_factor, dtype=np.float64)
        return np.full(q, float(self.goal_factor))


# -- coefficient sources ------------------------------------------------------------
class FixedCoefficients:
    """Constant Λ, Υ (q, q), δ, b, c (q,) as float64 numpy arrays.

    c is the goal level used by the goal queries: (-Λ)^{-1} δ unless an explicit
    c_hat is given (any c_hat >= (-Λ)^{-1} δ is valid; checks.check_levels)."""

    def __init__(self, Lambda, Upsilon, delta, b, c_hat=None) -> None:
        self.Lambda = np.asarray(Lambda, dtype=np.float64)
        self.Upsilon = np.asarray(Upsilon, dtype=np.float64)
        self.delta = np.asarray(delta, dtype=np.float64).reshape(-1)
        self.b = np.asarray(b, dtype=np.float64).reshape(-1)
        self.c = goal_levels(self.Lambda, self.delta) if c_hat is None else \
            np.asarray(c_hat, dtype=np.float64).reshape(-1)
        q = self.Lambda.shape[0]
        for name in ("delta", "b", "c"):
            if getattr(self, name).shape != (q,):
                raise ValueError(f"{name} must have {q} entries, got shape {getattr(self, name).shape}")

    def get(self) -> Dict[str, np.ndarray]:
        return {"Lambda": self.Lambda, "Upsilon": self.Upsilon, "delta": self.delta, "b": self.b, "c": self.c}

    @staticmethod
    def scalar(v) -> float:
        return float(v)


class LiveCoefficients:
    """Reads Λ, Υ, δ from ``nets`` at each call; c = (-Λ)^{-1} δ, b = beta c
    (differentiable), or with ``level_rule`` (nets -> b numpy) a constant b from
    the current nets (the "init" rule; no gradient through b)."""

    def __init__(self, nets: CertificateNets, beta: float, level_rule=None, goal_factor=1.0) -> None:
        self.nets, self.beta, self.level_rule = nets, float(beta), level_rule
        gf = np.broadcast_to(np.asarray(goal_factor, dtype=np.float64), (nets.q,))
        self.goal_factor = np.repeat(gf, nets.m)  # one factor per agent, shared by its components
        self._b_key, self._b = None, None

    def get(self) -> Dict[str, torch.Tensor]:
        L = self.nets.Lambda.matrix()
        d = self.nets.delta()
        c = torch.linalg.solve(-L, d)
        if self.level_rule is None:
            b = self.beta * c
        else:
            # the rule costs a few ms; recompute only after the parameters changed
            # (optimiser steps bump each tensor's in-place version counter)
            key = tuple((id(p), p._version) for p in self.nets.parameters())
            if key != self._b_key:
                self._b_key, self._b = key, self.level_rule(self.nets)
            b = torch.as_tensor(self._b, dtype=c.dtype)
        gf = torch.as_tensor(self.goal_factor, dtype=c.dtype)
        return {"Lambda": L, "Upsilon": self.nets.Upsilon.matrix(), "delta": d, "b": b, "c": gf * c}

    @staticmethod
    def scalar(v):
        return v


def level_rule(system: InterconnectedSystem, cfg: CertificateConfig):
    """None for b = beta c, else a function nets -> b (q,) numpy (certificate.levels)."""
    if cfg.levels == "fixed":
        if cfg.level_values is None:
            raise ValueError("certificate.levels 'fixed' needs certificate.level_values (certify fills them in "
                             "from the prior)")
        b_fixed = np.asarray(cfg.level_values, dtype=np.float64)
        return lambda nets: b_fixed.copy()
    if cfg.levels != "init":
        return None
    from .levels import init_rule_levels

    def rule(nets: CertificateNets) -> np.ndarray:
        return init_rule_levels(system, nets, nets.Lambda.numpy(), nets.delta.numpy(), cfg.init_factor,
                                cfg.init_grid)
    return rule


def freeze_coefficients(nets: CertificateNets, beta: float, b: Optional[np.ndarray] = None,
                        c_hat: Optional[np.ndarray] = None) -> FixedCoefficients:
    """Current values of the nets' couplings as constants (b = beta c unless given;
    goal level c_hat = c unless given)."""
    L, U, d = nets.Lambda.numpy(), nets.Upsilon.numpy(), nets.delta.numpy()
    if b is None:
        b = beta * goal_levels(L, d)
    return FixedCoefficients(L, U, d, b, c_hat)


# -- modules -----------------------------------------------------------------------
def _max(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """max(a, b) with ReLU only (CROWN-friendly): b + relu(a - b)."""
    return b + torch.relu(a - b)


class ConditionModule(nn.Module):
    """Common plumbing: the system, the used nets (as submodules), the layout and
    the coefficient source.  Subclasses implement ``evaluate(z) -> (N, k)``;
    forward applies the optional input map first."""

    def __init__(self, system: InterconnectedSystem, nets: CertificateNets, i: int, layout: QueryLayout,
                 coeffs, margins: Margins, guard: bool) -> None:
        super().__init__()
        self.system, self.i, self.layout, self.coeffs, self.margins = system, i, layout, coeffs, margins
        self.guard = bool(guard)
        self.dt = float(system.dt)
        self.V = nn.ModuleDict({str(j): nets.V[j] for j in range(nets.q)})
        self.h = nn.ModuleDict({str(j): nets.h[j] for j in range(nets.q)})
        self.pi = nn.ModuleDict({str(j): nets.pi[j] for j in range(nets.q)})
        self.V_nbhd = bool(getattr(nets, "V_on_neighbourhood", False))
        self.m = int(getattr(nets, "m", 1))

    def comp_levels(self, j: int, v: torch.Tensor) -> List[tuple]:
        """[(component index, (N, 1) value)] for agent j's V components v (N, m)."""
        if self.m == 1:  # no slicing: keeps the exported graphs of scalar certificates unchanged
            return [(j, v)]
        return [(j * self.m + k, v[:, k:k + 1]) for k in range(self.m)]

    def Vv(self, j: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """V_j (N, m) at local state x and observation w (w unused for state-input V)."""
        return self.V[str(j)](torch.cat([x, w], dim=1) if self.V_nbhd else x)

    # helpers on the flat input
    def col(self, z: torch.Tensor, group: str) -> torch.Tensor:
        return z[:, self.layout.groups[group]]

    def nbr_states(self, z: torch.Tensor) -> List[torch.Tensor]:
        return [self.col(z, f"nbr{k}") for k in range(len(self.system.neighbours(self.i)))]

    def certified_nbrs(self) -> List[tuple]:
        """[(k, j)] for neighbour slot k holding certified agent j."""
        return [(k, nb.index) for k, nb in enumerate(self.system.neighbours(self.i)) if not nb.exogenous]

    def policy_step(self, j: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        u = self.pi[str(j)](torch.cat([x, w], dim=1))
        return self.system.step_local(j, x, w, u)

    def neighbour_successors(self, z: torch.Tensor, nst: List[torch.Tensor]) -> List[torch.Tensor]:
        """Each neighbour's next state: certified ones under their own policy (their
        observation is input group aux{k}), exogenous ones from the disturbance aux{k}."""
        sysm, nxt = self.system, []
        for k, nb in enumerate(sysm.neighbours(self.i)):
            aux = self.col(z, f"aux{k}")
            if nb.exogenous:
                nxt.append(sysm.exogenous_agents[nb.index].step(nst[k], aux))
            else:
                nxt.append(self.policy_step(nb.index, nst[k], aux))
        return nxt

    def apply_guard(self, out: torch.Tensor, levels: List[tuple], C) -> torch.Tensor:
        """out (N, k) -> max(out, g), g = max over (component index a, value) of
        V_a - b_a; C: the coefficient dict of this forward."""
        if not self.guard:
            return out
        g = None
        for j, vj in levels:
            gj = vj - self.coeffs.scalar(C["b"][j])
            g = gj if g is None else _max(g, gj)
        return _max(out, g)

    def _coef(self):
        return self.coeffs.get()

    def set_input_map(self, W: np.ndarray, offset: np.ndarray) -> None:
        """Inputs become y with z = W y + offset (a fixed linear change of
        coordinates, e.g. modal coordinates; certificate/modal.py)."""
        from ..nets.mlp import frozen

        self.in_W = frozen(torch.as_tensor(np.asarray(W, dtype=np.float64).T, dtype=torch.float32))
        self.in_b = frozen(torch.as_tensor(np.asarray(offset, dtype=np.float64), dtype=torch.float32))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if getattr(self, "in_W", None) is not None:
            z = z @ self.in_W + self.in_b
        return self.evaluate(z)


class LyapunovDecrease(ConditionModule):
    """One output per Lyapunov component of agent i (m outputs); with split_abs,
    two per component: rhs - rest - r and rhs - rest + r where V(x+) = rest + |r|
    (their minimum is exactly rhs - V(x+))."""

    split_abs = False

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.n_out = self.m

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        i, T, co, C, m = self.i, self.dt, self.coeffs, self._coef(), self.m
        x = self.col(z, "x")
        nst = self.nbr_states(z)
        w = self.system.observe(i, nst)
        x_next = self.policy_step(i, x, w)
        vi = self.Vv(i, x, w)
        if m == 1 and not self.split_abs:
            return self._scalar(z, x, w, nst, x_next, vi, C)
        levels = self.comp_levels(i, vi)
        nbr_v = []
        for k, j in self.certified_nbrs():
            # neighbourhood V_j also reads j's own observation (input group aux{k})
            vj = self.Vv(j, nst[k], self.col(z, f"aux{k}") if self.V_nbhd else None)
            nbr_v.append((j, vj))
            levels += self.comp_levels(j, vj)
        col = (lambda v, a: v) if m == 1 else (lambda v, a: v[:, a:a + 1])
        rows = []
        for a in range(m):
            ia = i * m + a
            r = col(vi, a) * (1.0 + T * co.scalar(C["Lambda"][ia][ia]))
            for bb in range(m):
                if bb != a:
                    r = r + col(vi, bb) * (T * co.scalar(C["Lambda"][ia][i * m + bb]))
            for j, vj in nbr_v:
                for bb in range(m):
                    r = r + col(vj, bb) * (T * co.scalar(C["Lambda"][ia][j * m + bb]))
            rows.append(r + T * co.scalar(C["delta"][ia]) - T * self.margins.e_V)
        rhs = rows[0] if m == 1 else torch.cat(rows, dim=1)
        w_next = self.system.observe(i, self.neighbour_successors(z, nst)) if self.V_nbhd else None
        if self.split_abs:
            r, rest = self.V[str(i)].split(torch.cat([x_next, w_next], dim=1) if self.V_nbhd else x_next)
            out = torch.cat([rhs - rest - r, rhs - rest + r], dim=1)
        else:
            out = rhs - self.Vv(i, x_next, w_next)
        return self.apply_guard(out, levels, C)

    def _scalar(self, z, x, w, nst, x_next, vi, C) -> torch.Tensor:
        """One component, unsplit: the original operation order (the exported
        graphs of scalar certificates and the shipped benchmark stay byte-identical)."""
        i, T, co = self.i, self.dt, self.coeffs
        rhs = vi * (1.0 + T * co.scalar(C["Lambda"][i][i]))
        levels = [(i, vi)]
        for k, j in self.certified_nbrs():
            vj = self.Vv(j, nst[k], self.col(z, f"aux{k}") if self.V_nbhd else None)
            rhs = rhs + vj * (T * co.scalar(C["Lambda"][i][j]))
            levels.append((j, vj))
        rhs = rhs + T * co.scalar(C["delta"][i]) - T * self.margins.e_V
        w_next = self.system.observe(i, self.neighbour_successors(z, nst)) if self.V_nbhd else None
        out = rhs - self.Vv(i, x_next, w_next)
        return self.apply_guard(out, levels, C)

    def enable_split(self) -> None:
        self.V[str(self.i)].check_split()
        self.split_abs = True
        self.n_out = 2 * self.m


class BarrierInvariance(ConditionModule):
    """One output h_i(y_i+) - (1 + T mu_ii) h_i(y_i) - T sum_j mu_ij h_j(y_j) - T e^h; with
    split_kink (:meth:`enable_split`) two outputs whose minimum is exactly that one."""

    n_out = 1
    split_kink = False

    def enable_split(self) -> None:
        """Write h_i(y_i+) = net(y+) + base(y+) - c relu(t(y+)) (c >= 0: the barrier prior's
        ``kink_form``) and -c relu(t) as min(0, -c t): the output becomes the two outputs
        rest + net(y+) + base(y+) and the same minus c t(y+), whose minimum is the one output
        (min(p, q) > 0 iff p > 0 and q > 0: the claim is unchanged).  Why: the successor's
        kink t(y+) = 0 (the platoon: v+ = v_pred+) cuts every box obliquely, and CROWN's
        chord over it, added to the relaxation of the current state's kink t(y) = 0 a
        step away, was what branch-and-bound paid for.  Measured on the designed
        certificate of configs/train_platoon.yaml (boxes, load-independent): barrier_1 / 2 / 3
        59 / 383 / 2306 boxes in one output, 743 for barrier_3 split alone, 24 / 98 / 180
        split with the flipped slopes its bab_hints ask for."""
        h = self.h[str(self.i)]
        prior = getattr(h, "prior", None)
        if prior is None or not callable(getattr(prior, "kink_form", None)) or not hasattr(h, "net"):
            raise ValueError(f"agent {self.i + 1}: certificate.barrier_split needs a barrier prior with "
                             f"kink_form (h = net + prior), got {type(prior).__name__}")
        if not float(prior.kink_coeff()) >= 0.0:
            raise ValueError(f"agent {self.i + 1}: barrier_split needs a kink coefficient >= 0, "
                             f"got {prior.kink_coeff()}")
        self.split_kink = True
        self.n_out = 2
        # the two rows share the current state's convex kink relu(t(y)): each prefers the
        # other lower slope of it, which one CROWN pass cannot give (verify.bab BabConfig.flip_slopes)
        self.bab_hints = {"flip_slopes": True}

    def _split_successor(self, y_next: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
        """(N, 2): h_i(y+) - rest written as min(p, p - c t(y+)) (see enable_split)."""
        h = self.h[str(self.i)]
        base, t = h.prior.kink_form(y_next)
        p = h.net(y_next) + base - rest
        return torch.cat([p, p - t * float(h.prior.kink_coeff())], dim=1)

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        i, T, co, C = self.i, self.dt, self.coeffs, self._coef()
        sysm = self.system
        x = self.col(z, "x")
        nst = self.nbr_states(z)
        w = sysm.observe(i, nst)
        x_next = self.policy_step(i, x, w)
        nxt, coupling, levels = [], None, []
        for k, nb in enumerate(sysm.neighbours(i)):
            aux = self.col(z, f"aux{k}")
            if nb.exogenous:
                nxt.append(sysm.exogenous_agents[nb.index].step(nst[k], aux))
            else:
                j = nb.index
                nxt.append(self.policy_step(j, nst[k], aux))
                term = self.h[str(j)](torch.cat([nst[k], aux], dim=1)) * (T * co.scalar(C["Upsilon"][i][j]))
                coupling = term if coupling is None else coupling + term
                levels += self.comp_levels(j, self.Vv(j, nst[k], aux))
        w_next = sysm.observe(i, nxt)
        hi_now = self.h[str(i)](torch.cat([x, w], dim=1))
        if self.split_kink:
            rest = hi_now * (1.0 + T * co.scalar(C["Upsilon"][i][i]))
            if coupling is not None:
                rest = rest + coupling
            out = self._split_successor(torch.cat([x_next, w_next], dim=1), rest + T * self.margins.e_h)
            levels = self.comp_levels(i, self.Vv(i, x, w)) + levels
            return self.apply_guard(out, levels, C)
        out = self.h[str(i)](torch.cat([x_next, w_next], dim=1)) - hi_now * (1.0 + T * co.scalar(C["Upsilon"][i][i]))
        if coupling is not None:
            out = out - coupling
        out = out - T * self.margins.e_h
        levels = self.comp_levels(i, self.Vv(i, x, w)) + levels
        return self.apply_guard(out, levels, C)


class BarrierInitial(ConditionModule):
    n_out = 1

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        y = torch.cat([self.col(z, "x"), self.col(z, "w")], dim=1)
        return self.h[str(self.i)](y) - self.margins.eps0


class BarrierUnsafe(ConditionModule):
    n_out = 1

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        x = self.col(z, "x")
        y = torch.cat([x, self.col(z, "w")], dim=1)
        out = -self.h[str(self.i)](y) - self.margins.unsafe
        w = self.col(z, "w") if self.V_nbhd else None
        return self.apply_guard(out, self.comp_levels(self.i, self.Vv(self.i, x, w)), self._coef())


class _BoxOutputs(ConditionModule):
    """Outputs (x_d - lo_d, hi_d - x_d) per dimension of a box given by ``box_of``."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        box = self.box_of()
        self.lo = [float(v) for v in box.lo]
        self.hi = [float(v) for v in box.hi]
        self.n_out = 2 * len(self.lo)

    def box_of(self) -> Box:
        raise NotImplementedError

    def inside(self, x: torch.Tensor) -> torch.Tensor:
        # plain constants (no buffers): see nets.mlp.frozen
        cols = []
        for d in range(len(self.lo)):
            cols.append(x[:, d:d + 1] - self.lo[d])
            cols.append(self.hi[d] - x[:, d:d + 1])
        return torch.cat(cols, dim=1)


class DomainInvariance(_BoxOutputs):
    def box_of(self) -> Box:
        return self.system.operating_box(self.i)

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        x, w = self.col(z, "x"), self.col(z, "w")
        xn = self.policy_step(self.i, x, w)
        out = self.inside(xn) - self.margins.domain
        return self.apply_guard(out, self.comp_levels(self.i, self.Vv(self.i, x, w)), self._coef())


class InitialLevel(ConditionModule):
    """b_a - V_a for each component a of agent i (m outputs)."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.n_out = self.m

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        v = self.Vv(self.i, self.col(z, "x"), self.col(z, "w") if self.V_nbhd else None)
        C, i, m = self._coef(), self.i, self.m
        if m == 1:
            return self.coeffs.scalar(C["b"][i]) - v - self.margins.init_level
        cols = [self.coeffs.scalar(C["b"][i * m + a]) - v[:, a:a + 1] for a in range(m)]
        return torch.cat(cols, dim=1) - self.margins.init_level


class GoalLevel(ConditionModule):
    """max over components a of V_a - c_a (outside the goal box some component
    must exceed its goal level)."""
    n_out = 1

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        v = self.Vv(self.i, self.col(z, "x"), self.col(z, "w") if self.V_nbhd else None)
        C, i, m = self._coef(), self.i, self.m
        if m == 1:
            return v - self.coeffs.scalar(C["c"][i]) - self.margins.goal
        out = None
        for a in range(m):
            t = v[:, a:a + 1] - self.coeffs.scalar(C["c"][i * m + a])
            out = t if out is None else _max(out, t)
        return out - self.margins.goal


class GoalInclusion(_BoxOutputs):
    """Goal query in modal coordinates: every x(y) with |y_k| <= c_hat_k lies in the
    open goal box (outputs x_d - lo_d and hi_d - x_d, minus m_goal).  Since
    V_k >= |y_k|, {V_i <= c_hat_i} is inside that parallelogram, so this implies
    the state-coordinate goal query's claim (certificate/modal.py)."""

    def box_of(self) -> Box:
        return self.system.goal_box(self.i)

    def evaluate(self, z: torch.Tensor) -> torch.Tensor:
        return self.inside(self.col(z, "x")) - self.margins.goal


# -- condition objects ------------------------------------------------------------
@dataclass
class Condition:
    """One local query.  agent: 0-based index; boxes: input disjunction as (lo, hi)
    float64 pairs; holds iff every module output is > 0 on every box."""

    name: str
    kind: str
    agent: int
    module: ConditionModule
    boxes: List[tuple]
    input_names: List[str]

    @property
    def n_in(self) -> int:
        return len(self.input_names)

    @property
    def n_out(self) -> int:
        return int(self.module.n_out)

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        return self.module(z)

    @staticmethod
    def holds(y: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """(N,) bool: all outputs > tol (tol > 0 asks for extra slack)."""
        return torch.all(y > tol, dim=1)

    def violation(self, z: torch.Tensor) -> torch.Tensor:
        """(N,) amount by which the condition fails: relu(-min_j y_j) (0 when it holds)."""
        return torch.relu(-self.module(z).min(dim=1).values)

    def sample(self, n: int, generator: Optional[torch.Generator] = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """n inputs from the boxes (volume-weighted), (n, n_in)."""
        return sample_boxes([Box(lo, hi) for lo, hi in self.boxes], n, generator, dtype)

    def fingerprint_material(self) -> bytes:
        """Every number the frozen module computes with, for the one query fingerprint
        (corwa_crown.certificate.query): the name, margins and guard, the system's
        constants, the nets of this agent and of the certified agents it reads (weights
        and prior constants), its coupling rows, delta_i and the levels b, c of those
        agents.  Other agents' nets are left out, so a proof survives their training."""
        from .query import _plain, module_material

        mod = self.module
        h = hashlib.sha256()
        h.update(f"{self.name}|{self.kind}|{mod.guard}|{sorted(vars(mod.margins).items())}|".encode())
        h.update(str(_plain(mod.system)).encode())
        deps = [self.agent] + [nb.index for nb in mod.system.neighbours(self.agent) if not nb.exogenous]
        for j in deps:
            for k in ("V", "h", "pi"):
                h.update(module_material(getattr(mod, k)[str(j)]))
        C = mod.coeffs.get()
        arr = lambda v: np.asarray(v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v, dtype=np.float64)
        i, m = self.agent, int(getattr(mod, "m", 1))
        comps = lambda js: [j * m + k for j in js for k in range(m)]
        h.update(arr(C["Lambda"])[comps([i])].tobytes())
        h.update(arr(C["Upsilon"])[i].tobytes())
        h.update(arr(C["delta"])[comps([i])].tobytes())
        for key in ("b", "c"):
            h.update(arr(C[key])[comps(deps)].tobytes())
        return h.digest()


def condition_spec(cond: Condition) -> "Spec":
    """The VNN-LIB style spec "every output > 0 on every box" (violation: some y_j <= 0)."""
    from .query import query_spec

    return query_spec(cond)


def build_conditions(system: InterconnectedSystem, nets: CertificateNets,
                     config: Optional[CertificateConfig] = None, live: bool = False,
                     b: Optional[np.ndarray] = None, c: Optional[np.ndarray] = None) -> List[Condition]:
    """All local queries of all agents, in agent-major order.

    live=False freezes Λ, Υ, δ (and b = beta c, goal level c = (-Λ)^{-1} δ, unless
    ``b`` / ``c`` are given) into the modules as constants (for export and
    verification); live=True reads them from ``nets`` at each forward (for
    training; b = beta c, differentiable)."""
    cfg = config or CertificateConfig()
    if live:
        if b is not None or c is not None:
            raise ValueError("live coefficients use the config's level rule; pass b / c only with live=False")
        coeffs = LiveCoefficients(nets, cfg.beta, level_rule(system, cfg), cfg.goal_factors(system.q))
    else:
        if b is None and cfg.levels in ("init", "fixed"):
            b = level_rule(system, cfg)(nets)
        gf = np.repeat(cfg.goal_factors(system.q), getattr(nets, "m", 1))
        if c is None and np.any(gf != 1.0):
            c = gf * goal_levels(nets.Lambda.numpy(), nets.delta.numpy())
        coeffs = freeze_coefficients(nets, cfg.beta, b, c)
    m, g = cfg.margins, cfg.guard
    out: List[Condition] = []
    for i in range(system.q):
        nb = bool(getattr(nets, "V_on_neighbourhood", False))
        if nb:
            # V_i(y_i): the Lyapunov query needs y_i+, hence the predecessor's policy
            # (barrier layout); level and goal queries range over w_i as well.  The goal
            # query's w_i box is where w_i lies once every neighbour is in its goal box
            # (theory.md section 4, reach: induction along the chain).
            lay_ly = barrier_layout(system, i)
            lay_il = local_layout(system, i, [system.initial_box(i)], [system.initial_observation_box(i)])
            lay_goal = local_layout(system, i, goal_complement_boxes(system, i), [system.goal_observation_box(i)])
        else:
            lay_ly = lyapunov_layout(system, i)
            lay_il = state_layout(system, i, [system.initial_box(i)])
            lay_goal = state_layout(system, i, goal_complement_boxes(system, i))
        lays = {
            "lyapunov": (LyapunovDecrease, lay_ly, g),
            "barrier": (BarrierInvariance, barrier_layout(system, i), g),
            "barrier_init": (BarrierInitial, local_layout(system, i, [system.initial_box(i)],
                                                          [system.initial_observation_box(i)]), False),
            "barrier_unsafe": (BarrierUnsafe, local_layout(system, i, system.unsafe_boxes(i),
                                                           [system.observation_box(i)]), g),
            "domain": (DomainInvariance, local_layout(system, i, [system.operating_box(i)],
                                                      [system.observation_box(i)]), g),
            "init_level": (InitialLevel, lay_il, False),
            "goal": (GoalLevel, lay_goal, False),
        }
        for kind in cfg.kinds:
            cls, lay, guard = lays[kind]
            mod = cls(system, nets, i, lay, coeffs, m, guard)
            if cfg.coordinates == "modal" and kind == "goal":
                lay = state_layout(system, i, [system.goal_box(i)])  # placeholder box, replaced below
                if cfg.goal_form == "reach":
                    from .goal_reach import GoalReach
                    mod = GoalReach(system, nets, i, lay, coeffs, m, False)
                else:
                    mod = GoalInclusion(system, nets, i, lay, coeffs, m, False)
            if kind == "barrier" and cfg.barrier_split:
                mod.enable_split()
            cond = Condition(f"{kind}_{i + 1}", kind, i, mod, lay.pairs(), lay.names)
            if cfg.coordinates == "modal" and (kind in MODAL_KINDS or kind == "goal"):
                lv = coeffs.get()["c" if kind == "goal" else "b"]
                lv = lv.detach().cpu().numpy() if isinstance(lv, torch.Tensor) else lv
                to_modal(cond, system, nets, lay, lv)
            out.append(cond)
    return out
