"""Verdicts and results of one verification run (VNN-COMP vocabulary)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

UNSAT = "unsat"      # property holds on every box: certified
SAT = "sat"          # a confirmed counterexample exists
UNKNOWN = "unknown"  # gave up before the timeout (e.g. frontier or depth limit)
TIMEOUT = "timeout"
ERROR = "error"
VERDICTS = (UNSAT, SAT, UNKNOWN, TIMEOUT, ERROR)


@dataclass
class Counterexample:
    """A confirmed violation: input x (n_in,) and the output y (n_out,) it produced
    when re-evaluated by ``checked_by`` (onnxruntime or torch-float64)."""

    x: np.ndarray
    y: np.ndarray
    checked_by: str


@dataclass
class VerifyResult:
    """Outcome of :func:`corwa_crown.verify`.

    certified_fraction: share of the spec's input volume proven safe (1.0 for unsat).
    boxes: number of boxes whose bounds were computed.
    """

    verdict: str
    time_s: float
    boxes: int = 0
    certified_fraction: float = 0.0
    counterexamples: List[Counterexample] = field(default_factory=list)
    message: str = ""
    min_lower_bound: Optional[float] = None
    settings: dict = field(default_factory=dict)

    @property
    def counterexample(self) -> Optional[Counterexample]:
        return self.counterexamples[0] if self.counterexamples else None

    def summary(self) -> str:
        s = (f"{self.verdict} time={self.time_s:.2f}s boxes={self.boxes} "
             f"certified={self.certified_fraction:.4f}")
        if self.message:
            s += f" ({self.message})"
        return s
