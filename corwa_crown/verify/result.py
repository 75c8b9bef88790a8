"""Verdicts and results of one verification run (VNN-COMP vocabulary)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, List, Optional, Tuple

if TYPE_CHECKING:  # annotations only: `corwa verify` builds a timeout result before numpy loads
    import numpy as np

UNSAT = "unsat"      # property holds on every box: certified
SAT = "sat"          # a confirmed counterexample exists
UNKNOWN = "unknown"  # gave up before the timeout (e.g. frontier or depth limit)
TIMEOUT = "timeout"
ERROR = "error"
VERDICTS = (UNSAT, SAT, UNKNOWN, TIMEOUT, ERROR)

# Why a search ended without a verdict (VerifyResult.stopped_by; None when it finished):
BUDGET = "budget"            # BabConfig.max_boxes spent: deterministic, same on any machine
WALL_CAP = "wall_cap"        # the wall-clock timeout (a safety cap): depends on machine load
SEARCH_LIMIT = "search_limit"  # boxes below min_width, or a bound the bounder refuses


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
    boxes: number of boxes whose bounds were computed (search boxes plus the float64
    re-checks of provisionally certified ones).
    search_boxes: the boxes counted against ``BabConfig.max_boxes`` (every box the
    search bounded, float32 or float64, except those float64 re-checks).
    stopped_by: None when the search finished (sat / unsat), else BUDGET, WALL_CAP or
    SEARCH_LIMIT.  Only a WALL_CAP verdict may differ between a quiet and a busy machine.
    """

    verdict: str
    time_s: float
    boxes: int = 0
    certified_fraction: float = 0.0
    counterexamples: List[Counterexample] = field(default_factory=list)
    message: str = ""
    min_lower_bound: Optional[float] = None
    settings: dict = field(default_factory=dict)
    search_boxes: int = 0
    stopped_by: Optional[str] = None

    @property
    def counterexample(self) -> Optional[Counterexample]:
        return self.counterexamples[0] if self.counterexamples else None

    def summary(self) -> str:
        s = (f"{self.verdict} time={self.time_s:.2f}s boxes={self.boxes} "
             f"certified={self.certified_fraction:.4f}")
        if self.message:
            s += f" ({self.message})"
        return s
