"""Dynamic, state-dependent neighbourhoods (paper, "Problem Statement" and Eq. (mask)).

For agent i the neighbour set is

    N~_i(x) = Top_{M-1}({ j in N^c_i \\ {i} : ||p_i - p_j|| <= R_c }),   N_i = N~_i u {i},

Top_{M-1} keeping the (at most) M-1 candidates nearest to i.  The local signal
xbar_i stacks x_i and the selected neighbours' states in M fixed slots; slots
left empty are padded with a constant vector, and a slot mask (1 = present,
0 = padding) travels with them so that every coupling term can be switched off
by multiplying with it.  The paper's agent mask A_i(x) in {0,1}^q has
A_ij = 1 iff j in N_i(x) (so A_ii = 1).

Distances are taken on positions p (the first ``pos_dims`` state coordinates):
the paper writes ||x_i - x_j||, but its robots sense "within a radius of 2 m",
which is a statement about positions, not headings.

Ties are broken by agent index (the lower index wins): candidates are sorted by
distance with a *stable* sort over j in index order, so equal float distances
keep index order.  Everything is vectorised over a leading batch dimension.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch


@dataclass(frozen=True)
class Neighbourhood:
    """Top-(M-1) neighbourhoods of all q agents for a batch of B joint states.

    index: (B, q, K) long, agent index in each slot (K = M-1), -1 in padded slots;
           present slots first, nearest first.
    valid: (B, q, K) bool, slot holds a real neighbour.
    dist:  (B, q, K) distances [state units] to the slot's agent, +inf when padded.
    """

    index: torch.Tensor
    valid: torch.Tensor
    dist: torch.Tensor

    @property
    def n_slots(self) -> int:
        return int(self.index.shape[-1])

    @property
    def q(self) -> int:
        return int(self.index.shape[1])

    def slot_mask(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(B, q, K) 1.0 for present slots, 0.0 for padding."""
        return self.valid.to(dtype)

    def agent_mask(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """A(x): (B, q, q) with A[b, i, j] = 1 iff j in N_i (j selected, or j = i)."""
        B, q, K = self.index.shape
        A = torch.zeros((B, q, q + 1), dtype=dtype, device=self.index.device)
        # padded slots scatter into a spare column q, dropped afterwards
        col = torch.where(self.valid, self.index, torch.full_like(self.index, q))
        A.scatter_(2, col, torch.ones_like(col, dtype=dtype))
        A = A[:, :, :q]
        eye = torch.eye(q, dtype=dtype, device=A.device).expand(B, q, q)
        return torch.maximum(A, eye)

    def gather(self, states: torch.Tensor, pad: Optional[Sequence[float] | torch.Tensor] = None) -> torch.Tensor:
        """Slot states (B, q, K, n) from agent states (B, q, n); padded slots hold
        the constant ``pad`` (n,) (default zeros)."""
        return gather_slots(states, self, pad)


def pairwise_distances(pos: torch.Tensor) -> torch.Tensor:
    """(B, q, q) Euclidean distances between positions pos (B, q, d).

    Written as the norm of explicit differences (not cdist's matrix form) so that
    d(i, j) == d(j, i) bit for bit and geometrically equal distances compare equal."""
    diff = pos.unsqueeze(2) - pos.unsqueeze(1)
    return torch.sqrt(torch.sum(diff * diff, dim=-1))


def top_k_neighbours(pos: torch.Tensor, k: int, radius: float,
                     communicable: Optional[torch.Tensor] = None) -> Neighbourhood:
    """Nearest at most ``k`` (= M-1) communicable agents within ``radius`` of each agent.

    pos: (B, q, d) positions; radius inclusive (||p_i - p_j|| <= radius);
    communicable: optional (q, q) bool, communicable[i, j] = j in N^c_i
    (default: everyone).  The diagonal is ignored (an agent is never its own
    neighbour slot).  K = k slots are always returned, padded when fewer qualify.
    """
    if pos.dim() != 3:
        raise ValueError(f"pos must be (B, q, d), got {tuple(pos.shape)}")
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if not radius >= 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    B, q, _ = pos.shape
    d = pairwise_distances(pos)
    ok = d <= radius
    ok = ok & ~torch.eye(q, dtype=torch.bool, device=pos.device)
    if communicable is not None:
        c = torch.as_tensor(communicable, dtype=torch.bool, device=pos.device)
        if c.shape != (q, q):
            raise ValueError(f"communicable must be ({q}, {q}), got {tuple(c.shape)}")
        ok = ok & c
    key = torch.where(ok, d, torch.full_like(d, float("inf")))
    # stable sort over j = 0..q-1: equal distances keep index order (lower index first)
    order = torch.sort(key, dim=2, stable=True).indices
    kk = min(k, q)
    idx = order[:, :, :kk]
    dist = torch.gather(key, 2, idx)
    valid = torch.isfinite(dist)
    idx = torch.where(valid, idx, torch.full_like(idx, -1))
    if kk < k:  # more slots than other agents: extra padding
        extra = k - kk
        idx = torch.cat([idx, torch.full((B, q, extra), -1, dtype=idx.dtype, device=idx.device)], 2)
        valid = torch.cat([valid, torch.zeros((B, q, extra), dtype=torch.bool, device=idx.device)], 2)
        dist = torch.cat([dist, torch.full((B, q, extra), float("inf"), dtype=dist.dtype, device=idx.device)], 2)
    return Neighbourhood(index=idx, valid=valid, dist=dist)


def gather_slots(states: torch.Tensor, nbh: Neighbourhood,
                 pad: Optional[Sequence[float] | torch.Tensor] = None) -> torch.Tensor:
    """(B, q, K, n): states (B, q, n) of each agent's slot neighbours, ``pad`` (n,) in empty slots."""
    B, q, n = states.shape
    if nbh.index.shape[:2] != (B, q):
        raise ValueError(f"neighbourhood is for {tuple(nbh.index.shape[:2])}, states are {(B, q)}")
    K = nbh.n_slots
    safe = nbh.index.clamp(min=0)
    src = states.unsqueeze(1).expand(B, q, q, n)
    out = torch.gather(src, 2, safe.unsqueeze(-1).expand(B, q, K, n))
    padv = torch.zeros(n, dtype=states.dtype, device=states.device) if pad is None else \
        torch.as_tensor(pad, dtype=states.dtype, device=states.device).reshape(-1)
    if padv.numel() != n:
        raise ValueError(f"pad must have {n} values, got {padv.numel()}")
    return torch.where(nbh.valid.unsqueeze(-1), out, padv.expand(B, q, K, n))


def communicable_matrix(q: int, lists: Optional[Sequence[Sequence[int]]] = None) -> torch.Tensor:
    """(q, q) bool N^c: everyone (lists=None) or lists[i] = agents i may talk to."""
    if lists is None:
        return ~torch.eye(q, dtype=torch.bool)
    if len(lists) != q:
        raise ValueError(f"need one communicable list per agent ({q}), got {len(lists)}")
    c = torch.zeros((q, q), dtype=torch.bool)
    for i, row in enumerate(lists):
        for j in row:
            if not (0 <= int(j) < q) or int(j) == i:
                raise ValueError(f"communicable[{i}] holds {j}; entries must be other agents 0..{q - 1}")
            c[i, int(j)] = True
    return c
