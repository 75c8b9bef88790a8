"""Verification specifications: input boxes plus an output constraint.

A :class:`Spec` follows the VNN-LIB convention: it describes the *violation*.
The property holds (verdict ``unsat``) when no input in any case's box produces
an output satisfying any of that case's terms.

    violation  <=>  OR_cases ( x in [lower, upper]  AND  OR_terms ( A y <= b ) )

where ``A y <= b`` is a conjunction of linear rows over the network output y
(``A y < b`` for a term marked ``strict``).  An input disjunction (several boxes)
and an output DNF become the product of boxes and terms, which is how VNN-COMP
files with ``(or (and X...) ...)`` read.

Two readings of "the outputs are at least t" exist and both are offered:

* non-strict, ``Spec.all_at_least`` (also ``Spec.all_nonnegative``): every
  Y_j >= t; the violation is Y_j < t (strict terms), so an output exactly at t is
  no counterexample.  This is the reading of the certificate conditions
  ("outputs must be >= 0").
* strict, ``Spec.all_greater_than``: every Y_j > t; the violation is Y_j <= t,
  which is what a VNN-LIB file with ``(<= Y_j t)`` states.

Either way ``unsat`` rests on a float64 lower bound above a small positive
margin (``BabConfig.float64_margin``), which proves the strict reading and so
both; the readings differ in which points count as counterexamples.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence

import numpy as np


class SpecError(ValueError):
    """A specification that cannot be used (bad shapes, lower > upper, NaN...)."""


@dataclass
class Term:
    """One conjunction of linear output rows: violated-when ``A @ y <= b`` (all rows),
    or ``A @ y < b`` (all rows) when ``strict``.

    A: (m, n_out) float64, b: (m,) float64.
    """

    A: np.ndarray
    b: np.ndarray
    strict: bool = False

    def __post_init__(self) -> None:
        self.A = np.atleast_2d(np.asarray(self.A, dtype=np.float64))
        self.b = np.atleast_1d(np.asarray(self.b, dtype=np.float64))
        if self.A.shape[0] != self.b.shape[0]:
            raise SpecError(f"term has {self.A.shape[0]} rows in A but {self.b.shape[0]} in b")
        if not (np.all(np.isfinite(self.A)) and np.all(np.isfinite(self.b))):
            raise SpecError("term coefficients must be finite")

    def margins(self, y: np.ndarray) -> np.ndarray:
        """Row margins ``A y - b`` for outputs y of shape (N, n_out) -> (N, m).

        The term is violated at a point iff every margin is <= 0.
        """
        return np.asarray(y, dtype=np.float64) @ self.A.T - self.b

    def violates(self, y: np.ndarray) -> np.ndarray:
        """Boolean (N,) mask: outputs y (N, n_out) at which every row is violated
        (margin < 0 for a strict term, <= 0 otherwise)."""
        m = self.margins(y)
        return np.all(m < 0.0 if self.strict else m <= 0.0, axis=1)


@dataclass
class Case:
    """An input box with the output terms that count as a violation inside it.

    lower, upper: (n_in,) float64 bounds of the box (inclusive).
    """

    lower: np.ndarray
    upper: np.ndarray
    terms: List[Term]

    def __post_init__(self) -> None:
        self.lower = np.asarray(self.lower, dtype=np.float64).reshape(-1)
        self.upper = np.asarray(self.upper, dtype=np.float64).reshape(-1)
        if self.lower.shape != self.upper.shape:
            raise SpecError(f"box bounds have shapes {self.lower.shape} and {self.upper.shape}")
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))):
            bad = np.where(~(np.isfinite(self.lower) & np.isfinite(self.upper)))[0]
            raise SpecError(f"box bounds must be finite; input(s) {bad.tolist()} are not")
        bad = np.where(self.lower > self.upper)[0]
        if bad.size:
            i = int(bad[0])
            raise SpecError(
                f"box has lower > upper for X_{i}: {self.lower[i]!r} > {self.upper[i]!r}")
        if not self.terms:
            raise SpecError("a case needs at least one output term")

    def violated(self, y: np.ndarray) -> np.ndarray:
        """Boolean (N,) mask: which outputs y (N, n_out) satisfy some term (i.e. violate)."""
        out = np.zeros(np.asarray(y).shape[0], dtype=bool)
        for t in self.terms:
            out |= t.violates(y)
        return out

    def contains(self, x: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean (N,) mask: which inputs x (N, n_in) lie in the box (with tolerance)."""
        x = np.asarray(x, dtype=np.float64)
        return np.all((x >= self.lower - tol) & (x <= self.upper + tol), axis=1)


@dataclass
class Spec:
    """A disjunction of :class:`Case` s over a network with n_in inputs and n_out outputs."""

    n_in: int
    n_out: int
    cases: List[Case]
    source: Optional[str] = None  # file the spec came from, for messages

    def __post_init__(self) -> None:
        if not self.cases:
            raise SpecError("a spec needs at least one case")
        for k, c in enumerate(self.cases):
            if c.lower.shape[0] != self.n_in:
                raise SpecError(f"case {k}: box has {c.lower.shape[0]} inputs, spec declares {self.n_in}")
            for t in c.terms:
                if t.A.shape[1] != self.n_out:
                    raise SpecError(
                        f"case {k}: output term has {t.A.shape[1]} columns, spec declares {self.n_out} outputs")

    # -- constructors -------------------------------------------------------
    @classmethod
    def _all_outputs(cls, lower, upper, n_out: int, threshold: float, boxes, strict_violation: bool) -> "Spec":
        n_out = int(n_out)
        terms = []
        for j in range(n_out):
            a = np.zeros((1, n_out))
            a[0, j] = 1.0
            terms.append(Term(a, np.array([threshold], dtype=np.float64), strict=strict_violation))
        pairs = [(lower, upper)] + list(boxes or [])
        cases = [Case(lo, hi, list(terms)) for lo, hi in pairs]
        return cls(n_in=cases[0].lower.shape[0], n_out=n_out, cases=cases)

    @classmethod
    def all_at_least(cls, lower: Sequence[float] | np.ndarray, upper: Sequence[float] | np.ndarray,
                     n_out: int = 1, threshold: float = 0.0,
                     boxes: Optional[Sequence[tuple]] = None) -> "Spec":
        """Non-strict reading: "every output Y_j >= threshold on the box(es)".

        The violation is ``OR_j Y_j < threshold``: an output equal to the threshold
        is not a counterexample.  ``boxes`` is an optional list of extra (lower,
        upper) pairs forming an input disjunction with the first.
        """
        return cls._all_outputs(lower, upper, n_out, threshold, boxes, strict_violation=True)

    @classmethod
    def all_greater_than(cls, lower: Sequence[float] | np.ndarray, upper: Sequence[float] | np.ndarray,
                         n_out: int = 1, threshold: float = 0.0,
                         boxes: Optional[Sequence[tuple]] = None) -> "Spec":
        """Strict reading: "every output Y_j > threshold on the box(es)".

        The violation is ``OR_j Y_j <= threshold`` (what VNN-LIB's ``(<= Y_j t)``
        states): an output equal to the threshold is a counterexample.
        """
        return cls._all_outputs(lower, upper, n_out, threshold, boxes, strict_violation=False)

    @classmethod
    def all_nonnegative(cls, lower: Sequence[float] | np.ndarray, upper: Sequence[float] | np.ndarray,
                        n_out: int = 1, threshold: float = 0.0,
                        boxes: Optional[Sequence[tuple]] = None) -> "Spec":
        """"Every output is >= threshold (default 0)": the same as :meth:`all_at_least`.

        This is the README's reading of a certificate condition.  Until issue 19 this
        constructor meant the strict y > threshold; that reading is now
        :meth:`all_greater_than`.
        """
        return cls.all_at_least(lower, upper, n_out=n_out, threshold=threshold, boxes=boxes)

    # -- evaluation helpers ----------------------------------------------------
    def is_violation(self, x: np.ndarray, y: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Boolean (N,) mask: x (N, n_in) inside some case's box with y (N, n_out) violating it."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        out = np.zeros(x.shape[0], dtype=bool)
        for c in self.cases:
            out |= c.contains(x, tol) & c.violated(y)
        return out

    def volume(self) -> float:
        """Sum of the case boxes' volumes (zero-width dimensions are ignored)."""
        total = 0.0
        for c in self.cases:
            w = c.upper - c.lower
            w = w[w > 0]
            total += float(np.prod(w)) if w.size else 1.0
        return total
