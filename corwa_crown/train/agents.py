"""Which parameters belong to which certified agent, and freezing them.

Agent i owns V_i, h_i, pi_i, row i of Lambda and Upsilon (diagonal entry and the
off-diagonal entries of edges (i, j)) and delta_i.  With a lower-triangular
graph, agent i's conditions depend only on the parameters of i and of the agents
it reads (and, through the levels c = (-Lambda)^-1 delta, on the rows of those
agents' predecessors); :func:`condition_fingerprint` hashes exactly the numbers a
frozen condition module uses, so a stored proof is reused only when it is still
about the same function.
"""
from __future__ import annotations

from typing import Dict, List, Set

import torch

from ..certificate.conditions import Condition
from ..certificate.query import query_fingerprint


def depends_on(system, i: int) -> List[int]:
    """Certified agents whose nets appear in agent i's conditions: i and its
    certified neighbours."""
    return [i] + [nb.index for nb in system.neighbours(i) if not nb.exogenous]


def _edge_mask(cm, rows) -> torch.Tensor:
    rows = set(rows)
    return torch.tensor([r in rows for r, _ in cm.edges], dtype=torch.bool)


def _rows(nets, key: str, i: int) -> List[int]:
    """Agent i's rows of Lambda / delta (one per Lyapunov component) or Upsilon."""
    m = int(getattr(nets, "m", 1))
    return [i] if key == "Upsilon" else list(range(i * m, (i + 1) * m))


class AgentFreezer:
    """Keeps the parameters of frozen agents fixed: restore() after each optimiser
    step writes the stored values back (robust against Adam's momentum, which
    moves parameters even with zero gradient)."""

    def __init__(self, nets) -> None:
        self.nets = nets
        self.frozen: Set[int] = set()
        self._saved: Dict[int, dict] = {}

    def _coupling_state(self, i: int) -> dict:
        n = self.nets
        out = {"delta": n.delta.param.detach()[_rows(n, "delta", i)].clone()}
        for key in ("Lambda", "Upsilon"):
            cm = getattr(n, key)
            rows = _rows(n, key, i)
            out[key + "_diag"] = cm.diag_param.detach()[rows].clone()
            m = _edge_mask(cm, rows)
            out[key + "_off"] = cm.off_param.detach()[m].clone()
        return out

    def freeze(self, i: int) -> None:
        if i in self.frozen:
            return
        n = self.nets
        self._saved[i] = {
            "nets": {k: {p: t.detach().clone() for p, t in getattr(n, k)[i].state_dict().items()}
                     for k in ("V", "h", "pi")},
            "coupling": self._coupling_state(i),
        }
        self.frozen.add(i)

    @torch.no_grad()
    def restore(self) -> None:
        n = self.nets
        for i in self.frozen:
            s = self._saved[i]
            for k in ("V", "h", "pi"):
                getattr(n, k)[i].load_state_dict(s["nets"][k])
            c = s["coupling"]
            n.delta.param[_rows(n, "delta", i)] = c["delta"]
            for key in ("Lambda", "Upsilon"):
                cm = getattr(n, key)
                rows = _rows(n, key, i)
                cm.diag_param[rows] = c[key + "_diag"]
                m = _edge_mask(cm, rows)
                if m.any():
                    cm.off_param[m] = c[key + "_off"]

    def trainable_conditions(self, conditions: List[Condition], system) -> List[Condition]:
        """Conditions some non-frozen agent's parameters can change."""
        return [c for c in conditions if not set(depends_on(system, c.agent)) <= self.frozen]

    def state_dict(self) -> dict:
        return {"frozen": sorted(self.frozen), "saved": self._saved}

    def load_state_dict(self, state: dict) -> None:
        self.frozen = set(int(i) for i in state["frozen"])
        self._saved = state["saved"]


def condition_fingerprint(cond: Condition, system=None) -> str:
    """The one query fingerprint (corwa_crown.certificate.query) of a frozen condition:
    its material (:meth:`Condition.fingerprint_material`) is every number the module
    computes with, so a stored proof is reused only for the same function."""
    return query_fingerprint(cond)
