"""Tests for corwa_crown.spec.vnnlib: ACAS Xu facts, agreement with the PyPI ``vnnlib``
parser, round trips of random specs, semantics of nested formulas, and every error."""
from __future__ import annotations

import copy
import os
import re
import time
import warnings
from fractions import Fraction
from pathlib import Path
from typing import Callable, List, Tuple

import numpy as np
import pytest

from corwa_crown.spec.spec import Case, Spec, SpecError, Term
from corwa_crown.spec.vnnlib import (MAX_TERMS, VnnlibError, format_vnnlib, parse_vnnlib,
                                     read_vnnlib, write_vnnlib)

# ---------------------------------------------------------------------------------------
# helpers


def _acas_dir() -> Path:
    """The ACAS Xu vnnlib folder of the shared material (beside the repo, or inside it)."""
    here = Path(__file__).resolve()
    roots = [Path(os.environ["CORWA_SHARED"])] if os.environ.get("CORWA_SHARED") else []
    roots += [here.parents[4] / "shared", here.parents[3] / "shared"]
    for root in roots:
        d = root / "benchmarks" / "acasxu" / "vnnlib"
        if d.is_dir():
            return d
    pytest.skip("ACAS Xu VNN-LIB files not found: no benchmarks/acasxu/vnnlib under "
                + ", ".join(str(r) for r in roots) + " (shared/ not checked out beside the repo)")


def _acas(k: int) -> Path:
    return _acas_dir() / f"prop_{k}.vnnlib"


def _reference(path: Path, n_in: int, n_out: int):
    """Read with the independent PyPI parser (vnnlib==0.0.1.post1, VNN-COMP-1 compat API)."""
    from vnnlib.compat import read_vnnlib_simple
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # it warns about VNN-COMP's '-0.5' literals
        return read_vnnlib_simple(str(path), n_in, n_out)


def _canon_ref(ref) -> List[Tuple[tuple, tuple, list]]:
    """Reference result -> [(lower, upper, sorted terms)], terms as (A rows, b) float tuples."""
    out = []
    for box, terms in ref:
        b = np.asarray(box, dtype=np.float64)
        ts = sorted((tuple(np.asarray(A, np.float64).ravel()), tuple(np.asarray(r, np.float64).ravel()))
                    for A, r in terms)
        out.append((tuple(b[:, 0]), tuple(b[:, 1]), ts))
    return sorted(out)


def _canon_ours(spec: Spec) -> List[Tuple[tuple, tuple, list]]:
    out = []
    for c in spec.cases:
        ts = sorted((tuple(t.A.ravel()), tuple(t.b)) for t in c.terms)
        out.append((tuple(c.lower), tuple(c.upper), ts))
    return sorted(out)


def _assert_spec_equal(a: Spec, b: Spec) -> None:
    """Exact equality, including case and term order."""
    assert (a.n_in, a.n_out, len(a.cases)) == (b.n_in, b.n_out, len(b.cases))
    for ca, cb in zip(a.cases, b.cases):
        assert np.array_equal(ca.lower, cb.lower) and np.array_equal(ca.upper, cb.upper)
        assert len(ca.terms) == len(cb.terms)
        for ta, tb in zip(ca.terms, cb.terms):
            assert ta.A.shape == tb.A.shape
            assert np.array_equal(ta.A, tb.A) and np.array_equal(ta.b, tb.b)


def _value(rng: np.random.Generator) -> float:
    """Random float64 from a mix that stresses exact decimal round trips."""
    r = rng.random()
    if r < 0.15:
        return float(rng.integers(-3, 4))
    if r < 0.3:
        return float(np.sign(rng.normal()) * 10.0 ** rng.uniform(-300, 300))
    return float(rng.normal() * 10.0 ** rng.integers(-4, 5))


def _random_row(rng: np.random.Generator, n_out: int) -> Tuple[np.ndarray, float]:
    a = np.zeros(n_out)
    kind = rng.integers(0, 5)
    i, j = rng.choice(n_out, 2, replace=False)
    if kind == 0:                        # Y_i <= b or Y_i >= c
        a[i] = rng.choice([1.0, -1.0])
        return a, _value(rng)
    if kind == 1:                        # Y_i <= Y_j
        a[i], a[j] = 1.0, -1.0
        return a, 0.0
    if kind == 2:                        # zero row (writer must still keep it)
        return a, _value(rng)
    for k in range(n_out):               # general linear row
        if rng.random() < 0.7:
            a[k] = _value(rng)
    return a, _value(rng)


def _random_term(rng: np.random.Generator, n_out: int) -> Term:
    rows = [_random_row(rng, n_out) for _ in range(rng.integers(1, 4))]
    return Term(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))


def _random_spec(rng: np.random.Generator, shape: str) -> Spec:
    """shape: 'one' (1 case, 1 term), 'terms' (1 case, many terms), 'shared' (many cases
    with the same terms) or 'mixed' (many cases, own terms)."""
    n_in, n_out = int(rng.integers(1, 6)), int(rng.integers(2, 5))
    n_cases = 1 if shape in ("one", "terms") else int(rng.integers(2, 5))
    n_terms = 1 if shape == "one" else int(rng.integers(2, 5))
    shared = [_random_term(rng, n_out) for _ in range(n_terms)]
    cases = []
    for k in range(n_cases):
        lo = np.array([_value(rng) for _ in range(n_in)])
        hi = lo + np.abs([_value(rng) for _ in range(n_in)])
        flat = rng.random(n_in) < 0.2
        hi[flat] = lo[flat]                   # some zero-width inputs
        lo[0] = float(k)    # distinct boxes: identical boxes are merged on reading
        hi[0] = max(hi[0], lo[0])
        terms = shared if shape == "shared" else [_random_term(rng, n_out) for _ in range(n_terms)]
        cases.append(Case(lo, hi, terms))
    return Spec(n_in, n_out, cases)


HEAD = "\n".join(["(declare-const X_0 Real)", "(declare-const X_1 Real)",
                  "(declare-const Y_0 Real)", "(declare-const Y_1 Real)"])          # lines 1-4
BOX = "\n".join(["(assert (<= X_0 1.0))", "(assert (>= X_0 0.0))",
                 "(assert (<= X_1 1.0))", "(assert (>= X_1 -1.0))"])               # lines 5-8
OUT = "(assert (<= Y_0 Y_1))"                                                      # line 9


def _doc(*lines: str, head: str = HEAD, box: str = BOX, out: str = OUT) -> str:
    return "\n".join(p for p in (head, box, out) if p) + "\n" + "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# ACAS Xu


def _pairs(*pq: Tuple[int, int]) -> np.ndarray:
    """Rows Y_p - Y_q <= 0 as an A matrix over 5 outputs."""
    A = np.zeros((len(pq), 5))
    for r, (p, q) in enumerate(pq):
        A[r, p], A[r, q] = 1.0, -1.0
    return A


# Output terms as stated in the files: each term is a list of (p, q) for "Y_p <= Y_q".
ACAS_TERMS = {
    2: [[(1, 0), (2, 0), (3, 0), (4, 0)]],
    3: [[(0, 1), (0, 2), (0, 3), (0, 4)]],
    4: [[(0, 1), (0, 2), (0, 3), (0, 4)]],
    5: [[(0, 4)], [(1, 4)], [(2, 4)], [(3, 4)]],
    6: [[(1, 0)], [(2, 0)], [(3, 0)], [(4, 0)]],
    7: [[(3, 0), (3, 1), (3, 2)], [(4, 0), (4, 1), (4, 2)]],
    8: [[(2, 0), (2, 1)], [(3, 0), (3, 1)], [(4, 0), (4, 1)]],
    9: [[(0, 3)], [(1, 3)], [(2, 3)], [(4, 3)]],
    10: [[(1, 0)], [(2, 0)], [(3, 0)], [(4, 0)]],
}


def test_acas_prop1_box_and_threshold():
    spec = read_vnnlib(_acas(1), n_in=5, n_out=5)
    assert (spec.n_in, spec.n_out, len(spec.cases)) == (5, 5, 1)
    c = spec.cases[0]
    assert np.array_equal(c.lower, [0.6, -0.5, -0.5, 0.45, -0.5])
    assert np.array_equal(c.upper, [0.679857769, 0.5, 0.5, 0.5, -0.45])
    assert len(c.terms) == 1
    # (>= Y_0 3.991125645861615)  <=>  -Y_0 <= -3.991125645861615
    assert np.array_equal(c.terms[0].A, [[-1.0, 0, 0, 0, 0]])
    assert np.array_equal(c.terms[0].b, [-3.991125645861615])
    x = np.array([[0.65, 0, 0, 0.47, -0.47]] * 2)
    y = np.array([[3.9912256458616155, 0, 0, 0, 0], [3.99112564586161, 0, 0, 0, 0]])
    assert spec.is_violation(x, y).tolist() == [True, False]
    assert spec.source == str(_acas(1))


@pytest.mark.parametrize("k", sorted(ACAS_TERMS))
def test_acas_output_terms(k):
    spec = read_vnnlib(_acas(k), n_in=5, n_out=5)
    assert len(spec.cases) == (2 if k == 6 else 1)
    for c in spec.cases:
        assert len(c.terms) == len(ACAS_TERMS[k])
        for t, want in zip(c.terms, ACAS_TERMS[k]):
            assert np.array_equal(t.A, _pairs(*want))
            assert np.array_equal(t.b, np.zeros(len(want)))


def test_acas_specific_boxes():
    p4 = read_vnnlib(_acas(4)).cases[0]
    assert p4.lower[2] == p4.upper[2] == 0.0                    # equal bounds are allowed
    p6 = read_vnnlib(_acas(6))
    assert [(c.lower[1], c.upper[1]) for c in p6.cases] == [(0.11140846, 0.499999896),
                                                             (-0.499999896, -0.11140846)]
    for c in p6.cases:
        assert np.array_equal(c.lower[[0, 2, 3, 4]], [-0.129289109, -0.499999896, -0.5, -0.5])
        assert np.array_equal(c.upper[[0, 2, 3, 4]], [0.700434925, -0.499204121, 0.5, 0.5])
    p10 = read_vnnlib(_acas(10)).cases[0]
    assert (p10.lower[4], p10.upper[4], p10.lower[0]) == (0.0, 0.5, 0.268978427)


@pytest.mark.parametrize("k", range(1, 11))
def test_acas_agrees_with_reference_parser(k):
    ours = read_vnnlib(_acas(k), 5, 5)
    assert _canon_ours(ours) == _canon_ref(_reference(_acas(k), 5, 5))


@pytest.mark.parametrize("k", range(1, 11))
def test_acas_rewrite_reproduces_file(k):
    """Our writer reproduces each ACAS file up to comments and blank lines."""
    text = _acas(k).read_text()
    want = [s.strip() for s in text.splitlines() if s.strip() and not s.strip().startswith(";")]
    got = [s.strip() for s in format_vnnlib(parse_vnnlib(text)).splitlines() if s.strip()]
    assert got == want


def test_acas_read_time():
    t0 = time.perf_counter()
    for k in range(1, 11):
        read_vnnlib(_acas(k))
    per_file = (time.perf_counter() - t0) / 10
    assert per_file < 0.05, f"{per_file * 1e3:.1f} ms per ACAS prop"


def test_wrong_network_size():
    with pytest.raises(VnnlibError, match="declares 5 inputs but the network has 6") as e:
        read_vnnlib(_acas(1), n_in=6)
    assert e.value.path == str(_acas(1)) and e.value.line == 7   # the last X declaration
    with pytest.raises(VnnlibError, match="declares 5 outputs but the network has 2"):
        read_vnnlib(_acas(1), n_in=5, n_out=2)


# ---------------------------------------------------------------------------------------
# round trips and agreement on generated specs

SHAPES = ["one", "terms", "shared", "mixed"]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("seed", range(6))
def test_round_trip_exact(shape, seed, tmp_path):
    spec = _random_spec(np.random.default_rng(1000 * seed + SHAPES.index(shape)), shape)
    path = tmp_path / "s.vnnlib"
    write_vnnlib(spec, path, comment="generated\nby test_round_trip_exact")
    back = read_vnnlib(path, spec.n_in, spec.n_out)
    _assert_spec_equal(spec, back)
    text = path.read_text()
    assert text.startswith("; generated\n; by test_round_trip_exact\n")
    assert format_vnnlib(back, comment="generated\nby test_round_trip_exact") == text
    assert format_vnnlib(copy.deepcopy(spec)) == format_vnnlib(spec)
    assert not re.search(r"[0-9.][eE]", text)     # plain decimals, no exponent notation


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("seed", range(4))
def test_generated_agrees_with_reference_parser(shape, seed, tmp_path):
    spec = _random_spec(np.random.default_rng(77 + 1000 * seed + SHAPES.index(shape)), shape)
    path = tmp_path / "s.vnnlib"
    write_vnnlib(spec, path)
    ours = read_vnnlib(path)
    assert _canon_ours(ours) == _canon_ours(spec)
    assert _canon_ours(ours) == _canon_ref(_reference(path, spec.n_in, spec.n_out))


def test_shared_terms_written_prop6_style():
    spec = _random_spec(np.random.default_rng(5), "shared")
    text = format_vnnlib(spec)
    assert text.count("(assert (or") == 2          # one box disjunction, one output disjunction
    mixed = format_vnnlib(_random_spec(np.random.default_rng(5), "mixed"))
    assert mixed.count("(assert (or") == 1


def test_writer_rejects_empty_term():
    spec = Spec(1, 1, [Case([0.0], [1.0], [Term(np.zeros((0, 1)), np.zeros(0))])])
    with pytest.raises(SpecError, match="no rows"):
        format_vnnlib(spec)


# ---------------------------------------------------------------------------------------
# language features and semantics


def test_numbers_and_expressions():
    text = _doc("(assert (<= (+ (* 2.0 Y_0) (- Y_1) 1.0) 3e0))",
                "(assert (>= Y_1 (- 2.5E-1)))",
                "(assert (< (/ Y_0 4) .5))",
                "(assert (> Y_0 -1.))",
                out="")
    t = parse_vnnlib(text).cases[0].terms[0]
    assert np.array_equal(t.A, [[2.0, -1.0], [0.0, -1.0], [0.25, 0.0], [-1.0, 0.0]])
    assert np.array_equal(t.b, [2.0, 0.25, 0.5, 1.0])


def test_strict_comparisons_read_as_non_strict():
    strict = parse_vnnlib(_doc(box=BOX.replace("<=", "<").replace(">=", ">"), out="(assert (< Y_0 Y_1))"))
    plain = parse_vnnlib(_doc())
    _assert_spec_equal(strict, plain)


def test_equality_and_chained_comparisons():
    spec = parse_vnnlib(_doc(box="(assert (= X_0 0.25))\n(assert (<= -1.0 X_1 2.0))",
                             out="(assert (= Y_0 Y_1))"))
    c = spec.cases[0]
    assert np.array_equal(c.lower, [0.25, -1.0]) and np.array_equal(c.upper, [0.25, 2.0])
    assert np.array_equal(c.terms[0].A, [[1.0, -1.0], [-1.0, 1.0]])


def test_exact_folding_and_outward_division():
    # Sequential float sums would give 0 for Y_0's coefficient; exact folding gives 1.
    spec = parse_vnnlib(_doc("(assert (<= (+ (* 1e16 Y_0) (* 1.0 Y_0) (* -1e16 Y_0)) 2))",
                             box="(assert (<= (* 3.0 X_0) 1.0))\n(assert (<= (* -3 X_0) 1))\n"
                                 "(assert (<= X_1 1.0))\n(assert (>= X_1 0.0))", out=""))
    c = spec.cases[0]
    assert np.array_equal(c.terms[0].A, [[1.0, 0.0]])
    hi, lo = c.upper[0], c.lower[0]
    # The box must contain [-1/3, 1/3] exactly, and be the tightest float box that does.
    assert Fraction(hi) >= Fraction(1, 3) > Fraction(np.nextafter(hi, -np.inf))
    assert Fraction(lo) <= Fraction(-1, 3) < Fraction(np.nextafter(lo, np.inf))


def test_mixed_per_disjunct_style_groups_by_box():
    text = HEAD + """
(assert (or
    (and (>= X_0 0) (<= X_0 1) (>= X_1 0) (<= X_1 1) (<= Y_0 Y_1))
    (and (>= X_0 1) (<= X_0 2) (>= X_1 0) (<= X_1 1) (>= Y_1 3))
    (and (>= X_0 0) (<= X_0 1) (>= X_1 0) (<= X_1 1) (<= Y_0 -1) (<= Y_1 7))
))
"""
    spec = parse_vnnlib(text)
    assert [len(c.terms) for c in spec.cases] == [2, 1]
    assert np.array_equal(spec.cases[0].lower, [0, 0]) and np.array_equal(spec.cases[1].lower, [1, 0])
    assert np.array_equal(spec.cases[0].terms[1].A, [[1, 0], [0, 1]])
    assert np.array_equal(spec.cases[0].terms[1].b, [-1, 7])
    assert np.array_equal(spec.cases[1].terms[0].A, [[0, -1]])


def test_product_of_input_disjunctions():
    text = _doc("(assert (or (and (>= X_0 0) (<= X_0 1)) (and (>= X_0 2) (<= X_0 3))))",
                "(assert (or (and (>= X_1 0) (<= X_1 1)) (and (>= X_1 5) (<= X_1 6))))",
                "(assert (or (<= Y_0 0) (<= Y_1 0)))", box="", out="")
    spec = parse_vnnlib(text)
    assert [tuple(c.lower) for c in spec.cases] == [(0, 0), (0, 5), (2, 0), (2, 5)]
    assert all(len(c.terms) == 2 for c in spec.cases)


def _random_formula(rng: np.random.Generator, depth: int) -> Tuple[str, Callable]:
    """A random and/or tree over 2 inputs, 3 outputs: its text and a direct evaluator.

    Input atoms keep upper bounds >= 0.5 and lower bounds <= 0.5, so no disjunct is empty.
    """
    if depth == 0 or rng.random() < 0.3:
        k = rng.integers(0, 5)
        i, j = (int(v) for v in rng.choice(3, 2, replace=False))
        c = round(float(rng.normal()), 3)
        if k == 0:
            xi, u = int(rng.integers(0, 2)), round(float(rng.uniform(0.5, 1)), 3)
            return f"(<= X_{xi} {u})", lambda x, y: x[:, xi] <= u
        if k == 1:
            xi, l_ = int(rng.integers(0, 2)), round(float(rng.uniform(0, 0.5)), 3)
            return f"(>= X_{xi} {l_})", lambda x, y: x[:, xi] >= l_
        if k == 2:
            return f"(<= Y_{i} {c})", lambda x, y: y[:, i] <= c
        if k == 3:
            return f"(> Y_{i} Y_{j})", lambda x, y: y[:, i] >= y[:, j]
        return (f"(<= (+ (* 2.0 Y_{i}) (- Y_{j})) {c})",
                lambda x, y: 2.0 * y[:, i] - y[:, j] <= c)
    op = "and" if rng.random() < 0.5 else "or"
    kids = [_random_formula(rng, depth - 1) for _ in range(rng.integers(1, 4))]
    text = f"({op} " + " ".join(k[0] for k in kids) + ")"
    if op == "and":
        return text, lambda x, y: np.all([k[1](x, y) for k in kids], axis=0)
    return text, lambda x, y: np.any([k[1](x, y) for k in kids], axis=0)


def test_nested_formulas_match_direct_evaluation():
    rng = np.random.default_rng(3)
    seen = np.zeros(2, dtype=int)
    for _ in range(40):
        f1, g1 = _random_formula(rng, 3)
        f2, g2 = _random_formula(rng, 2)
        text = ("(declare-const X_0 Real)\n(declare-const X_1 Real)\n"
                + "".join(f"(declare-const Y_{j} Real)\n" for j in range(3))
                + "(assert (and (<= 0 X_0 1) (<= 0 X_1 1)))\n(assert (<= Y_0 5.0))\n"
                + f"(assert {f1})\n(assert {f2})\n")
        spec = parse_vnnlib(text)
        x = rng.uniform(-0.2, 1.2, size=(3000, 2))
        y = rng.normal(size=(3000, 3)) * 1.5
        direct = (np.all((x >= 0) & (x <= 1), axis=1) & (y[:, 0] <= 5.0) & g1(x, y) & g2(x, y))
        assert np.array_equal(spec.is_violation(x, y), direct), text
        seen += [direct.sum() > 0, (~direct).sum() > 0]
    assert seen.min() > 10      # the formulas exercise both outcomes


def test_repeated_bounds_take_the_tightest():
    box = BOX + "\n(assert (<= X_0 0.5))\n(assert (>= X_0 0.25))\n(assert (<= X_1 2.0))\n(assert (>= X_1 -3.0))"
    c = parse_vnnlib(_doc(box=box)).cases[0]
    assert np.array_equal(c.lower, [0.25, -1.0]) and np.array_equal(c.upper, [0.5, 1.0])


def test_crlf_gzip_and_path_types(tmp_path):
    import gzip
    text = _doc("(assert (>= Y_1 (- 0.5)))")
    plain = parse_vnnlib(text)
    _assert_spec_equal(parse_vnnlib(text.replace("\n", "\r\n")), plain)
    gz = tmp_path / "p.vnnlib.gz"
    with gzip.open(gz, "wt") as f:
        f.write(text)
    _assert_spec_equal(read_vnnlib(gz), plain)
    (tmp_path / "p.vnnlib").write_text(text)
    _assert_spec_equal(read_vnnlib(str(tmp_path / "p.vnnlib")), plain)
    assert np.array_equal(plain.cases[0].terms[0].A, [[1.0, -1.0], [0.0, -1.0]])
    assert np.array_equal(plain.cases[0].terms[0].b, [0.0, 0.5])


def test_comments_and_ignored_commands():
    text = "; header\n" + _doc("(check-sat) ; trailing comment\n(get-model)\n(exit)")
    _assert_spec_equal(parse_vnnlib(text), parse_vnnlib(_doc()))


def test_ten_thousand_asserts():
    n = 5000
    lines = [f"(declare-const X_{i} Real)" for i in range(n)] + ["(declare-const Y_0 Real)",
                                                                  "(declare-const Y_1 Real)"]
    for i in range(n):
        lines += [f"(assert (<= X_{i} {0.5 + i * 1e-4}))", f"(assert (>= X_{i} -0.5))"]
    lines.append("(assert (or (and (<= Y_0 Y_1)) (and (>= Y_1 1.5))))")
    text = "\n".join(lines)
    spec = parse_vnnlib(text)
    assert spec.n_in == n and len(spec.cases[0].terms) == 2
    assert spec.cases[0].upper[n - 1] == 0.5 + (n - 1) * 1e-4
    # its speed is measured by tools/bench_vnnlib.py (a benchmark, not a timing assertion)


def test_many_mixed_disjuncts():
    rng = np.random.default_rng(0)
    cases = [Case([float(k), 0.0], [k + 0.5, 1.0], [Term(rng.normal(size=(2, 3)), rng.normal(size=2))])
             for k in range(1000)]
    text = format_vnnlib(Spec(2, 3, cases))
    spec = parse_vnnlib(text)
    assert len(spec.cases) == 1000
    # its speed is measured by tools/bench_vnnlib.py


# ---------------------------------------------------------------------------------------
# errors: type, file and line

ERRORS = [
    # (text, line or None, message fragment)
    (_doc("(assert (<= X_0 1.0)", "(assert (>= X_0 0.0))"), 10, "unmatched '('"),
    (_doc("(assert (or (<= Y_0 1.0)"), 10, "never closed"),
    (_doc("", ")"), 11, "unmatched ')'"),
    (_doc("(assert (xor (<= Y_0 1) (<= Y_1 1)))"), 10, "unknown operator 'xor'"),
    (_doc("(assert (<= (sin Y_0) 1.0))"), 10, "unknown operator 'sin'"),
    (_doc("(assert (not (<= Y_0 1)))"), 10, "unknown operator 'not'"),
    (_doc("(assert (>= X_7 0.0))"), 10, "undeclared variable X_7"),
    (_doc("(assert (>= foo 0.0))"), 10, "unknown symbol 'foo'"),
    (_doc("(declare-const X_0 Real)"), 10, "duplicate declaration of X_0"),
    (_doc("(declare-const X_2 Int)"), 10, "only Real"),
    (_doc("(declare-const Z_0 Real)"), 10, "unsupported variable name"),
    (_doc("(declare-fun f () Real)"), 10, "unknown command 'declare-fun'"),
    (_doc("X_0"), 10, "outside parentheses"),
    (_doc("(assert ())"), 10, "empty list"),
    (_doc("(assert (<= Y_0 1.0) (<= Y_1 1.0))"), 10, "exactly one formula"),
    ("", None, "empty file"),
    ("; only a comment\n\n", None, "empty file"),
    (HEAD + "\n", None, "no assert"),
    (_doc("(assert (<= Y_0 NaN))"), 10, "NaN/Inf"),
    (_doc("(assert (<= Y_0 inf))"), 10, "NaN/Inf"),
    (_doc("(assert (<= Y_0 -inf))"), 10, "NaN/Inf"),
    (_doc("(assert (<= Y_0 1e999))"), 10, "not finite"),
    (_doc(head=HEAD.replace("X_1", "X_2"), box=BOX.replace("X_1", "X_2")), 2, "X_1 is not declared"),
    (_doc(head=HEAD.replace("Y_0", "Y_3")), 3, "Y_0 is not declared but Y_3 is"),
    (_doc(head="(declare-const Y_0 Real)"), None, "no input variables"),
    (_doc(box=BOX.replace("(assert (<= X_1 1.0))", "")), None, "X_1 has no upper bound"),
    (_doc(box=BOX.replace("(assert (>= X_0 0.0))", "(assert (>= X_0 1.5))")), 6, "empty input box"),
    (_doc("(assert (<= X_0 Y_0))"), 10, "mixed input/output constraint not supported"),
    (_doc("(assert (<= (+ X_0 Y_1) 1.0))"), 10, "mixed input/output constraint not supported"),
    (_doc("(assert (<= (+ X_0 X_1) 1.0))"), 10, "not a simple bound"),
    (_doc("(assert (<= X_0 X_1))"), 10, "not a simple bound"),
    (_doc("(assert (<= (* Y_0 Y_1) 1.0))"), 10, "nonlinear"),
    (_doc("(assert (<= (/ Y_0 Y_1) 1.0))"), 10, "divide by a constant"),
    (_doc("(assert (<= (/ Y_0 0.0) 1.0))"), 10, "division by zero"),
    (_doc("(assert (<= 1.0 2.0))"), 10, "no variables"),
    (_doc("(assert (<= Y_0))"), 10, "at least two arguments"),
    (_doc("(assert (and))"), 10, "at least one argument"),
    (_doc("(assert Y_0)"), 10, "expected a constraint"),
    (HEAD.replace("(declare-const Y_1 Real)", "") + "\n" + BOX + "\n(assert (<= Y_0 Y_1))\n"
     "(declare-const Y_1 Real)\n", 9, "used before its declaration on line 10"),
    (_doc("(assert (or (and (<= X_0 0.5)) (and (<= Y_0 1))))", out=""), None, "no output constraint"),
    (_doc(*["(assert (or " + " ".join(f"(<= Y_0 {k})" for k in range(8)) + "))"] * 7),
     None, f"more than {MAX_TERMS}"),
]


@pytest.mark.parametrize("text,line,fragment", ERRORS, ids=[e[2] for e in ERRORS])
def test_errors_name_file_and_line(text, line, fragment):
    with pytest.raises(VnnlibError) as e:
        parse_vnnlib(text, source="bad.vnnlib")
    err = e.value
    assert isinstance(err, SpecError)
    assert fragment in str(err)
    assert err.path == "bad.vnnlib" and err.line == line
    prefix = "bad.vnnlib:" if line is None else f"bad.vnnlib:{line}:"
    assert str(err).startswith(prefix)


def test_error_column():
    with pytest.raises(VnnlibError) as e:
        parse_vnnlib(_doc("  (assert (>= X_7 0.0))"), source="p.vnnlib")
    assert (e.value.line, e.value.column) == (10, 15)
    assert str(e.value) == "p.vnnlib:10:15: undeclared variable X_7"


def test_missing_bound_in_a_disjunct_names_it():
    text = _doc("(assert (or (and (<= X_0 1) (>= X_0 0) (<= X_1 1) (>= X_1 0))\n"
                "            (and (<= X_0 1) (>= X_0 0) (<= X_1 1))))", box="")
    with pytest.raises(VnnlibError, match="X_1 has no lower bound in input disjunct 2 of 2") as e:
        parse_vnnlib(text, "d.vnnlib")
    assert e.value.line == 7


def test_empty_box_reports_line_of_the_assert(tmp_path):
    path = tmp_path / "prop.vnnlib"
    path.write_text(_doc(box=BOX.replace("(assert (<= X_1 1.0))", "(assert (<= X_1 -2.0))")))
    with pytest.raises(VnnlibError) as e:
        read_vnnlib(path)
    assert e.value.line == 8 and str(e.value).startswith(f"{path}:8:")
    assert "X_1 has lower bound -1.0 (line 8) above upper bound -2.0 (line 7)" in str(e.value)


def test_missing_file():
    with pytest.raises(VnnlibError, match="cannot read file") as e:
        read_vnnlib("/nonexistent/prop.vnnlib")
    assert e.value.path == "/nonexistent/prop.vnnlib"
