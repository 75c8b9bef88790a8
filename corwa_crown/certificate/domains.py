"""Input layouts and boxes of the local certificate queries.

Every query of agent i takes a flat input z (N, n_in) made of named column
groups; a :class:`QueryLayout` records the groups (name -> slice) and the list
of input boxes (an input disjunction).  Agent indices are 0-based here; labels
and names use 1-based follower numbers (the leader is 0), e.g. "v_0" is the
leader speed, "a_0" its acceleration.

Layouts (n = state dim; platoon sizes in brackets, follower 1 | followers >= 2):
  lyapunov  x_i, then each neighbour's state       [3 | 4]   box X_i x X_j (or leader speed box)
  barrier   x_i, each neighbour's state, then each neighbour's w_j (certified) or
            disturbance d_j (exogenous)                [4 | 5]   X_i x X_j x W_j (or V0 x A0)
  local     y_i = (x_i, w_i)                            [3]       X_i x W_i  (domain invariance)
  initial_local  (x_i, w_i) on X_{I,i} x W_{I,i}        [3]       barrier >= eps0
  unsafe    (x_i, w_i) on (X_{U,i} n X_i) x W_i         [3]
  state     x_i on X_{I,i} (level check) or X_i minus int G_i (goal check, <= 2n boxes)  [2]
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Sequence

import numpy as np

from ..systems.base import Box, InterconnectedSystem


@dataclass
class QueryLayout:
    """names: one label per input column; groups: group name -> column slice;
    boxes: input boxes (each Box of dim n_in)."""

    names: List[str]
    groups: Dict[str, slice]
    boxes: List[Box]

    @property
    def n_in(self) -> int:
        return len(self.names)

    def pairs(self) -> List[tuple]:
        return [b.as_pair() for b in self.boxes]


class _Builder:
    def __init__(self) -> None:
        self.names: List[str] = []
        self.groups: Dict[str, slice] = {}
        self.parts: List[List[Box]] = []  # per group: alternative boxes (product over groups)

    def add(self, group: str, labels: Sequence[str], boxes: Sequence[Box]) -> None:
        k = len(self.names)
        for b in boxes:
            if b.dim != len(labels):
                raise ValueError(f"group {group}: box dim {b.dim} != {len(labels)} labels")
        self.names += list(labels)
        self.groups[group] = slice(k, k + len(labels))
        self.parts.append(list(boxes))

    def build(self) -> QueryLayout:
        combos: List[List[Box]] = [[]]
        for alts in self.parts:
            combos = [c + [a] for c in combos for a in alts]
        return QueryLayout(self.names, self.groups, [Box.product(c) for c in combos])


def state_labels(system: InterconnectedSystem, i: int) -> List[str]:
    base = getattr(system, "state_labels", None) or [f"x{d}" for d in range(system.state_dim)]
    return [f"{b}_{i + 1}" for b in base]


def _exo_labels(system: InterconnectedSystem, k: int, kind: str) -> List[str]:
    """Labels of exogenous agent k's state or disturbance (system may name them)."""
    a = system.exogenous_agents[k]
    if kind == "state":
        return list(getattr(a, "state_labels", None) or [f"e{d}_x{k}" for d in range(a.state_dim)])
    return list(getattr(a, "disturbance_labels", None) or [f"d{d}_x{k}" for d in range(a.disturbance_dim)])


def _obs_labels(system: InterconnectedSystem, i: int) -> List[str]:
    fn = getattr(system, "obs_labels", None)
    return list(fn(i)) if fn is not None else [f"w{d}_{i + 1}" for d in range(system.obs_dim(i))]


def _nbr_state(b: _Builder, system: InterconnectedSystem, i: int) -> None:
    for k, nb in enumerate(system.neighbours(i)):
        if nb.exogenous:
            a = system.exogenous_agents[nb.index]
            b.add(f"nbr{k}", _exo_labels(system, nb.index, "state"), [a.state_box])
        else:
            b.add(f"nbr{k}", state_labels(system, nb.index), [system.operating_box(nb.index)])


def lyapunov_layout(system: InterconnectedSystem, i: int) -> QueryLayout:
    b = _Builder()
    b.add("x", state_labels(system, i), [system.operating_box(i)])
    _nbr_state(b, system, i)
    return b.build()


def barrier_layout(system: InterconnectedSystem, i: int) -> QueryLayout:
    b = _Builder()
    b.add("x", state_labels(system, i), [system.operating_box(i)])
    _nbr_state(b, system, i)
    for k, nb in enumerate(system.neighbours(i)):
        if nb.exogenous:
            a = system.exogenous_agents[nb.index]
            b.add(f"aux{k}", _exo_labels(system, nb.index, "disturbance"), [a.disturbance_box])
        else:
            b.add(f"aux{k}", _obs_labels(system, nb.index), [system.observation_box(nb.index)])
    return b.build()


def local_layout(system: InterconnectedSystem, i: int, x_boxes: Sequence[Box],
                 w_boxes: Sequence[Box]) -> QueryLayout:
    """y_i = (x_i, w_i) over the product of the given alternatives."""
    b = _Builder()
    b.add("x", state_labels(system, i), x_boxes)
    b.add("w", _obs_labels(system, i), w_boxes)
    return b.build()


def state_layout(system: InterconnectedSystem, i: int, x_boxes: Sequence[Box]) -> QueryLayout:
    b = _Builder()
    b.add("x", state_labels(system, i), x_boxes)
    return b.build()


def goal_complement_boxes(system: InterconnectedSystem, i: int) -> List[Box]:
    """Closed boxes covering X_i minus the open interior of G_i."""
    boxes = system.operating_box(i).minus_interior(system.goal_box(i))
    if not boxes:
        raise ValueError(f"agent {i + 1}: goal box covers the operating box; nothing to check")
    return boxes


def sample_boxes(boxes: Sequence[Box], n: int, generator=None, dtype=None) -> "torch.Tensor":
    """n points from a union of boxes, each box chosen with probability ~ its volume
    (zero-width dimensions ignored).  Returns (n, d) torch tensor."""
    import torch

    vols = np.array([float(np.prod(b.width[b.width > 0])) if np.any(b.width > 0) else 1.0 for b in boxes])
    p = torch.as_tensor(vols / vols.sum())
    idx = torch.multinomial(p, n, replacement=True, generator=generator)
    out = torch.empty((n, boxes[0].dim), dtype=torch.float64)
    for k, bx in enumerate(boxes):
        m = idx == k
        cnt = int(m.sum())
        if cnt:
            out[m] = bx.sample(cnt, generator, dtype=torch.float64)
    return out.to(dtype or torch.get_default_dtype())
