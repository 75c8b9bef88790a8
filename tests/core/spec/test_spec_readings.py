"""Strict (Y > t) and non-strict (Y >= t) readings of a Spec at the boundary, in float32
(ONNX, confirmed by onnxruntime) and float64 (torch module), and deduplicated counterexamples."""
import numpy as np
import pytest
import torch

from corwa_crown import Spec, export_onnx, verify
from corwa_crown.spec.vnnlib import format_vnnlib, parse_vnnlib


class _Affine(torch.nn.Module):
    """y = w x + c, a single Linear layer (exact in float32 and float64 for these values)."""

    def __init__(self, w, c, dtype=torch.float32):
        super().__init__()
        self.lin = torch.nn.Linear(len(w), 1).to(dtype)
        with torch.no_grad():
            self.lin.weight.copy_(torch.as_tensor([w], dtype=dtype))
            self.lin.bias.fill_(c)

    def forward(self, x):
        return self.lin(x)


def test_term_violation_at_the_threshold():
    y = np.array([[0.0], [-1e-300], [1e-300]])
    strict_violation = Spec.all_at_least([0.0], [1.0]).cases[0]       # property y >= 0
    closed_violation = Spec.all_greater_than([0.0], [1.0]).cases[0]   # property y > 0
    assert strict_violation.violated(y).tolist() == [False, True, False]
    assert closed_violation.violated(y).tolist() == [True, True, False]
    # all_nonnegative is the README's reading: outputs >= 0
    assert Spec.all_nonnegative([0.0], [1.0]).cases[0].terms[0].strict is True
    assert Spec.all_nonnegative([0.0], [1.0]).cases[0].violated(y).tolist() == [False, True, False]


def _relu_onnx(tmp_path):
    path = tmp_path / "relu.onnx"
    export_onnx(torch.nn.ReLU(), 1, path)
    return str(path)


@pytest.mark.parametrize("where", ["float64-module", "float32-onnx"])
def test_relu_at_zero_is_sat_only_in_the_strict_reading(where, tmp_path):
    """relu(x) on [0, 1] is 0 at x = 0: a violation of y > 0, none of y >= 0."""
    model = torch.nn.ReLU().double() if where == "float64-module" else _relu_onnx(tmp_path)
    strict = verify(model, Spec.all_greater_than([0.0], [1.0]), timeout=20)
    assert strict.verdict == "sat"
    assert strict.counterexamples and all(c.y[0] == 0.0 and c.x[0] == 0.0 for c in strict.counterexamples)
    assert strict.counterexamples[0].checked_by == ("torch-float64" if where == "float64-module" else "onnxruntime")
    loose = verify(model, Spec.all_at_least([0.0], [1.0]), timeout=20)
    assert loose.verdict != "sat" and not loose.counterexamples
    # certification needs a float64 bound above BabConfig.float64_margin, so the box at
    # x = 0 stays open: never unsat by rounding, never sat either
    assert loose.verdict in ("unknown", "timeout") and loose.certified_fraction > 0.999


def test_threshold_reached_exactly_at_a_float64_corner():
    """y = x on [0.1, 1] with t = 0.1: equal to t only at x = 0.1, which is no float32
    number; the exact float64 corner is probed, so the strict reading finds it."""
    model = _Affine([1.0], 0.0, dtype=torch.float64)
    strict = verify(model, Spec.all_greater_than([0.1], [1.0], threshold=0.1), timeout=20)
    assert strict.verdict == "sat" and strict.counterexamples[0].x[0] == 0.1
    assert strict.counterexamples[0].y[0] == 0.1
    loose = verify(model, Spec.all_at_least([0.1], [1.0], threshold=0.1), timeout=20)
    assert loose.verdict != "sat" and not loose.counterexamples


def test_just_below_the_threshold_is_sat_in_both_readings():
    """y = x - 1e-9 on [0, 1]: the non-strict reading still finds a real violation (float64)."""
    model = _Affine([1.0], -1e-9, dtype=torch.float64)
    for make in (Spec.all_at_least, Spec.all_greater_than):
        r = verify(model, make([0.0], [1.0]), timeout=20)
        assert r.verdict == "sat" and r.counterexamples[0].y[0] < 0.0


def test_clear_margin_is_unsat_in_both_readings(tmp_path):
    path = tmp_path / "aff.onnx"
    export_onnx(_Affine([1.0, -1.0], 2.5), 2, path)   # y = x0 - x1 + 2.5 >= 0.5 on [0, 1]^2
    for make in (Spec.all_at_least, Spec.all_greater_than):
        assert verify(str(path), make([0.0, 0.0], [1.0, 1.0]), timeout=20).verdict == "unsat"


def test_vnnlib_writes_the_closed_form_and_says_so():
    loose = format_vnnlib(Spec.all_at_least([0.0], [1.0]))
    strict = format_vnnlib(Spec.all_greater_than([0.0], [1.0]))
    assert "(assert (<= Y_0 0.0))" in loose and "(assert (<= Y_0 0.0))" in strict
    assert "stricter property Y > t" in loose and "stricter" not in strict
    # the file reads back as the closed violation (the strict property)
    back = parse_vnnlib(loose, n_in=1, n_out=1)
    assert back.cases[0].terms[0].strict is False


def test_counterexamples_are_not_repeated():
    model = _Affine([0.0, 0.0], -1.0)   # violates everywhere: every probe and PGD start is a counterexample
    r = verify(model, Spec.all_at_least([0.0, 0.0], [1.0, 1.0]), timeout=20)
    assert r.verdict == "sat" and len(r.counterexamples) > 1
    xs = [tuple(c.x) for c in r.counterexamples]
    assert len(set(xs)) == len(xs)
