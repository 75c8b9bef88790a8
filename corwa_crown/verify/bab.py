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

from dataclasses import dataclass, field
from typing import Callable, List, Optional, Union

import numpy as np
import torch

from ..spec.spec import Case
from .attack import pgd_minimize, sample_chunk
from .confirm import Confirmer, add_new
from .deadline import Deadline, DeadlineExceeded
from .frontier import Frontier, split_boxes
from .objective import CaseRows
from .result import (BUDGET, SAT, SEARCH_LIMIT, TIMEOUT, UNKNOWN, UNSAT, WALL_CAP,
                     Counterexample)

def _alpha_unavailable(exc: BaseException) -> bool:
    """lirpa_adapter.AlphaUnavailable, recognised by its marker so that this module does
    not import auto_LiRPA (the verify command arms its deadline before that import)."""
    return bool(getattr(exc, "alpha_unavailable", False))


BRANCHING = ("smart", "widest", "mixed", "fsb")


@dataclass
class BabConfig:
    """Search settings.  Widths and margins are in the network's input/output units.

    **Work budget.**  ``max_boxes`` (None = unlimited) caps the boxes one query (one
    ``verify()`` call, all cases of its spec together) may bound: the root box of each
    case, every child of a split, in float32 or float64; the float64 re-check of a
    box already certified in float32 is not counted (it is at most one per certified
    box, and skipping it would lose certified volume).  A call never bounds past the
    budget: the last batch is shrunk to fit.  The search order does not look at the
    clock (batches, splits, attacks and their seeds all follow counts), so the same
    config, seed and model give the same verdict, ``boxes`` and certified fraction on
    a quiet or a busy machine (with the same torch build and thread count; threads
    default to 1).  A search that spends its budget ends ``unknown`` with
    ``stopped_by == "budget"``.  The wall-clock ``timeout`` of ``verify()`` stays as
    a safety cap: when it, not the budget, ends the search, the verdict is
    ``timeout`` with ``stopped_by == "wall_cap"`` and "wall-clock cap" in the
    message, and that verdict is the only one that can depend on machine load.

    What a certification pipeline must set for load-independent verdicts:
    ``VerifyConfig(bab=BabConfig(max_boxes=N, ...), threads=1)``, a ``timeout`` well
    above the time N boxes take on a busy machine (the cap should never fire; e.g.
    N / 500 boxes/s x 3 for small condition networks), the same ``seed``, and then
    treat ``stopped_by == "wall_cap"`` as a failed run to report, not as a verdict.
    The falsification before the search (``VerifyConfig.probe_samples``,
    ``attack_restarts``, ``attack_steps``) is count-based already.

    **Selective alpha-CROWN** (``alpha_depth`` not None; off by default).  Every box is
    bounded with ``method`` first.  A box at split depth >= ``alpha_depth`` (the case
    box has depth 0, each split adds 1) that this bound leaves open, and whose
    objective bound is >= ``-alpha_gap`` (when set), is bounded again with alpha-CROWN
    (``alpha_iters`` Adam steps); its row bounds become the elementwise max of both
    (each is sound).  Such a box costs ``1 + alpha_iters`` boxes of the budget (and of
    ``boxes``): one step costs about 1-2.5 CROWN passes of wall time on this machine,
    so the count is a lower estimate of the real work.  When the budget left cannot
    pay for all candidates of a batch, the ones with the highest bound get alpha
    (deterministic), the rest stay as bounded.  A float32 box certified only thanks
    to alpha-CROWN is re-checked in float64 with CROWN and, where that fails, with
    alpha-CROWN (``alpha_iters`` steps; plain CROWN would almost always fail it); that
    re-check is not counted against the budget, like every float64 re-check, but it
    is counted in ``boxes``.  The float64-only search applies the same rule.
    With ``alpha_depth=None`` the search is exactly the plain one.  Off by default
    because it did not pay where measured (tools/bench_bounds.py, alpha_depth=10,
    alpha_gap=0.05, 2026-12-25): 3.5x the seconds on the 12 hardest corwa_platoon
    instances (2x the budget), 2.8x on an ACAS Xu sample, and at equal seconds plain
    CROWN certified more of the two open ACAS Xu prop_2 instances.
    """

    batch_size: int = 512          # boxes bounded per CROWN call (small batches are faster per box)
    branching: str = "smart"       # smart: split where |A|*width most improves the worst term;
                                   # fsb: bound the children of the top ``fsb_candidates``
                                   # dimensions and keep the best split (costlier per box)
    fsb_candidates: int = 2
    max_multi_split: int = 0       # extra split levels per call while the frontier is small
    relative_widths: bool = False  # widths for "widest"/aspect guard: relative to the case box or absolute
    method: str = "crown"          # bound method for the float32 search (see CrownBounder.bound)
    max_frontier: int = 200_000    # beyond this many open boxes the search turns depth-first
    attack_every: int = 2          # sample + PGD in the open boxes every this many batches
    attack_boxes: int = 512        # at most this many boxes per attack (lowest bounds first)
    attack_samples: int = 16384    # uniform samples per attack, spread over its boxes
    attack_steps: int = 20
    attack_restarts: int = 4       # PGD starts per box (its best samples)
    aspect_guard: float = 16.0     # smart rule: split the relatively widest dim once it is this much wider
    min_width: float = 1e-7        # boxes narrower than this in every dimension are not split
    confirm_float64: bool = True   # re-bound provisionally certified boxes in float64
    float64_margin: float = 1e-9   # float64 lower bounds must exceed this to count
    search_float64: bool = False   # search in float64 from the start (no float32 stage): for
                                   # margins below float32 resolution (a slack of 1e-7 on
                                   # states of size 10 is lost in float32 rounding)
    seed: int = 0
    max_boxes: Optional[int] = None  # work budget per query, in bounded boxes (see above)
    alpha_depth: Optional[int] = None  # alpha-CROWN on open boxes this deep (None: never; see above)
    alpha_iters: int = 5               # Adam steps per alpha-CROWN bound (each box costs 1 + this)
    alpha_gap: Optional[float] = None  # only boxes whose bound is >= -alpha_gap (None: any)
    # second CROWN pass on every box the first leaves open, with each ReLU's lower slope the
    # other one of {0, 1} than the adaptive choice (lirpa_adapter "crown-flip"); rowwise max
    # of both (each is sound).  Pays where two output rows share a convex kink and each row
    # needs the slope the other gives up (the split barrier query, certificate.conditions
    # BarrierInvariance.enable_split, asks for it).  Each such bound costs one box of the
    # budget and of ``boxes``; float64 re-checks use it too (not charged, like alpha's).
    flip_slopes: bool = False
    # LP finisher (relu_lp.ReluChainLP; None = off): an open box at split depth >= lp_depth
    # is bounded again by a linear program over the triangle relaxation of the whole ReLU
    # chain with one epigraph variable for the max over a term's rows, in float64, with a
    # weak-duality certificate (sound whatever the LP solver's tolerances).  A box it
    # proves is certified as it stands (no float64 re-check).  Each LP costs ``lp_cost``
    # boxes of the budget and of ``boxes``: one LP took 1.7-2.2 ms on ACAS Xu (quiet), 3-9 CROWN
    # boxes' time in the search (0.25-0.75 ms a box there, estimated), so 20 is conservative.
    # Only for models that are a chain of affine maps and ReLUs
    # (CrownBounder.relu_chain); otherwise the search runs without it and says why.
    # Depth 18 was the best of 14-22 on the two hard ACAS Xu instances (boxes to unsat,
    # 4_2 / 3_3 prop_2: 152k/328k at 14, 135k/295k at 16, 121k/246k at 18,
    # 206k/- at 22, 136k/240k at 20; plain CROWN: 275k / open after 900 s with
    # another job on the other core).
    lp_depth: Optional[int] = 18
    lp_cost: int = 20
    # Quadratic head (quad_head.py; False = off): where the output is affine in products of
    # two perturbed tensors (sums of squares: Lyapunov decrease (1 - kappa) V(s) - V(s'),
    # barrier h(x') with h a squared distance), every box CROWN leaves open is bounded again
    # by the exact quadratic over the leaves' CROWN planes, minimised over the box with a
    # tangent-plane certificate; rowwise max of both (each is sound).  Each such bound costs
    # one box of the budget and of ``boxes`` (one CROWN pass over the leaves, both planes,
    # reusing the CROWN pass's intermediate bounds, and a small box QP; in a profile of the
    # learned-V 6-D closed loop the quadratic passes took 11.5 s against 40.9 s of CROWN).
    # Graphs without such a head run the plain search; settings say why.
    quad_head: bool = True

    def __post_init__(self) -> None:
        if self.max_boxes is not None and int(self.max_boxes) < 1:
            raise ValueError(f"max_boxes must be >= 1 (or None), got {self.max_boxes}")
        if self.alpha_depth is not None and int(self.alpha_depth) < 0:
            raise ValueError(f"alpha_depth must be >= 0 (or None), got {self.alpha_depth}")
        if int(self.alpha_iters) < 1:
            raise ValueError(f"alpha_iters must be >= 1, got {self.alpha_iters}")
        if self.alpha_gap is not None and not float(self.alpha_gap) >= 0:
            raise ValueError(f"alpha_gap must be >= 0 (or None), got {self.alpha_gap}")
        if self.lp_depth is not None and int(self.lp_depth) < 0:
            raise ValueError(f"lp_depth must be >= 0 (or None), got {self.lp_depth}")
        if int(self.lp_cost) < 1:
            raise ValueError(f"lp_cost must be >= 1, got {self.lp_cost}")


@dataclass
class CaseOutcome:
    verdict: str
    boxes: int = 0
    certified_volume: float = 0.0          # fraction of this case's box volume, confirmed
    counterexamples: List[Counterexample] = field(default_factory=list)
    min_lower_bound: Optional[float] = None
    message: str = ""
    search_boxes: int = 0                  # boxes counted against the budget
    stopped_by: Optional[str] = None       # see result.VerifyResult.stopped_by
    alpha_boxes: int = 0                   # alpha-CROWN box bounds (search and float64 re-check)
    alpha_certified: int = 0               # of those, boxes whose certificate needed alpha
    lp_boxes: int = 0                      # boxes bounded by the LP finisher
    lp_certified: int = 0                  # of those, boxes the LP certified
    lp_note: str = ""                      # why the LP finisher was off, or its first failed LP
    quad_boxes: int = 0                    # boxes bounded again with the quadratic head
    quad_certified: int = 0                # of those, boxes only the quadratic bound certified
    quad_note: str = ""                    # why the quadratic head was off


class CaseSearch:
    """Branch-and-bound on one :class:`Case`.

    bounder32 / bounder64: objects with ``bound(lo, hi, C, method, need_A)`` (see
    lirpa_adapter.CrownBounder); model32: the float32 module used for probes.
    deadline: a :class:`Deadline` or a ``time.monotonic()`` value (the wall cap).
    box_budget: boxes this case may bound (None: ``cfg.max_boxes``); the caller
    passes what is left of the query's budget.
    """

    def __init__(self, case: Case, model32: torch.nn.Module, bounder32, bounder64,
                 confirmer: Confirmer, cfg: BabConfig, deadline: Union[Deadline, float, None],
                 progress: Optional[Callable[[float, int], None]] = None,
                 box_budget: Optional[int] = None):
        self.case, self.model, self.cfg = case, model32, cfg
        self.b32, self.b64, self.confirmer = bounder32, bounder64, confirmer
        self.deadline = deadline if isinstance(deadline, Deadline) else Deadline(deadline)
        self.progress = progress
        self.budget = cfg.max_boxes if box_budget is None else int(box_budget)
        self.search_boxes = 0
        self.rows = CaseRows.from_case(case)
        self.C32, self.d32, _ = self.rows.torch(torch.float32)
        self.C64, self.d64, _ = self.rows.torch(torch.float64)
        self.case_w = torch.as_tensor(case.upper - case.lower, dtype=torch.float64)
        # zero-width dimensions never need splitting: give them an infinite scale
        self.rel_scale = torch.where(self.case_w > 0, self.case_w, torch.full_like(self.case_w, torch.inf))
        self.boxes = 0
        self.alpha_boxes = 0
        self.alpha_certified = 0
        self.flip_boxes = 0
        # alpha-CROWN only tightens ReLU/Tanh/Sigmoid-like nodes; without them it would
        # only spend budget on a second CROWN pass
        self.alpha_on = (cfg.alpha_depth is not None and cfg.method != "ibp"
                         and getattr(bounder32, "has_optimizable", True))
        self.certified = 0.0
        self.cex: List[Counterexample] = []
        self.min_lb: Optional[float] = None
        self._batches = 0
        self._gen = torch.Generator().manual_seed(cfg.seed)
        self._chunk = sample_chunk(model32)  # points per objective call (deadline checks between)
        self.lp_boxes = self.lp_certified = 0
        # built on first need: most searches never go that deep, and the float64 bounder
        # it reads the chain from is itself built lazily
        self.lp, self.lp_note = None, ""
        self.quad_boxes = self.quad_certified = 0
        self.quad_on, self.quad_note = self._head_available(bounder32) if cfg.quad_head else (False, "")

    @staticmethod
    def _head_available(bounder):
        head_of = getattr(bounder, "quad_head", None)
        if head_of is None:
            return False, "quadratic head off: the bounder has none"
        head, why = head_of()
        return (True, "") if head is not None else (False, f"quadratic head off: {why}")

    def _make_lp(self, bounder64):
        """The LP finisher for this case, or (None, why not)."""
        chain_of = getattr(bounder64, "relu_chain", None)
        if chain_of is None:
            return None, "LP finisher off: the float64 bounder cannot list a ReLU chain"
        chain, why = chain_of()
        if chain is None:
            return None, f"LP finisher off: not a ReLU chain ({why})"
        from .relu_lp import ReluChainLP
        r = self.rows
        return ReluChainLP(chain, r.C, r.d, r.term_of_row, r.n_terms), ""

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
        found = self.confirmer.confirm(self.case, cand[:256].double().numpy(), deadline=self.deadline)
        add_new(self.cex, found)
        return bool(found)

    def attack(self, lo: torch.Tensor, hi: torch.Tensor) -> bool:
        """Uniform samples in each box (N, n), then PGD from the best few per box.

        Violations confined to tiny regions are found by dense sampling far more
        often than by a few gradient restarts; over a long search the open boxes
        accumulate many samples where the bounds are still undecided.
        """
        cfg = self.cfg
        N, n = lo.shape
        R = max(2, cfg.attack_samples // max(1, N))
        u = torch.rand((N, R, n), generator=self._gen, dtype=lo.dtype)
        x = lo.unsqueeze(1) + u * (hi - lo).unsqueeze(1)
        flat = x.reshape(-1, n)
        parts = []
        with torch.no_grad():
            for i in range(0, flat.shape[0], self._chunk):
                self.deadline.check()
                parts.append(self.objective32(flat[i:i + self._chunk]))
        f = torch.cat(parts).view(N, R)
        k = min(cfg.attack_restarts, R)
        idx = f.topk(k, dim=1, largest=False).indices
        starts = torch.gather(x, 1, idx.unsqueeze(2).expand(N, k, n))
        if self._try_candidates(starts.reshape(-1, n)):
            return True
        xb, _ = pgd_minimize(self.objective32, lo, hi, steps=cfg.attack_steps, starts=starts,
                             early_stop_below=0.0, deadline=self.deadline)
        return self._try_candidates(xb)

    # -- bounding ------------------------------------------------------------
    def _bound(self, bounder, lo, hi, dtype, need_A, method=None):
        C = self.C32 if dtype == torch.float32 else self.C64
        d = self.d32 if dtype == torch.float32 else self.d64
        if method is None:
            method = self.cfg.method if dtype == torch.float32 else "crown"
        extra = {"alpha_iters": self.cfg.alpha_iters} if method == "alpha-crown" else {}
        res = bounder.bound(lo.to(dtype), hi.to(dtype), C=C, method=method, need_A=need_A, **extra)
        row_lb = res.lower - d
        return row_lb, self.rows.reduce(row_lb), res.A

    def _alpha_pass(self, lo, hi, depth, bounds, bounder, dtype, margin, pay: bool):
        """Re-bound with alpha-CROWN the open boxes that qualify (see BabConfig).

        lo, hi: (N, n); depth: (N,) int64; bounds: (row_lb (N, m), val (N,), A or None).
        pay: charge ``alpha_iters`` per box to the budget (search) or not (re-check).
        Returns the new bounds and a (N,) bool mask of the boxes alpha-CROWN bounded.
        """
        cfg = self.cfg
        row_lb, val, A = bounds
        used = torch.zeros(val.shape[0], dtype=torch.bool)
        if not self.alpha_on or val.shape[0] == 0:
            return bounds, used
        cand = (val <= margin) & (depth >= cfg.alpha_depth)
        if cfg.alpha_gap is not None:
            cand &= val >= -float(cfg.alpha_gap)
        idx = cand.nonzero().flatten()
        if pay:
            idx = self._afford(idx, val, cfg.alpha_iters)
        if idx.numel() == 0:
            return bounds, used
        # need_A=False: alpha-CROWN's plane is its last iterate's and, measured on a
        # ReLU net, steered the split choice badly (1.8x more splits than CROWN's plane)
        try:
            r2, _, _ = self._bound(bounder, lo[idx], hi[idx], dtype, False, method="alpha-crown")
        except Exception as exc:
            if not _alpha_unavailable(exc):
                raise
            # the CROWN bounds stand; do not try again in this search
            self.alpha_on = False
            return bounds, used
        k = int(idx.numel())
        self.alpha_boxes += k
        self.boxes += k * cfg.alpha_iters
        if pay:
            self.search_boxes += k * cfg.alpha_iters
        row_lb = row_lb.clone()
        # both are sound lower bounds of the same rows, so their max is one too
        row_lb[idx] = torch.maximum(row_lb[idx], r2.to(row_lb.dtype))
        used[idx] = True
        return (row_lb, self.rows.reduce(row_lb), A), used

    def _afford(self, idx: torch.Tensor, val: torch.Tensor, cost: int) -> torch.Tensor:
        """Of the boxes ``idx`` (into val (N,)), those the budget left can pay ``cost`` boxes
        each for: all of them, or the ones closest to certification (highest bound;
        deterministic, ties by index)."""
        room = self._budget_left()
        if room < float(idx.numel() * cost):
            keep = int(max(0.0, room) // cost)
            order = torch.argsort(val[idx], descending=True, stable=True)[:keep]
            idx = idx[order].sort().values
        return idx

    def _open_rows(self, val: torch.Tensor, margin: float, pay: bool) -> torch.Tensor:
        """Indices of the open boxes (val <= margin) a second bound pass takes: all of
        them, or when it charges the budget (pay) those the budget left pays for."""
        idx = (val <= margin).nonzero().flatten()
        return self._afford(idx, val, 1) if pay else idx

    def _merge(self, row_lb: torch.Tensor, idx: torch.Tensor, r2: torch.Tensor, pay: bool) -> torch.Tensor:
        """Charge a second pass over boxes idx (one box each) and return the rowwise max of
        both bounds: each is a sound lower bound of the same rows, so their max is one too."""
        k = int(idx.numel())
        self.boxes += k
        if pay:
            self.search_boxes += k
        row_lb = row_lb.clone()
        row_lb[idx] = torch.maximum(row_lb[idx], r2.to(row_lb.dtype))
        return row_lb

    def _flip_pass(self, lo, hi, bounds, bounder, dtype, margin, pay: bool):
        """Bound the open boxes again with the flipped ReLU lower slopes (BabConfig.flip_slopes)
        and keep the rowwise max.  bounds: (row_lb (N, m), val (N,), A or None); the plane A
        stays the first pass's (the split choice reads it).  pay: charge the budget."""
        row_lb, val, A = bounds
        if not self.cfg.flip_slopes or self.cfg.method == "ibp" or val.shape[0] == 0:
            return bounds
        idx = self._open_rows(val, margin, pay)
        if idx.numel() == 0:
            return bounds
        r2, _, _ = self._bound(bounder, lo[idx], hi[idx], dtype, False, method="crown-flip")
        self.flip_boxes += int(idx.numel())
        row_lb = self._merge(row_lb, idx, r2, pay)
        return (row_lb, self.rows.reduce(row_lb), A)

    def _quad_pass(self, lo, hi, bounds, bounder, dtype, margin, pay: bool):
        """Bound the open boxes again with the quadratic head (BabConfig.quad_head) and keep
        the rowwise max.  bounds: (row_lb (N, m), val (N,), A or None); A stays CROWN's
        plane for the split choice (the quadratic's tangent plane at its minimiser is flat
        where the minimum is inside the box: on the 6-D closed loop, roa_small, smart
        branching took 103,536 boxes with it against 19,952 with CROWN's).  pay: charge
        the budget."""
        row_lb, val, A = bounds
        if not self.quad_on or val.shape[0] == 0:
            return bounds
        idx = self._open_rows(val, margin, pay)
        if idx.numel() == 0:
            return bounds
        C = self.C32 if dtype == torch.float32 else self.C64
        d = self.d32 if dtype == torch.float32 else self.d64
        try:
            q = bounder.quad_bound(lo[idx].to(dtype), hi[idx].to(dtype), C, rows=idx)
        except (ValueError, NotImplementedError) as exc:
            # no quadratic bound for these boxes (e.g. a leaf CROWN refuses): the CROWN
            # bounds stand, which is sound; say so once
            if not self.quad_note:
                self.quad_note = f"quadratic bound failed on a batch ({type(exc).__name__}: {exc})"
            return bounds
        self.quad_boxes += int(idx.numel())
        row_lb = self._merge(row_lb, idx, q.lower - d.to(q.lower.dtype), pay)
        val2 = self.rows.reduce(row_lb)
        self.quad_certified += int(((val2[idx] > margin) & ~(val[idx] > margin)).sum())
        return (row_lb, val2, A)

    def _lp_pass(self, lo, hi, vol, depth) -> torch.Tensor:
        """LP-bound the open boxes at depth >= lp_depth while the budget pays; book the ones
        it certifies.  lo, hi: (N, n); vol, depth: (N,).  Returns the (N,) certified mask."""
        cfg = self.cfg
        done = torch.zeros(lo.shape[0], dtype=torch.bool)
        idx = (depth >= cfg.lp_depth).nonzero().flatten().tolist()
        lo64, hi64 = lo.double().numpy(), hi.double().numpy()
        for i in idx:
            if self._budget_left() < cfg.lp_cost + 2 * self._k():
                break
            self.deadline.check()
            self.lp_boxes += 1
            self.boxes += cfg.lp_cost
            self.search_boxes += cfg.lp_cost
            try:
                value = self.lp.bound(lo64[i], hi64[i]).value
            except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
                # an LP that cannot be set up or solved certifies nothing (sound); say so once
                if not self.lp_note:
                    self.lp_note = f"LP failed on a box ({type(exc).__name__}: {exc})"
                continue
            if value > cfg.float64_margin:
                done[i] = True
                self.lp_certified += 1
                self.certified += float(vol[i])
        return done

    def _rank_dims(self, lo, hi, row_lb, A) -> torch.Tensor:
        """(N, n) preference for splitting each dimension of each box (higher first)."""
        w = hi - lo
        rel = w.to(torch.float64) / (self.rel_scale if self.cfg.relative_widths else 1.0)
        if self.cfg.branching == "widest" or A is None:
            return rel
        # Splitting dim i halves the box in i, so the parent's linear bound already
        # gains |A_ki| w_i / 2 on each child: estimate each term's best row after the
        # split and prefer the dimension that most raises the worst term.
        est = row_lb.unsqueeze(2) + 0.5 * A.abs() * w.unsqueeze(1).to(A.dtype)
        score = self.rows.reduce_split(est).to(torch.float64)
        score = torch.where(w > self.cfg.min_width, score, torch.full_like(score, -torch.inf))
        # Break ties towards the wider dimension, explicitly: argmax and topk break ties
        # differently, and with a flat estimate (e.g. A = 0 when a guard term gives a
        # constant bound) an implicit tie-break kept splitting one narrow dimension
        # forever while the aspect guard below looked at another.
        score = score + 1e-9 * (1.0 + score.abs().nan_to_num(0.0, 0.0, 0.0)) * rel / rel.max(dim=1, keepdim=True).values
        # |A| w is blind to dimensions that loosen the relaxation without showing in
        # the lower bound's slope (e.g. a dead-ReLU direction): such a dimension would
        # never be split and the box would never shrink.  Cap the aspect ratio of
        # boxes relative to the case box so every dimension eventually shrinks.
        idx = torch.arange(w.shape[0])
        best = score.argmax(dim=1)
        too_flat = rel.max(dim=1).values > self.cfg.aspect_guard * rel[idx, best]
        forced = rel.argmax(dim=1)
        score[idx[too_flat], forced[too_flat]] = torch.inf
        if self.cfg.branching == "mixed" and self._batches % 2 == 1:
            # every other batch splits the (relatively) widest dimension
            return rel
        return score

    def _candidate_dims(self, lo, hi, row_lb, A) -> torch.Tensor:
        """(N, k) dimensions whose split is tried; k = 1 except for fsb."""
        rank = self._rank_dims(lo, hi, row_lb, A)
        k = 1
        if self.cfg.branching == "fsb":
            k = min(self.cfg.fsb_candidates, int((self.case_w > 0).sum()) or 1, rank.shape[1])
        dims = torch.topk(rank, k, dim=1).indices
        if k > 1:
            # always give the relatively widest dimension a chance
            rel_w = ((hi - lo).to(torch.float64)
                     / (self.rel_scale if self.cfg.relative_widths else 1.0)).argmax(dim=1)
            has = (dims == rel_w.unsqueeze(1)).any(dim=1)
            dims[~has, -1] = rel_w[~has]
        return dims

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
        lo0 = torch.as_tensor(self.case.lower, dtype=torch.float32).unsqueeze(0)
        hi0 = torch.as_tensor(self.case.upper, dtype=torch.float32).unsqueeze(0)
        # float32 rounding of the case box must not shrink it: widen outward.
        lo0 = torch.where(lo0.double() > torch.as_tensor(self.case.lower), torch.nextafter(lo0, lo0 - 1), lo0)
        hi0 = torch.where(hi0.double() < torch.as_tensor(self.case.upper), torch.nextafter(hi0, hi0 + 1), hi0)
        self.need_A = cfg.branching != "widest" and cfg.method != "ibp"
        main = Frontier(max_boxes=cfg.max_frontier)
        strict = Frontier(max_boxes=cfg.max_frontier)   # float64-only boxes
        # provisionally certified (float32): (lo, hi, vol, depth, certified only by alpha)
        self._pending: List[tuple] = []
        sink = self._pending if cfg.confirm_float64 else None
        try:
            with self.deadline.in_phase("branch-and-bound"):
                return self._search(lo0, hi0, main, strict, sink)
        except NotImplementedError as exc:
            # the bounder refuses (e.g. a denominator interval containing 0): nothing is
            # claimed for the open boxes
            return self._outcome(UNKNOWN, f"bound refused: {exc}", SEARCH_LIMIT)
        except DeadlineExceeded as exc:
            # provisionally certified boxes not yet re-checked in float64 do not count
            return self._outcome(TIMEOUT, f"{exc} (wall-clock cap)", WALL_CAP)

    def _search(self, lo0, hi0, main: Frontier, strict: Frontier, sink) -> CaseOutcome:
        cfg = self.cfg
        vol0 = torch.ones(1, dtype=torch.float64)
        d0 = torch.zeros(1, dtype=torch.int64)
        if self.budget is not None and self.budget < 1:
            return self._outcome(UNKNOWN, "box budget spent before this case", BUDGET)
        self.search_boxes += 1
        if cfg.search_float64:
            lo0 = torch.as_tensor(self.case.lower, dtype=torch.float64).unsqueeze(0)
            hi0 = torch.as_tensor(self.case.upper, dtype=torch.float64).unsqueeze(0)
            if self._classify(lo0, hi0, vol0, d0, self.b64, torch.float64, strict, None):
                return self._outcome(SAT)
        elif self._classify(lo0, hi0, vol0, d0, self.b32, torch.float32, main, sink):
            return self._outcome(SAT)
        while len(main) or len(strict) or self._pending:
            self.deadline.check()
            spent = self._budget_left() < 2 * self._k()
            if self._pending and (sum(p[0].shape[0] for p in self._pending) >= cfg.batch_size
                                  or not len(main) or spent):
                if self._confirm64(strict):
                    return self._outcome(SAT)
                continue
            if spent:
                return self._outcome(UNKNOWN, f"box budget of {self.budget} boxes spent "
                                     f"({self.search_boxes} bounded)", BUDGET)
            if len(strict):
                sat = self._expand(strict, self.b64, torch.float64, None)
            else:
                sat = self._expand(main, self.b32, torch.float32, sink)
            if sat:
                return self._outcome(SAT)
            if self._stuck:
                # book what float32 already certified before giving up (float64-confirmed)
                if self._pending and self._confirm64(strict):
                    return self._outcome(SAT)
                return self._outcome(UNKNOWN, self._stuck, SEARCH_LIMIT)
        return self._outcome(UNSAT)

    _stuck: str = ""

    def _k(self) -> int:
        """Children bounded per split: 2 per candidate dimension."""
        return self.cfg.fsb_candidates if self.cfg.branching == "fsb" else 1

    def _budget_left(self) -> float:
        return float("inf") if self.budget is None else self.budget - self.search_boxes

    def _classify(self, lo, hi, vol, depth, bounder, dtype, frontier: Frontier, sink,
                  bounds=None, alpha_used=None) -> bool:
        """Bound boxes (unless ``bounds`` are given; then ``alpha_used`` (N,) marks the
        boxes whose bounds include alpha-CROWN), book the certified ones, probe the open
        ones for counterexamples and push them.  depth: (N,) split depth of each box.
        True on a confirmed SAT."""
        cfg = self.cfg
        margin = 0.0 if dtype == torch.float32 else cfg.float64_margin
        if bounds is None:
            # only the case box comes here (its count was charged by the caller)
            bounds = self._bound(bounder, lo, hi, dtype, self.need_A)
            self.boxes += lo.shape[0]
            bounds = self._flip_pass(lo, hi, bounds, bounder, dtype, margin, pay=True)
            bounds = self._quad_pass(lo, hi, bounds, bounder, dtype, margin, pay=True)
            bounds, alpha_used = self._alpha_pass(lo, hi, depth, bounds, bounder, dtype, margin, pay=True)
        row_lb, val, A = bounds
        cert = val > margin
        if alpha_used is None:
            alpha_used = torch.zeros_like(cert)
        if bool(cert.any()):
            if sink is None:
                self.certified += float(vol[cert].sum())
                self.alpha_certified += int((cert & alpha_used).sum())
            else:
                sink.append((lo[cert], hi[cert], vol[cert], depth[cert], alpha_used[cert]))
        op = ~cert
        if bool(op.any()):
            lo, hi, vol, row_lb, val, depth = lo[op], hi[op], vol[op], row_lb[op], val[op], depth[op]
            A = A[op] if A is not None else None
            if (self.lp is None and not self.lp_note and cfg.lp_depth is not None
                    and bool((depth >= cfg.lp_depth).any())):
                self.lp, self.lp_note = self._make_lp(self.b64)
            if self.lp is not None:
                keep = ~self._lp_pass(lo, hi, vol, depth)
                if not bool(keep.any()):
                    self._report()
                    return False
                lo, hi, vol, row_lb, val, depth = lo[keep], hi[keep], vol[keep], row_lb[keep], val[keep], depth[keep]
                A = A[keep] if A is not None else None
            vmin = float(val.min())
            self.min_lb = vmin if self.min_lb is None else min(self.min_lb, vmin)
            if self._try_candidates(self._minimiser_points(lo.float(), hi.float(), row_lb, A)):
                return True
            frontier.push(lo=lo, hi=hi, vol=vol, row_lb=row_lb, val=val, A=A, depth=depth)
        self._report()
        return False

    def _expand(self, frontier: Frontier, bounder, dtype, sink) -> bool:
        """Pop open boxes, split each (trying k candidate dimensions for fsb), classify
        the children of the chosen split.  True on a confirmed SAT."""
        cfg = self.cfg
        self._batches += 1
        k = self._k()
        # never bound past the budget: shrink the last batch to fit (the caller has
        # checked that at least one split fits)
        room = min(cfg.batch_size, self._budget_left())
        box = frontier.pop(max(1, int(room // (2 * k))))
        lo, hi, vol, depth = box["lo"], box["hi"], box["vol"], box["depth"]
        if self._batches % cfg.attack_every == 0:
            worst = torch.argsort(box["val"])[: cfg.attack_boxes]
            if self.attack(lo[worst].float(), hi[worst].float()):
                return True
        splittable = (hi - lo).max(dim=1).values > cfg.min_width
        if not bool(splittable.all()):
            self._stuck = (f"{int((~splittable).sum())} box(es) narrower than "
                           f"{cfg.min_width:g} stay open (no counterexample confirmed)")
            return False
        row_lb0, A0 = box["row_lb"], box.get("A")
        # A small frontier would mean many small, overhead-bound calls: split such
        # boxes several levels deep at once (dimension choices from the parent's
        # bound with the children's widths), so each call bounds about a batch.
        levels = 0
        while (lo.shape[0] * 2 * k * 2 <= room and levels < cfg.max_multi_split
               and bool(((hi - lo).max(dim=1).values > 2 * cfg.min_width).all())):
            d1 = self._candidate_dims(lo, hi, row_lb0, A0)[:, 0]
            lo, hi = split_boxes(lo, hi, d1)
            vol = torch.cat([0.5 * vol, 0.5 * vol])
            depth = torch.cat([depth + 1, depth + 1])
            row_lb0 = torch.cat([row_lb0, row_lb0])
            A0 = torch.cat([A0, A0]) if A0 is not None else None
            levels += 1
        dims = self._candidate_dims(lo, hi, row_lb0, A0)   # (N, k)
        N, k = dims.shape
        kids_lo, kids_hi = [], []
        for j in range(k):
            a, b = split_boxes(lo, hi, dims[:, j])
            kids_lo.append(a); kids_hi.append(b)
        clo, chi = torch.cat(kids_lo), torch.cat(kids_hi)            # (k*2N, n)
        row_lb, val, A = self._bound(bounder, clo, chi, dtype, self.need_A)
        self.boxes += clo.shape[0]
        self.search_boxes += clo.shape[0]
        if k > 1:
            # keep, per parent, the split whose worse child has the highest bound
            v = val.view(k, 2, N)
            pick = v.min(dim=1).values.argmax(dim=0)                      # (N,)
            sel = (pick.view(1, N) * 2 * N + torch.arange(N).view(1, N)
                   + torch.tensor([0, N]).view(2, 1)).reshape(-1)         # left kids, then right
            clo, chi, row_lb, val = clo[sel], chi[sel], row_lb[sel], val[sel]
            A = A[sel] if A is not None else None
        cvol = torch.cat([0.5 * vol, 0.5 * vol])
        cdepth = torch.cat([depth + 1, depth + 1])
        margin = 0.0 if dtype == torch.float32 else cfg.float64_margin
        bounds = self._flip_pass(clo, chi, (row_lb, val, A), bounder, dtype, margin, pay=True)
        bounds = self._quad_pass(clo, chi, bounds, bounder, dtype, margin, pay=True)
        bounds, used = self._alpha_pass(clo, chi, cdepth, bounds, bounder, dtype, margin, pay=True)
        return self._classify(clo, chi, cvol, cdepth, bounder, dtype, frontier, sink,
                              bounds=bounds, alpha_used=used)

    def _confirm64(self, strict: Frontier) -> bool:
        """Re-bound provisionally certified float32 boxes in float64; a box that fails is
        searched further in float64 only."""
        lo = torch.cat([p[0] for p in self._pending]).double()
        hi = torch.cat([p[1] for p in self._pending]).double()
        vol = torch.cat([p[2] for p in self._pending])
        depth = torch.cat([p[3] for p in self._pending])
        by_alpha = torch.cat([p[4] for p in self._pending])
        self._pending.clear()
        bounds = self._bound(self.b64, lo, hi, torch.float64, self.need_A)
        self.boxes += lo.shape[0]
        # float32 may have needed the flipped slopes for these (not charged, as below)
        bounds = self._flip_pass(lo, hi, bounds, self.b64, torch.float64, self.cfg.float64_margin, pay=False)
        # float32 may have needed the quadratic head (not charged either)
        bounds = self._quad_pass(lo, hi, bounds, self.b64, torch.float64, self.cfg.float64_margin, pay=False)
        used = torch.zeros_like(by_alpha)
        if bool(by_alpha.any()):
            # float32 needed alpha-CROWN for these: plain CROWN in float64 would almost
            # always fail them again, so re-check them the same way (not charged: at most
            # one re-check per certified box, as for plain boxes)
            row_lb, val, A = bounds
            cand = by_alpha & ~(val > self.cfg.float64_margin)
            idx = cand.nonzero().flatten()
            r2 = None
            if idx.numel():
                try:
                    r2, _, _ = self._bound(self.b64, lo[idx], hi[idx], torch.float64, False,
                                           method="alpha-crown")
                except Exception as exc:
                    if not _alpha_unavailable(exc):
                        raise
                    # these boxes stay uncertified and are searched in float64 (sound;
                    # the float32 gain is lost)
            if r2 is not None:
                self.alpha_boxes += int(idx.numel())
                self.boxes += int(idx.numel()) * self.cfg.alpha_iters
                row_lb = row_lb.clone()
                row_lb[idx] = torch.maximum(row_lb[idx], r2)
                used[idx] = True
                bounds = (row_lb, self.rows.reduce(row_lb), A)
        return self._classify(lo, hi, vol, depth, self.b64, torch.float64, strict, None,
                              bounds=bounds, alpha_used=used)

    def _report(self) -> None:
        if self.progress is not None:
            self.progress(self.certified, self.boxes)

    def _outcome(self, verdict: str, message: str = "", stopped_by: Optional[str] = None) -> CaseOutcome:
        return CaseOutcome(verdict=verdict, boxes=self.boxes,
                           certified_volume=1.0 if verdict == UNSAT else min(self.certified, 1.0),
                           counterexamples=self.cex, min_lower_bound=self.min_lb, message=message,
                           search_boxes=self.search_boxes, stopped_by=stopped_by,
                           alpha_boxes=self.alpha_boxes, alpha_certified=self.alpha_certified,
                           lp_boxes=self.lp_boxes, lp_certified=self.lp_certified,
                           lp_note=self.lp_note, quad_boxes=self.quad_boxes,
                           quad_certified=self.quad_certified, quad_note=self.quad_note)
