"""Generic interface for discrete-time interconnected (multi-agent) systems.

Agents i = 0..q-1 (0-based in code; docs call them 1..q) are *certified* agents
with local state x_i in R^n and control u_i in R^m.  Agent i sees a neighbourhood
signal w_i = observe(i, states of its neighbours), and its local dynamics are
control-affine in discrete time:

    x_i+ = f_i(x_i, w_i) + g_i(x_i, w_i) u_i              (period dt seconds)

A neighbour is either another certified agent or an *exogenous* agent (e.g. a
platoon leader) whose state e moves as e+ = step(e, d) under a bounded
disturbance d.  Exogenous agents are not controlled or certified; their state and
disturbance ranges enter the certified agents' queries as input boxes.

All domains are boxes (:class:`Box`).  Everything torch-facing is batched over the
leading dimension and written with ops that CROWN bounds well (slicing, cat, +, -,
* by constants) so condition modules can call it unchanged.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import List, Sequence

import numpy as np
import torch


@dataclass(frozen=True)
class Box:
    """Axis-aligned closed box [lo, hi] in R^d; lo, hi are (d,) float64 arrays."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=np.float64).reshape(-1)
        hi = np.asarray(self.hi, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape:
            raise ValueError(f"box bounds have shapes {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box bounds must be finite")
        bad = np.where(lo > hi)[0]
        if bad.size:
            k = int(bad[0])
            raise ValueError(f"box has lo > hi in dimension {k}: {lo[k]} > {hi[k]}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @property
    def dim(self) -> int:
        return int(self.lo.shape[0])

    @property
    def width(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def centre(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    def contains(self, x: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(N,) bool for points x (N, d) (or a single (d,) point -> (1,))."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        return np.all((x >= self.lo - tol) & (x <= self.hi + tol), axis=1)

    def contains_box(self, other: "Box", tol: float = 0.0) -> bool:
        return bool(np.all(other.lo >= self.lo - tol) and np.all(other.hi <= self.hi + tol))

    def intersect(self, other: "Box") -> "Box | None":
        lo = np.maximum(self.lo, other.lo)
        hi = np.minimum(self.hi, other.hi)
        return Box(lo, hi) if np.all(lo <= hi) else None

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """n uniform points, (n, d) torch tensor."""
        u = torch.rand((n, self.dim), generator=generator, dtype=torch.float64)
        lo = torch.as_tensor(self.lo)
        return (lo + u * torch.as_tensor(self.width)).to(dtype)

    @staticmethod
    def product(boxes: Sequence["Box"]) -> "Box":
        """Cartesian product: concatenated bounds."""
        return Box(np.concatenate([b.lo for b in boxes]), np.concatenate([b.hi for b in boxes]))

    def minus_interior(self, inner: "Box") -> List["Box"]:
        """Closed boxes whose union is ``self`` minus the open interior of ``inner``.

        For each dimension d: the slab below inner.lo[d] and the slab above
        inner.hi[d] (each spanning ``self`` in all other dimensions); at most 2d
        boxes, empty slabs (inner touching self's face) are dropped.  If ``inner``
        does not lie inside ``self`` it is clipped to ``self`` first.
        """
        clip = self.intersect(inner)
        if clip is None:
            return [self]
        out: List[Box] = []
        for d in range(self.dim):
            if clip.lo[d] > self.lo[d]:
                hi = self.hi.copy()
                hi[d] = clip.lo[d]
                out.append(Box(self.lo.copy(), hi))
            if clip.hi[d] < self.hi[d]:
                lo = self.lo.copy()
                lo[d] = clip.hi[d]
                out.append(Box(lo, self.hi.copy()))
        return out

    def as_pair(self) -> tuple:
        return (self.lo.copy(), self.hi.copy())


@dataclass(frozen=True)
class Neighbour:
    """One neighbour of a certified agent: ``index`` into the certified agents
    (exogenous=False) or into the exogenous agents (exogenous=True)."""

    index: int
    exogenous: bool = False


class ExogenousAgent(abc.ABC):
    """An uncontrolled agent with state e (dim n_e) and disturbance d (dim n_d).

    Assumption used by every certificate: e stays in ``state_box`` for all time and
    d in ``disturbance_box`` (the profile generating e must respect both)."""

    name: str
    state_dim: int
    disturbance_dim: int
    state_box: Box
    initial_box: Box
    disturbance_box: Box

    @abc.abstractmethod
    def step(self, e: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """e (N, n_e), d (N, n_d) -> e+ (N, n_e)."""


class InterconnectedSystem(abc.ABC):
    """Discrete-time interconnected control-affine system (see module docstring).

    Subclasses define dimensions, neighbourhoods, local dynamics, domains and a
    nominal controller.  Shapes: x (B, q, n), exogenous states e (B, n_exo_total)
    (concatenated in exogenous-agent order), u (B, q, m).
    """

    #: number of certified agents, state dim, control dim, sampling period [s]
    q: int
    state_dim: int
    control_dim: int
    dt: float

    # -- structure ---------------------------------------------------------
    @abc.abstractmethod
    def neighbours(self, i: int) -> Sequence[Neighbour]:
        """Neighbours of certified agent i, in the order ``observe`` expects."""

    @property
    @abc.abstractmethod
    def exogenous_agents(self) -> Sequence[ExogenousAgent]:
        """The uncontrolled agents (possibly empty)."""

    @abc.abstractmethod
    def obs_dim(self, i: int) -> int:
        """Dimension of the neighbourhood signal w_i."""

    @abc.abstractmethod
    def observe(self, i: int, nbr_states: Sequence[torch.Tensor]) -> torch.Tensor:
        """w_i (N, obs_dim(i)) from the neighbours' states, listed as ``neighbours(i)``
        (certified: (N, n); exogenous: (N, n_e))."""

    # -- local dynamics ----------------------------------------------------
    @abc.abstractmethod
    def f(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Drift part of x_i+: (N, n)."""

    @abc.abstractmethod
    def g(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Input matrix of x_i+: (N, n, m)."""

    def step_local(self, i: int, x: torch.Tensor, w: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x_i+ = f + g u for x (N, n), w (N, obs_dim), u (N, m) -> (N, n).

        Subclasses with constant g should override this with a form free of
        batched matmuls (CROWN bounds products of two perturbed tensors loosely)."""
        return self.f(i, x, w) + torch.bmm(self.g(i, x, w), u.unsqueeze(-1)).squeeze(-1)

    # -- domains -----------------------------------------------------------
    @abc.abstractmethod
    def operating_box(self, i: int) -> Box:
        """X_i: where agent i's conditions are checked (state space, dim n)."""

    @abc.abstractmethod
    def initial_box(self, i: int) -> Box:
        """X_{I,i}: initial states of agent i (inside X_i)."""

    @abc.abstractmethod
    def goal_box(self, i: int) -> Box:
        """G_i: goal set of agent i (contains the equilibrium)."""

    @abc.abstractmethod
    def unsafe_boxes(self, i: int) -> List[Box]:
        """X_{U,i} intersected with X_i, as closed boxes in x_i space."""

    @abc.abstractmethod
    def observation_box(self, i: int) -> Box:
        """A box containing w_i whenever every neighbour's state is in its domain
        (certified: operating box; exogenous: its state box)."""

    @abc.abstractmethod
    def initial_observation_box(self, i: int) -> Box:
        """A box containing w_i at time 0 (neighbours in their initial boxes)."""

    def goal_observation_box(self, i: int) -> Box:
        """A box containing w_i whenever every certified neighbour is in its goal box
        (exogenous neighbours: their state box).  Needed only by neighbourhood-input
        Lyapunov functions, whose goal query ranges over w_i."""
        raise NotImplementedError(f"{type(self).__name__} does not define goal_observation_box")

    @abc.abstractmethod
    def control_box(self, i: int) -> Box:
        """U_i (dim m)."""

    @abc.abstractmethod
    def equilibrium(self, i: int) -> np.ndarray:
        """x_i* (n,), the point V_i vanishes at."""

    # -- control -------------------------------------------------------------
    @abc.abstractmethod
    def equilibrium_observation(self, i: int) -> np.ndarray:
        """w_i (obs_dim(i),) when every agent sits at its equilibrium (used to anchor
        policies); systems without a single equilibrium need not define it."""
        raise NotImplementedError(f"{type(self).__name__} defines no equilibrium observation")

    def nominal_local(self, i: int, y: torch.Tensor) -> torch.Tensor:
        """Nominal decentralised law of agent i on y = (x_i, w_i) (N, n + obs_dim) -> u (N, m) in U_i."""

    def nominal_control(self, x: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        """Nominal controls for all agents: x (B, q, n), e (B, n_exo_total) -> u (B, q, m)."""
        ws = self.observations(x, e)
        return torch.stack([self.nominal_local(i, torch.cat([x[:, i, :], ws[i]], dim=1))
                            for i in range(self.q)], dim=1)

    # -- global step -----------------------------------------------------------
    def exogenous_slices(self) -> List[slice]:
        """Column slices of each exogenous agent's state inside e (B, n_exo_total)."""
        out, k = [], 0
        for a in self.exogenous_agents:
            out.append(slice(k, k + a.state_dim))
            k += a.state_dim
        return out

    def neighbour_states(self, i: int, x: torch.Tensor, e: torch.Tensor) -> List[torch.Tensor]:
        """States of agent i's neighbours from the global x (B, q, n), e (B, n_exo)."""
        sl = self.exogenous_slices()
        return [e[:, sl[nb.index]] if nb.exogenous else x[:, nb.index, :] for nb in self.neighbours(i)]

    def observations(self, x: torch.Tensor, e: torch.Tensor) -> List[torch.Tensor]:
        """[w_i (B, obs_dim(i)) for each agent i]."""
        return [self.observe(i, self.neighbour_states(i, x, e)) for i in range(self.q)]

    def clip_control(self, u: torch.Tensor) -> torch.Tensor:
        """Actuator saturation: u (B, q, m) clipped to each U_i."""
        lo = torch.stack([torch.as_tensor(self.control_box(i).lo, dtype=u.dtype) for i in range(self.q)])
        hi = torch.stack([torch.as_tensor(self.control_box(i).hi, dtype=u.dtype) for i in range(self.q)])
        return torch.max(torch.min(u, hi.to(u.device)), lo.to(u.device))

    def step(self, x: torch.Tensor, e: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Certified agents' next state x+ (B, q, n); controls are saturated to U first.

        The exogenous agents' next state comes from their profiles, not from here."""
        u = self.clip_control(u)
        ws = self.observations(x, e)
        return torch.stack([self.step_local(i, x[:, i, :], ws[i], u[:, i, :]) for i in range(self.q)], dim=1)
