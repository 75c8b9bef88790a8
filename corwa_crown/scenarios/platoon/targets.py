"""Target platoons for reuse: the plain chain, and variants a reuse must refuse.

:class:`PlatoonTarget` is a :class:`PlatoonSystem` with optional

* per-follower overrides (0-based index -> fields ``dt``, ``u_max``, ``s_min``,
  ``operating``, ``initial``, ``goal`` as in :class:`PlatoonConfig`), e.g. one
  truck with weaker brakes (u_max) or a slower control loop (dt);
* ``topology="ring"``: vehicles on a circular road, follower 1 follows follower
  N instead of the leader (s_1+ = s_1 + T_1 (v_N - v_1)); there is no leader;
* ``extra``: extra readings (i, j): follower i additionally measures follower
  j's speed (w_i becomes (v_pred, v_j, ...)); its dynamics still use v_pred.

Overrides are stored sparsely, so a 10^5-vehicle target costs O(#overrides).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ...systems.base import Box, ExogenousAgent, Neighbour
from .system import PlatoonConfig, PlatoonSystem, StateBoxConfig

_FIELDS = ("dt", "u_max", "s_min", "operating", "initial", "goal")


class PlatoonTarget(PlatoonSystem):
    def __init__(self, cfg: PlatoonConfig, overrides: Optional[Dict[int, dict]] = None,
                 topology: str = "chain", extra: Sequence[Tuple[int, int]] = ()) -> None:
        super().__init__(cfg)
        if topology not in ("chain", "ring"):
            raise ValueError(f"topology must be 'chain' or 'ring', got {topology!r}")
        self.topology = topology
        self._boxes: Dict[tuple, Box] = {}
        self.overrides: Dict[int, dict] = {}
        for i, ov in (overrides or {}).items():
            self._check_agent(int(i))
            bad = sorted(set(ov) - set(_FIELDS))
            if bad:
                raise ValueError(f"override of follower {int(i) + 1}: unknown field(s) {bad}; allowed {list(_FIELDS)}")
            ov = dict(ov)
            for k in ("operating", "initial", "goal"):
                if k in ov and not isinstance(ov[k], StateBoxConfig):
                    ov[k] = StateBoxConfig(**ov[k])
            if "dt" in ov and not ov["dt"] > 0 or "u_max" in ov and not ov["u_max"] > 0:
                raise ValueError(f"override of follower {int(i) + 1}: dt and u_max must be > 0")
            self.overrides[int(i)] = ov
        self.extra: Dict[int, List[int]] = {}
        for i, j in extra:
            self._check_agent(int(i))
            self._check_agent(int(j))
            if int(i) == int(j):
                raise ValueError(f"extra reading ({i}, {j}): an agent cannot read itself")
            self.extra.setdefault(int(i), []).append(int(j))

    # per-agent parameters -------------------------------------------------------
    def _get(self, i: int, key: str):
        ov = self.overrides.get(i)
        if ov is not None and key in ov:
            return ov[key]
        return getattr(self.cfg, key)

    def agent_dt(self, i: int) -> float:
        return float(self._get(i, "dt"))

    def _pred(self, i: int) -> Optional[int]:
        """Certified predecessor of i (None: the leader)."""
        if i > 0:
            return i - 1
        return self.q - 1 if self.topology == "ring" else None

    # structure ---------------------------------------------------------------
    def neighbours(self, i: int) -> Sequence[Neighbour]:
        self._check_agent(i)
        p = self._pred(i)
        first = [Neighbour(0, exogenous=True)] if p is None else [Neighbour(p)]
        return first + [Neighbour(j) for j in self.extra.get(i, [])]

    @property
    def exogenous_agents(self) -> Sequence[ExogenousAgent]:
        return [] if self.topology == "ring" else [self.leader_agent]

    def obs_dim(self, i: int) -> int:
        return 1 + len(self.extra.get(i, []))

    def obs_labels(self, i: int) -> List[str]:
        p = self._pred(i)
        return [f"v_{0 if p is None else p + 1}"] + [f"v_{j + 1}" for j in self.extra.get(i, [])]

    def observe(self, i: int, nbr_states: Sequence[torch.Tensor]) -> torch.Tensor:
        p = self._pred(i)
        cols = [nbr_states[0][:, 0:1] if p is None else nbr_states[0][:, 1:2]]
        cols += [s[:, 1:2] for s in nbr_states[1:]]
        return torch.cat(cols, dim=1)

    # dynamics (w[:, 0] is v_pred) ------------------------------------------------
    def f(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        T = self.agent_dt(i)
        return torch.cat([x[:, 0:1] + T * (w[:, 0:1] - x[:, 1:2]), x[:, 1:2]], dim=1)

    def g(self, i: int, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        gm = torch.zeros((x.shape[0], 2, 1), dtype=x.dtype, device=x.device)
        gm[:, 1, 0] = self.agent_dt(i)
        return gm

    def step_local(self, i: int, x: torch.Tensor, w: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        T = self.agent_dt(i)
        s, v = x[:, 0:1], x[:, 1:2]
        return torch.cat([s + T * (w[:, 0:1] - v), v + T * u], dim=1)

    def clip_control(self, u: torch.Tensor) -> torch.Tensor:
        """u (B, q, 1) clipped to each follower's [-u_max, u_max] (vectorised)."""
        um = torch.full((self.q,), float(self.cfg.u_max), dtype=u.dtype)
        for i, ov in self.overrides.items():
            if "u_max" in ov:
                um[i] = float(ov["u_max"])
        um = um.reshape(1, -1, 1)
        return torch.max(torch.min(u, um), -um)

    def step(self, x: torch.Tensor, e: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """As PlatoonSystem.step with per-agent dt / u_max; in a ring e is ignored."""
        if x.dim() != 3 or x.shape[1:] != (self.q, 2):
            raise ValueError(f"x must be (B, {self.q}, 2), got {tuple(x.shape)}")
        if u.dim() == 3:
            u = u[..., 0]
        u = self.clip_control(u.unsqueeze(-1))[..., 0]
        v = x[:, :, 1]
        if self.topology == "ring":
            v_pred = torch.roll(v, 1, dims=1)
        else:
            v_pred = torch.cat([self._as_col(e, x), v[:, :-1]], dim=1)
        dt = torch.full((self.q,), self.dt, dtype=x.dtype)
        for i in self.overrides:
            dt[i] = self.agent_dt(i)
        return torch.stack([x[:, :, 0] + dt * (v_pred - v), v + dt * u], dim=2)

    # domains (memoised: a 10^5-vehicle target shares a handful of Box objects) ------
    def _memo(self, key: tuple, make):
        box = self._boxes.get(key)
        if box is None:
            box = self._boxes[key] = make()
        return box

    def _okey(self, j: int, name: str):
        """Which config a field of agent j comes from: j if overridden, else None."""
        return j if name in self.overrides.get(j, {}) else None

    def operating_box(self, i: int) -> Box:
        k = self._okey(i, "operating")
        return self._op if k is None else self._memo(("op", k), lambda: self.overrides[i]["operating"].box())

    def initial_box(self, i: int) -> Box:
        k = self._okey(i, "initial")
        return self._ini if k is None else self._memo(("ini", k), lambda: self.overrides[i]["initial"].box())

    def goal_box(self, i: int) -> Box:
        k = self._okey(i, "goal")
        return self._goal if k is None else self._memo(("goal", k), lambda: self.overrides[i]["goal"].box())

    def unsafe_boxes(self, i: int) -> List[Box]:
        def make() -> Box:
            op = self.operating_box(i)
            return Box(np.array([op.lo[0], op.lo[1]]), np.array([float(self._get(i, "s_min")), op.hi[1]]))
        return [self._memo(("unsafe", self._okey(i, "operating"), self._okey(i, "s_min")), make)]

    def _vrange(self, j: int, name: str) -> Box:
        src = self.operating_box if name == "operating" else self.initial_box
        return self._memo(("v", name, self._okey(j, name)), lambda: Box(src(j).lo[1:2], src(j).hi[1:2]))

    def _wbox(self, i: int, name: str) -> Box:
        p = self._pred(i)
        ex = tuple(self._okey(j, name) for j in self.extra.get(i, []))
        def make() -> Box:
            lead = self.leader_agent.state_box if name == "operating" else self.leader_agent.initial_box
            parts = [lead if p is None else self._vrange(p, name)]
            parts += [self._vrange(j, name) for j in self.extra.get(i, [])]
            return parts[0] if len(parts) == 1 else Box.product(parts)
        key = ("w", name, "leader" if p is None else self._okey(p, name), len(ex), ex)
        return self._memo(key, make)

    def observation_box(self, i: int) -> Box:
        self._check_agent(i)
        return self._wbox(i, "operating")

    def initial_observation_box(self, i: int) -> Box:
        self._check_agent(i)
        return self._wbox(i, "initial")

    def control_box(self, i: int) -> Box:
        um = float(self._get(i, "u_max"))
        return self._memo(("u", um), lambda: Box(np.array([-um]), np.array([um])))


def transferred_controller(source, target: PlatoonSystem, phi: np.ndarray):
    """Controller (x (B, N, 2), v0 (B,)) -> u (B, N) for corwa_crown.scenarios.platoon.sim.rollout:
    target follower k applies source policy pi_{phi(k)} to (s_k, v_k, v_pred).
    Agents sharing a source policy are evaluated in one batch.  Needs
    ``source.nets``; chain or ring PlatoonSystem targets without extra readings."""
    if source.nets is None:
        raise ValueError("the source certificate carries no nets; cannot run transferred controllers")
    if getattr(target, "extra", None):
        raise ValueError("transferred_controller supports chain/ring targets without extra readings")
    ring = getattr(target, "topology", "chain") == "ring"
    pis = source.nets.pi
    dtype = next(source.nets.parameters()).dtype
    groups = [(int(m), torch.as_tensor(np.flatnonzero(phi == m))) for m in np.unique(phi)]

    def ctrl(x: torch.Tensor, v0: torch.Tensor) -> torch.Tensor:
        x = x.to(dtype)
        v = x[:, :, 1]
        vp = torch.roll(v, 1, dims=1) if ring else torch.cat([v0.to(dtype).reshape(-1, 1), v[:, :-1]], dim=1)
        y = torch.stack([x[:, :, 0], v, vp], dim=2)  # (B, N, 3)
        u = torch.empty(v.shape, dtype=dtype)
        with torch.no_grad():
            for m, idx in groups:
                yy = y[:, idx, :].reshape(-1, 3)
                u[:, idx] = pis[m](yy).reshape(x.shape[0], idx.numel())
        return u.to(torch.float64)

    return ctrl
