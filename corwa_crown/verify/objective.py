"""The violation objective of one spec case, shared by bounds, attacks and checks.

A case is violated at x when some term has every row margin ``C_k y - d_k <= 0``
(``< 0`` for a strict term, i.e. a non-strict property).  Its objective is
``f(x) = min_terms max_{rows in term} (C_k y(x) - d_k)``: f(x) <= 0 at every
violation, so a box is certified when a lower bound of f stays > 0, which proves
either reading.  Whether a point with f(x) = 0 is a violation is decided by the
spec itself (``Case.violated``) when a candidate is confirmed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..spec.spec import Case


@dataclass
class CaseRows:
    """All rows of a case's terms stacked: C (M, n_out), d (M,), term_of_row (M,)."""

    C: np.ndarray
    d: np.ndarray
    term_of_row: np.ndarray
    n_terms: int

    @classmethod
    def from_case(cls, case: Case) -> "CaseRows":
        C = np.concatenate([t.A for t in case.terms], axis=0)
        d = np.concatenate([t.b for t in case.terms], axis=0)
        tor = np.concatenate([np.full(t.A.shape[0], k) for k, t in enumerate(case.terms)])
        return cls(C=C, d=d, term_of_row=tor.astype(np.int64), n_terms=len(case.terms))

    def torch(self, dtype: torch.dtype, device="cpu"):
        return (torch.as_tensor(self.C, dtype=dtype, device=device),
                torch.as_tensor(self.d, dtype=dtype, device=device),
                torch.as_tensor(self.term_of_row, device=device))

    def reduce(self, row_values: torch.Tensor) -> torch.Tensor:
        """(N, M) per-row values (margins or their lower bounds) -> (N,) objective."""
        tor = torch.as_tensor(self.term_of_row, device=row_values.device)
        if self.n_terms == 1:
            return row_values.max(dim=1).values
        N = row_values.shape[0]
        per_term = torch.full((N, self.n_terms), -torch.inf, dtype=row_values.dtype,
                              device=row_values.device)
        per_term = per_term.scatter_reduce(1, tor.unsqueeze(0).expand(N, -1), row_values,
                                           reduce="amax", include_self=True)
        return per_term.min(dim=1).values

    def reduce_split(self, row_values: torch.Tensor) -> torch.Tensor:
        """(N, M, n) per-row, per-split-dimension estimates -> (N, n) objective estimate."""
        N, M, n = row_values.shape
        flat = row_values.permute(0, 2, 1).reshape(N * n, M)
        return self.reduce(flat).reshape(N, n)

    def objective_np(self, y: np.ndarray) -> np.ndarray:
        """Objective from outputs y (N, n_out) in float64 numpy -> (N,)."""
        return self.reduce(torch.as_tensor(np.asarray(y, np.float64) @ self.C.T - self.d)).numpy()
