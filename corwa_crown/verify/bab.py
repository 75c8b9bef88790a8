"""Input-domain branch-and-bound over one spec case.

Boxes are bounded in batches with CROWN (float32).  A box whose lower bound of
the case objective is > 0 is certified *provisionally*; provisional boxes are
re-bounded in float64 before they count, and a box that fails the float64
re-check is split further and searched in float64 only.  Open boxes are probed
for counterexamples (the minimiser of the linear bound, the centre, and PGD on
the worst boxes); a candidate ends the search only once the confirmer (ONNX in
onnxruntime, or float64 torch) reproduces the violation.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np
import torch

from ..spec.spec import Case
from .attack import pgd_minimize
from .confirm import Confirmer
from .frontier import Frontier, split_boxes
from .objective import CaseRows
from .result import SAT, TIMEOUT, UNKNOWN, UNSAT, Counterexample

BRANCHING = ("smart", "widest", "mixed")


@dataclass
class BabConfig:
    """Search settings.  Widths and margins are in the network's input/output units."""

    batch_size: int = 512          # boxes bounded per CROWN call (small batches are faster per box)
    branching: str = "smart"       # smart: split where |A|*width most improves the worst term
    method: str = "crown"          # bound method for the float32 search (see CrownBounder.bound)
    max_frontier: int = 200_000    # beyond this many open boxes the search turns depth-first
    attack_every: int = 8          # PGD on the worst open boxes every this many batches
    attack_boxes: int = 64
    attack_steps: int = 20
    attack_restarts: int = 4
    aspect_guard: float = 16.0     # smart rule: split the relatively widest dim once it is this much wider
    min_width: float = 1e-7        # boxes narrower than this in every dimension are not split
    confirm_float64: bool = True   # re-bound provisionally certified boxes in float64
    float64_margin: float = 1e-9   # float64 lower bounds must exceed this to count
    seed: int = 0


@dataclass
class CaseOutcome:
    verdict: str
    boxes: int = 0
    certified_volume: float = 0.0          # fraction of this case's box volume, confirmed
    counterexamples: List[Counterexample] = field(default_factory=list)
    min_lower_bound: Optional[float] = None
    message: str = ""


def _volume_fraction(lo: torch.Tensor, hi: torch.Tensor, case_w: torch.Tensor) -> torch.Tensor:
    """Share of the case box that each box (N, n) covers; zero-width dimensions ignored."""
    pos = case_w > 0
    if not bool(pos.any()):
        return torch.ones(lo.shape[0], dtype=torch.float64)
    return torch.prod((hi - lo)[:, pos].to(torch.float64) / case_w[pos], dim=1)


class CaseSearch:
    """Branch-and-bound on one :class:`Case`.

    bounder32 / bounder64: objects with ``bound(lo, hi, C, method, need_A)`` (see
    lirpa_adapter.CrownBounder); model32: the float32 module used for probes.
    """

    def __init__(self, case: Case, model32: torch.nn.Module, bounder32, bounder64,
                 confirmer: Confirmer, cfg: BabConfig, deadline: float,
                 progress: Optional[Callable[[float, int], None]] = None):
        self.case, self.model, self.cfg = case, model32, cfg
        self.b32, self.b64, self.confirmer = bounder32, bounder64, confirmer
        self.deadline, self.progress = deadline, progress
        self.rows = CaseRows.from_case(case)
        self.C32, self.d32, _ = self.rows.torch(torch.float32)
        self.C64, self.d64, _ = self.rows.torch(torch.float64)
        self.case_w = torch.as_tensor(case.upper - case.lower, dtype=torch.float64)
        # zero-width dimensions never need splitting: give them an infinite scale
        self.rel_scale = torch.where(self.case_w > 0, self.case_w, torch.full_like(self.case_w, torch.inf))
        self.boxes = 0
        self.certified = 0.0
        self.cex: List[Counterexample] = []
        self.min_lb: Optional[float] = None
        self._batches = 0
        self._gen = torch.Generator().manual_seed(cfg.seed)

    # -- probes ------------------------------------------------------------
    def objective32(self, x: torch.Tensor) -> torch.Tensor:
        """f(x) for x (N, n) in float32 (min over terms of max over rows of margins)."""
        y = self.model(x)
        return self.rows.reduce(y @ self.C32.T - self.d32)

    def _try_candidates(self, x: torch.Tensor) -> bool:
        """Confirm the float32-violating points among x (K, n); True once one is real."""
        with torch.no_grad():
            f = self.objective32(x)
        # A slightly positive float32 value can still be a float64/ORT violation.
        cand = x[f <= 1e-6 * (1.0 + f.abs())]
        if cand.shape[0] == 0:
            return False
        found = self.confirmer.confirm(self.case, cand[:256].double().numpy())
        self.cex.extend(found)
        return bool(found)

    def attack(self, lo: torch.Tensor, hi: torch.Tensor, steps: int, restarts: int) -> bool:
        x, _ = pgd_minimize(self.objective32, lo, hi, steps=steps, restarts=restarts,
                            seed=int(torch.randint(0, 2**31 - 1, (1,), generator=self._gen)),
                            early_stop_below=0.0)
        return self._try_candidates(x)

    # -- bounding ------------------------------------------------------------
    def _bound(self, bounder, lo, hi, dtype, need_A):
        C = self.C32 if dtype == torch.float32 else self.C64
        d = self.d32 if dtype == torch.float32 else self.d64
        method = self.cfg.method if dtype == torch.float32 else "crown"
        res = bounder.bound(lo.to(dtype), hi.to(dtype), C=C, method=method, need_A=need_A)
        row_lb = res.lower - d
        return row_lb, self.rows.reduce(row_lb), res.A

    def _choose_dims(self, lo, hi, row_lb, A) -> torch.Tensor:
        w = hi - lo
        widest = torch.argmax(w, dim=1)
        if self.cfg.branching == "widest" or A is None:
            return widest
        # Splitting dim i halves the box in i, so the parent's linear bound already
        # gains |A_ki| w_i / 2 on each child: estimate each term's best row after the
        # split and pick the dimension that most raises the worst term.
        est = row_lb.unsqueeze(2) + 0.5 * A.abs() * w.unsqueeze(1).to(A.dtype)
        score = self.rows.reduce_split(est)
        score = torch.where(w > self.cfg.min_width, score, torch.full_like(score, -torch.inf))
        smart = torch.argmax(score, dim=1)
        # |A| w is blind to dimensions that loosen the relaxation without showing in
        # the lower bound's slope (e.g. a dead-ReLU direction): such a dimension would
        # never be split and the box would never shrink.  Cap the aspect ratio of
        # boxes relative to the case box so every dimension eventually shrinks.
        rel = w.to(torch.float64) / self.rel_scale
        idx = torch.arange(w.shape[0])
        too_flat = rel.max(dim=1).values > self.cfg.aspect_guard * rel[idx, smart]
        smart = torch.where(too_flat, rel.argmax(dim=1), smart)
        if self.cfg.branching == "mixed":
            # Alternate with the widest rule on every other batch; guards against
            # pathological cases where |A| w keeps choosing a dimension that
            # does not tighten the relaxation.
            return smart if self._batches % 2 == 0 else widest
        return smart

    def _minimiser_points(self, lo, hi, row_lb, A) -> torch.Tensor:
        """Corners minimising the critical row's linear bound, plus box centres."""
        centre = 0.5 * (lo + hi)
        if A is None:
            return centre
        # The worst term (lowest best-row bound) is the easiest to violate; inside it
        # the row with the highest bound is the last one to become <= 0.
        tor = torch.as_tensor(self.rows.term_of_row)
        per_term = torch.stack([torch.where(tor == t, row_lb, -torch.inf).max(1).values
                                for t in range(self.rows.n_terms)], dim=1)
        t_star = per_term.argmin(dim=1, keepdim=True)
        crit = torch.where(tor.unsqueeze(0) == t_star, row_lb, -torch.inf).argmax(dim=1)
        a = A[torch.arange(A.shape[0]), crit].to(lo.dtype)
        corner = torch.where(a > 0, lo, hi)
        return torch.cat([corner, centre])

    # -- main loop -------------------------------------------------------------
    def run(self) -> CaseOutcome:
        cfg = self.cfg
        n = self.case.lower.shape[0]
        lo0 = torch.as_tensor(self.case.lower, dtype=torch.float32).unsqueeze(0)
        hi0 = torch.as_tensor(self.case.upper, dtype=torch.float32).unsqueeze(0)
        # float32 rounding of the case box must not shrink it: widen outward.
        lo0 = torch.where(lo0.double() > torch.as_tensor(self.case.lower), torch.nextafter(lo0, lo0 - 1), lo0)
        hi0 = torch.where(hi0.double() < torch.as_tensor(self.case.upper), torch.nextafter(hi0, hi0 + 1), hi0)
        main = Frontier(n, torch.float32, max_boxes=cfg.max_frontier)
        strict = Frontier(n, torch.float64, max_boxes=cfg.max_frontier)
        main.push(lo0, hi0, torch.ones(1, dtype=torch.float64))
        pending_lo, pending_hi, pending_vol = [], [], []
        need_A = cfg.branching != "widest" and cfg.method != "ibp"
        while len(main) or len(strict) or pending_lo:
            if time.monotonic() > self.deadline:
                return self._outcome(TIMEOUT, "timeout")
            if pending_lo and (sum(p.shape[0] for p in pending_lo) >= cfg.batch_size
                               or not len(main)):
                if self._confirm64(pending_lo, pending_hi, pending_vol, strict):
                    return self._outcome(SAT)
                pending_lo, pending_hi, pending_vol = [], [], []
                continue
            if len(strict):
                lo, hi, vol = strict.pop(cfg.batch_size)
                if self._step(lo, hi, vol, self.b64, torch.float64, strict, None, need_A):
                    return self._outcome(SAT)
                if self._stuck:
                    return self._outcome(UNKNOWN, self._stuck)
                continue
            lo, hi, vol = main.pop(cfg.batch_size)
            sink = (pending_lo, pending_hi, pending_vol) if cfg.confirm_float64 else None
            if self._step(lo, hi, vol, self.b32, torch.float32, main, sink, need_A):
                return self._outcome(SAT)
            if self._stuck:
                return self._outcome(UNKNOWN, self._stuck)
        return self._outcome(UNSAT)

    _stuck: str = ""

    def _step(self, lo, hi, vol, bounder, dtype, frontier: Frontier, sink, need_A) -> bool:
        """Bound one batch, book certified boxes, probe and split the rest. True on SAT."""
        self._batches += 1
        row_lb, val, A = self._bound(bounder, lo, hi, dtype, need_A)
        self.boxes += lo.shape[0]
        margin = 0.0 if dtype == torch.float32 else self.cfg.float64_margin
        cert = val > margin
        if bool(cert.any()):
            if sink is None:
                self.certified += float(vol[cert].sum())
            else:
                sink[0].append(lo[cert]); sink[1].append(hi[cert]); sink[2].append(vol[cert])
        op = ~cert
        if not bool(op.any()):
            self._report(frontier)
            return False
        lo, hi, vol, row_lb, val = lo[op], hi[op], vol[op], row_lb[op], val[op]
        A = A[op] if A is not None else None
        vmin = float(val.min())
        self.min_lb = vmin if self.min_lb is None else min(self.min_lb, vmin)
        probes = self._minimiser_points(lo.float(), hi.float(), row_lb, A)
        if self._try_candidates(probes):
            return True
        if self._batches % self.cfg.attack_every == 0:
            worst = torch.argsort(val)[: self.cfg.attack_boxes]
            if self.attack(lo[worst].float(), hi[worst].float(), self.cfg.attack_steps,
                           self.cfg.attack_restarts):
                return True
        splittable = (hi - lo).max(dim=1).values > self.cfg.min_width
        if not bool(splittable.all()):
            self._stuck = (f"{int((~splittable).sum())} box(es) narrower than "
                           f"{self.cfg.min_width:g} stay open (no counterexample confirmed)")
            return False
        dims = self._choose_dims(lo, hi, row_lb, A)
        frontier.push(*split_boxes(lo, hi, vol, dims))
        self._report(frontier)
        return False

    def _confirm64(self, los, his, vols, strict: Frontier) -> bool:
        """Re-bound provisionally certified float32 boxes in float64."""
        lo = torch.cat(los).double()
        hi = torch.cat(his).double()
        vol = torch.cat(vols)
        _, val, _ = self._bound(self.b64, lo, hi, torch.float64, False)
        ok = val > self.cfg.float64_margin
        self.certified += float(vol[ok].sum())
        if not bool(ok.all()):
            bad = ~ok
            w = hi[bad] - lo[bad]
            strict.push(*split_boxes(lo[bad], hi[bad], vol[bad], torch.argmax(w, dim=1)))
        return False

    def _report(self, frontier: Frontier) -> None:
        if self.progress is not None:
            self.progress(self.certified, self.boxes)

    def _outcome(self, verdict: str, message: str = "") -> CaseOutcome:
        return CaseOutcome(verdict=verdict, boxes=self.boxes,
                           certified_volume=1.0 if verdict == UNSAT else min(self.certified, 1.0),
                           counterexamples=self.cex, min_lower_bound=self.min_lb, message=message)
