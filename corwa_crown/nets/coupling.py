"""Coupling matrices (Lambda for DL-VCLF, Upsilon for DL-VCBF) and slack vectors.

CouplingMatrix is Metzler by construction on a given edge set: off-diagonal
entry (i, j) for each edge = softplus(param) >= 0 (agent i's condition reads
agent j's V or h), every other off-diagonal entry is exactly 0.  Diagonal entries
lie in [diag_lo, diag_hi] via diag_lo + (diag_hi - diag_lo) * sigmoid(param).
With diag_lo >= -1/dt, I + dt*M >= 0 holds elementwise; with diag_hi < 0 and a
lower-triangular (acyclic) edge set, M is Hurwitz (its eigenvalues are the
diagonal).  Other graphs need the check in corwa_crown.certificate.checks.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn


def _inv_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y)) if y < 20 else y


def _logit(p: float) -> float:
    p = min(max(p, 1e-6), 1 - 1e-6)
    return math.log(p / (1 - p))


def chain_edges(q: int) -> list:
    """Predecessor graph: (i, i-1) for i = 1..q-1 (0-based)."""
    return [(i, i - 1) for i in range(1, q)]


class CouplingMatrix(nn.Module):
    def __init__(self, q: int, edges: Sequence[Tuple[int, int]], dt: float,
                 diag_lo: Optional[float] = None, diag_hi: float = -0.01,
                 diag_init: float = -1.0, offdiag_init: float = 0.1) -> None:
        super().__init__()
        self.q, self.dt = int(q), float(dt)
        self.diag_lo = -1.0 / self.dt if diag_lo is None else float(diag_lo)
        self.diag_hi = float(diag_hi)
        if not self.diag_lo < self.diag_hi:
            raise ValueError(f"need diag_lo < diag_hi, got {self.diag_lo}, {self.diag_hi}")
        if not (self.diag_lo < diag_init < self.diag_hi):
            raise ValueError(f"diag_init {diag_init} must lie in ({self.diag_lo}, {self.diag_hi})")
        es = [(int(i), int(j)) for i, j in edges]
        for i, j in es:
            if i == j or not (0 <= i < q and 0 <= j < q):
                raise ValueError(f"bad edge ({i}, {j}) for q={q}")
        if len(set(es)) != len(es):
            raise ValueError("duplicate edges")
        self.edges = es
        self.register_buffer("rows", torch.tensor([i for i, _ in es], dtype=torch.long))
        self.register_buffer("cols", torch.tensor([j for _, j in es], dtype=torch.long))
        frac = (diag_init - self.diag_lo) / (self.diag_hi - self.diag_lo)
        self.diag_param = nn.Parameter(torch.full((q,), _logit(frac)))
        self.off_param = nn.Parameter(torch.full((len(es),), _inv_softplus(max(offdiag_init, 1e-6))))

    def diagonal(self) -> torch.Tensor:
        return self.diag_lo + (self.diag_hi - self.diag_lo) * torch.sigmoid(self.diag_param)

    def offdiagonal(self) -> torch.Tensor:
        """(n_edges,) values in edge order."""
        return nn.functional.softplus(self.off_param)

    def matrix(self) -> torch.Tensor:
        """(q, q) differentiable matrix."""
        m = torch.diag(self.diagonal())
        if self.edges:
            m = m.index_put((self.rows, self.cols), self.offdiagonal())
        return m

    def numpy(self) -> np.ndarray:
        with torch.no_grad():
            return self.matrix().detach().double().cpu().numpy()


class NonnegVector(nn.Module):
    """A trainable vector >= 0 (softplus), e.g. the Lyapunov slack delta."""

    def __init__(self, q: int, init: float = 0.1) -> None:
        super().__init__()
        self.param = nn.Parameter(torch.full((int(q),), _inv_softplus(max(float(init), 1e-6))))

    def forward(self) -> torch.Tensor:
        return nn.functional.softplus(self.param)

    def numpy(self) -> np.ndarray:
        with torch.no_grad():
            return self().detach().double().cpu().numpy()
