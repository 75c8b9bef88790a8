"""Independent re-evaluation of counterexample candidates.

A candidate found by PGD or a bound's minimiser is only a guess made with the
float32 torch module.  It becomes a counterexample after the *original* model
says so: the ONNX file in onnxruntime, or the torch module copied to float64
for in-memory models.  Inputs are snapped to values the evaluator really
receives (float32 for ONNX) that still lie inside the box.
"""
from __future__ import annotations

import contextlib
import copy
from typing import List, Optional

import numpy as np
import torch

from ..spec.spec import Case
from .result import Counterexample


def snap_into_box_float32(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> Optional[np.ndarray]:
    """Round x (n,) to float32 values inside [lo, hi]; None if the box holds no float32."""
    x32 = np.clip(x, lo, hi).astype(np.float32)
    for _ in range(4):  # one or two ulps at most are ever needed
        up = x32.astype(np.float64) > hi
        dn = x32.astype(np.float64) < lo
        if not (up.any() or dn.any()):
            return x32
        x32 = np.where(up, np.nextafter(x32, np.float32(-np.inf)), x32)
        x32 = np.where(dn, np.nextafter(x32, np.float32(np.inf)), x32)
    return None


class Confirmer:
    """Evaluates candidates with an evaluator independent of the float32 search.

    model: the torch module that was searched; onnx_path: the file it came from,
    if any (then onnxruntime on that file is the judge).
    """

    def __init__(self, model: torch.nn.Module, onnx_path: Optional[str] = None):
        self.onnx_path = onnx_path
        if onnx_path is not None:
            self.name = "onnxruntime"
            self._model64 = None
        else:
            self.name = "torch-float64"
            self._model64 = copy.deepcopy(model).to(torch.float64).eval()

    def outputs(self, x: np.ndarray) -> np.ndarray:
        """x (N, n_in) -> outputs (N, n_out) float64, from the independent evaluator."""
        if self.onnx_path is not None:
            from ..spec.ort import run_onnx
            return np.asarray(run_onnx(self.onnx_path, x.astype(np.float32)), dtype=np.float64)
        with torch.no_grad():
            return self._model64(torch.as_tensor(x, dtype=torch.float64)).numpy()

    def confirm(self, case: Case, candidates: np.ndarray, deadline=None,
                chunk: int = 64) -> List[Counterexample]:
        """Return the candidates (K, n_in) that really violate ``case``, re-evaluated.

        deadline: a :class:`~corwa_crown.verify.deadline.Deadline` checked before each
        chunk of ``chunk`` candidates (files with a fixed batch of 1 are evaluated one
        sample at a time, which adds up on big graphs).
        """
        pts = []
        for x in np.atleast_2d(candidates):
            if self.onnx_path is not None:
                xs = snap_into_box_float32(x, case.lower, case.upper)
                if xs is None:
                    continue
                pts.append(xs.astype(np.float64))
            else:
                pts.append(np.clip(x, case.lower, case.upper))
        if not pts:
            return []
        X = unique_rows(np.stack(pts))
        parts = []
        with (deadline.in_phase("confirmation") if deadline is not None else contextlib.nullcontext()):
            for i in range(0, X.shape[0], chunk):
                if deadline is not None:
                    deadline.check()
                parts.append(self.outputs(X[i:i + chunk]))
        Y = np.concatenate(parts)
        ok = case.contains(X) & case.violated(Y)
        return [Counterexample(x=X[i].copy(), y=Y[i].copy(), checked_by=self.name)
                for i in np.nonzero(ok)[0]]


def unique_rows(X: np.ndarray) -> np.ndarray:
    """The distinct rows of X (K, n), in order of first appearance."""
    _, first = np.unique(X, axis=0, return_index=True)
    return X[np.sort(first)]


def add_new(found: List[Counterexample], more: List[Counterexample]) -> List[Counterexample]:
    """Append to ``found`` the counterexamples of ``more`` whose input is not there yet;
    returns the ones added (PGD restarts and probes often land on the same point)."""
    seen = {np.asarray(c.x, dtype=np.float64).tobytes() for c in found}
    added = []
    for c in more:
        key = np.asarray(c.x, dtype=np.float64).tobytes()
        if key not in seen:
            seen.add(key)
            found.append(c)
            added.append(c)
    return added
