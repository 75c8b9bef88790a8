"""Sparse assembly of the target's coupling matrices and level vectors.

Target agent k copies source agent m = phi(k): its diagonal entries lam_kk =
lam_mm, mu_kk = mu_mm, slack delta_k = delta_m, levels b_k = b_m, c_hat_k =
c_hat_m; for its neighbour slot s (target agent p, source neighbour j =
nbr_s(m)) the edge entries lam_kp = lam_mj and mu_kp = mu_mj.  These are exactly
the coefficients inside the copied (verbatim) queries.  Everything is O(N + E)
numpy work; the matrices are scipy.sparse CSR, float64.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence

import numpy as np
import scipy.sparse as sp

from .source import SourceCertificate


@dataclass
class Assembled:
    """Target couplings: Lambda, Upsilon (N, N) CSR; delta, b, c_hat (N,);
    edges (E, 2) int64 (row = reading agent, col = agent read)."""

    Lambda: sp.csr_matrix
    Upsilon: sp.csr_matrix
    delta: np.ndarray
    b: np.ndarray
    c_hat: np.ndarray
    edges: np.ndarray

    @property
    def n(self) -> int:
        return int(self.delta.shape[0])


def edge_arrays(nbrs: Sequence[Sequence[int]]) -> tuple:
    """(rows, cols, slots) int64 arrays of the certified edges from per-agent
    neighbour lists (-1 = exogenous, skipped)."""
    rows, cols, slots = [], [], []
    for k, row in enumerate(nbrs):
        for s, p in enumerate(row):
            if p >= 0:
                rows.append(k)
                cols.append(p)
                slots.append(s)
    return (np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64), np.asarray(slots, dtype=np.int64))


def source_neighbour_table(source: SourceCertificate) -> np.ndarray:
    """(q, max_slots) int64: source agent read in slot s by agent m (-1: none/exogenous)."""
    rows: List[List[int]] = [[(-1 if nb.exogenous else nb.index) for nb in source.system.neighbours(m)]
                             for m in range(source.q)]
    width = max([len(r) for r in rows] + [1])
    out = np.full((source.q, width), -1, dtype=np.int64)
    for m, r in enumerate(rows):
        out[m, :len(r)] = r
    return out


def assemble(source: SourceCertificate, phi: np.ndarray, rows: np.ndarray, cols: np.ndarray,
             slots: np.ndarray) -> Assembled:
    """Assemble the target couplings for the map ``phi`` (N,) and edge arrays."""
    phi = np.asarray(phi, dtype=np.int64)
    N = int(phi.shape[0])
    table = source_neighbour_table(source)
    m = phi[rows]
    j = table[m, slots]
    if np.any(j < 0):
        k = int(rows[np.flatnonzero(j < 0)[0]])
        raise ValueError(f"target follower {k + 1} reads a certified agent in a slot where source follower "
                         f"{int(phi[k]) + 1} reads none (the map is inconsistent)")
    diag_idx = np.arange(N, dtype=np.int64)
    r = np.concatenate([diag_idx, rows])
    c = np.concatenate([diag_idx, cols])

    def build(M: np.ndarray) -> sp.csr_matrix:
        vals = np.concatenate([M[phi, phi], M[m, j]])
        # duplicates (two slots reading the same agent) would be summed by scipy,
        # which the queries do not do: refuse them
        out = sp.csr_matrix((vals, (r, c)), shape=(N, N))
        if out.nnz != r.shape[0]:
            raise ValueError("duplicate edges in the target graph (an agent reads the same neighbour twice)")
        return out

    return Assembled(build(source.Lambda), build(source.Upsilon), source.delta[phi].copy(), source.b[phi].copy(),
                     source.c_hat[phi].copy(), np.stack([rows, cols], axis=1))
