"""Encoders over neighbour slots: MLP, DeepSets, GNN (paper, "Ablation Study").

All take one flat input y (N, in_dim) laid out as

    y = (self (d_s), slot_1 .. slot_K (K * d_k), mask (K), context (d_c))

(:class:`SlotLayout`; for the robot team y = (x_i, w_i) already has this form,
with the leader position as context) and return (N, out_dim).  mask_k in {0, 1}
says whether slot k holds a real neighbour; padded slots must not matter, so
every slot feature is multiplied by its mask before it can reach the output.
Only Linear, ReLU/Tanh, slices, cat, sums and products with the mask inputs are
used, which auto_LiRPA bounds; in a verification query the mask is a constant
(a point interval) fixed by the neighbourhood case being proven.

* ``mlp``      flattens (self, mask_k * slot_k, mask, context) into one MLP (order-dependent).
* ``deepsets`` rho(self, sum_k mask_k phi(self, slot_k), context): invariant to slot order.
* ``gnn``      message passing on the graph {self} u present slots (every present node
               talks to every other), ``rounds`` rounds, readout from the self node:
               invariant to slot order.

Slot inputs share one normalisation (``slot_centre``, ``slot_scale``), so the
permutation invariance survives it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence

import numpy as np
import torch
from torch import nn

from .mlp import MLP, Normalize


@dataclass(frozen=True)
class SlotLayout:
    """Sizes of the parts of y: self_dim, slot_dim, n_slots, ctx_dim (all >= 0, n_slots*slot_dim > 0 ok)."""

    self_dim: int
    slot_dim: int
    n_slots: int
    ctx_dim: int = 0

    def __post_init__(self) -> None:
        for name in ("self_dim", "slot_dim", "n_slots", "ctx_dim"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.self_dim == 0:
            raise ValueError("self_dim must be >= 1")

    @property
    def in_dim(self) -> int:
        return self.self_dim + self.n_slots * (self.slot_dim + 1) + self.ctx_dim

    def own(self, y: torch.Tensor) -> torch.Tensor:
        return y[:, :self.self_dim]

    def slot(self, y: torch.Tensor, k: int) -> torch.Tensor:
        a = self.self_dim + k * self.slot_dim
        return y[:, a:a + self.slot_dim]

    def mask(self, y: torch.Tensor, k: int) -> torch.Tensor:
        """(N, 1) mask of slot k."""
        a = self.self_dim + self.n_slots * self.slot_dim + k
        return y[:, a:a + 1]

    def masks(self, y: torch.Tensor) -> torch.Tensor:
        a = self.self_dim + self.n_slots * self.slot_dim
        return y[:, a:a + self.n_slots]

    def ctx(self, y: torch.Tensor) -> torch.Tensor:
        a = self.in_dim - self.ctx_dim
        return y[:, a:]

    def ctx_parts(self, y: torch.Tensor) -> list:
        """[ctx(y)], or [] without context: an empty slice exports as an ONNX Slice that selects
        no columns, which the standardiser refuses."""
        return [self.ctx(y)] if self.ctx_dim else []

    def normalisation(self, self_centre=None, self_scale=None, slot_centre=None, slot_scale=None,
                      ctx_centre=None, ctx_scale=None) -> Normalize:
        """One Normalize over y: per-part centre/scale, slots sharing theirs, mask untouched."""
        def part(v, n, default):
            return np.full(n, default, dtype=np.float64) if v is None else np.asarray(v, np.float64).reshape(n)
        c = np.concatenate([part(self_centre, self.self_dim, 0.0), np.tile(part(slot_centre, self.slot_dim, 0.0),
                            self.n_slots), np.zeros(self.n_slots), part(ctx_centre, self.ctx_dim, 0.0)])
        s = np.concatenate([part(self_scale, self.self_dim, 1.0), np.tile(part(slot_scale, self.slot_dim, 1.0),
                            self.n_slots), np.ones(self.n_slots), part(ctx_scale, self.ctx_dim, 1.0)])
        return Normalize(self.in_dim, c, s)

    def permute(self, y: torch.Tensor, perm: Sequence[int]) -> torch.Tensor:
        """y with slots (and their masks) reordered: new slot k = old slot perm[k]."""
        if sorted(perm) != list(range(self.n_slots)):
            raise ValueError(f"perm must be a permutation of 0..{self.n_slots - 1}, got {list(perm)}")
        parts = [self.own(y)] + [self.slot(y, p) for p in perm] + [self.mask(y, p) for p in perm] + self.ctx_parts(y)
        return torch.cat(parts, dim=1)


class _SlotEncoder(nn.Module):
    """Common part: layout, input normalisation, output size."""

    def __init__(self, layout: SlotLayout, out_dim: int, norm: Optional[Normalize]) -> None:
        super().__init__()
        self.layout = layout
        self.in_dim, self.out_dim = layout.in_dim, int(out_dim)
        self.norm = norm if norm is not None else layout.normalisation()


class MLPEncoder(_SlotEncoder):
    """MLP over (self, mask_k * slot_k for every k, mask, context); depends on slot order."""

    def __init__(self, layout: SlotLayout, out_dim: int, hidden: Sequence[int] = (32, 32), act: str = "tanh",
                 norm: Optional[Normalize] = None) -> None:
        super().__init__(layout, out_dim, norm)
        self.net = MLP(layout.in_dim, out_dim, hidden, act=act)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        L, z = self.layout, self.norm(y)
        parts = [L.own(z)] + [L.slot(z, k) * L.mask(z, k) for k in range(L.n_slots)] + [L.masks(z)] + L.ctx_parts(z)
        return self.net(torch.cat(parts, dim=1))


class DeepSetsEncoder(_SlotEncoder):
    """rho(self, sum_k mask_k phi(self, slot_k), context) (Zaheer et al.): slot-order invariant."""

    def __init__(self, layout: SlotLayout, out_dim: int, hidden: Sequence[int] = (32, 32), act: str = "tanh",
                 phi_dim: int = 16, norm: Optional[Normalize] = None) -> None:
        super().__init__(layout, out_dim, norm)
        self.phi = MLP(layout.self_dim + layout.slot_dim, phi_dim, hidden[:1] or (phi_dim,), act=act)
        self.rho = MLP(layout.self_dim + phi_dim + layout.ctx_dim, out_dim, hidden, act=act)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        L, z = self.layout, self.norm(y)
        own = L.own(z)
        agg = None
        for k in range(L.n_slots):
            t = self.phi(torch.cat([own, L.slot(z, k)], dim=1)) * L.mask(z, k)
            agg = t if agg is None else agg + t
        if agg is None:  # no slots at all: an empty sum
            agg = torch.zeros((z.shape[0], self.phi.out_dim), dtype=z.dtype, device=z.device)
        return self.rho(torch.cat([own, agg] + L.ctx_parts(z), dim=1))


class GNNEncoder(_SlotEncoder):
    """Message passing over the complete graph on {self} u present slots, read out at self.

    h_0 = enc_self(self), h_k = enc_slot(slot_k); per round r (own weights per round)
        m_v = sum_{u != v} mask_u msg_r(h_v, h_u)     (mask_self = 1)
        h_v = upd_r(h_v, m_v)
    out = readout(h_0, context).  Absent slots send nothing (their messages are
    multiplied by mask_u = 0) and their own h is never read, so their content is
    irrelevant; every update is shared across slots, so the output is invariant
    to the slot order."""

    def __init__(self, layout: SlotLayout, out_dim: int, hidden: Sequence[int] = (32, 32), act: str = "tanh",
                 node_dim: int = 16, rounds: int = 2, norm: Optional[Normalize] = None) -> None:
        super().__init__(layout, out_dim, norm)
        if rounds not in (1, 2):
            raise ValueError(f"rounds must be 1 or 2, got {rounds}")
        h1 = hidden[:1] or (node_dim,)
        self.rounds = rounds
        self.enc_self = MLP(layout.self_dim, node_dim, h1, act=act)
        self.enc_slot = MLP(layout.self_dim + layout.slot_dim, node_dim, h1, act=act)
        self.msg = nn.ModuleList([MLP(2 * node_dim, node_dim, h1, act=act) for _ in range(rounds)])
        self.upd = nn.ModuleList([MLP(2 * node_dim, node_dim, h1, act=act) for _ in range(rounds)])
        self.readout = MLP(node_dim + layout.ctx_dim, out_dim, hidden, act=act)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        L, z = self.layout, self.norm(y)
        own = L.own(z)
        K = L.n_slots
        masks = [L.mask(z, k) for k in range(K)]
        h = [self.enc_self(own)] + [self.enc_slot(torch.cat([own, L.slot(z, k)], dim=1)) for k in range(K)]
        for r in range(self.rounds):
            new = []
            for v in range(K + 1):
                m = None
                for u in range(K + 1):
                    if u == v:
                        continue
                    t = self.msg[r](torch.cat([h[v], h[u]], dim=1))
                    if u > 0:
                        t = t * masks[u - 1]
                    m = t if m is None else m + t
                if m is None:  # a lone self node: no messages
                    m = torch.zeros_like(h[v])
                new.append(self.upd[r](torch.cat([h[v], m], dim=1)))
            h = new
        return self.readout(torch.cat([h[0]] + L.ctx_parts(z), dim=1))


ENCODERS: Dict[str, Callable[..., _SlotEncoder]] = {
    "mlp": MLPEncoder,
    "deepsets": DeepSetsEncoder,
    "gnn": GNNEncoder,
}


def make_encoder(name: str, layout: SlotLayout, out_dim: int, **kwargs) -> _SlotEncoder:
    """Build the encoder registered as ``name`` ('mlp' | 'deepsets' | 'gnn')."""
    if name not in ENCODERS:
        raise KeyError(f"unknown encoder '{name}'; choose from {sorted(ENCODERS)}")
    return ENCODERS[name](layout, out_dim, **kwargs)
