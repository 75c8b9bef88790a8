"""Reader and writer for the VNN-LIB 1.0 subset used by VNN-COMP.

A VNN-LIB file states the *violation* of a property of a network with inputs
``X_0..X_{n_in-1}`` and outputs ``Y_0..Y_{n_out-1}`` as the conjunction of its
``(assert ...)`` commands; :func:`parse_vnnlib` turns it into a :class:`Spec`.

Supported language
  * comments ``; ...``; ``(declare-const X_i Real)`` / ``(declare-const Y_j Real)``
    with contiguous indices 0..n-1; ``check-sat``, ``get-model``, ``exit``,
    ``set-logic``, ``set-info`` and ``set-option`` are accepted and ignored;
  * ``(assert F)`` where F nests ``and`` / ``or`` arbitrarily over comparisons
    ``<=``, ``>=``, ``<``, ``>``, ``=`` (chained, SMT-LIB style: ``(<= a b c)``);
  * comparison arguments are linear expressions: variables, numbers (decimal,
    scientific, negative literals as VNN-COMP writes them, or ``(- c)``),
    ``+``, ``-``, ``*`` (at most one non-constant factor) and ``/`` by a constant.

Semantics and the choices made
  * Strict ``<`` / ``>`` are read as ``<=`` / ``>=``.  This only enlarges the
    violation set by its boundary, so a proof of the closed problem is a proof of
    the strict one (sound); a counterexample may lie on that boundary.
  * Every input atom must be a bound on a single ``X_i``; each input disjunct must
    bound every ``X_i`` from both sides (a finite box).  An empty box (lower >
    upper) is reported as an error rather than silently dropped.
  * Atoms mixing ``X`` and ``Y`` are rejected.  More than :data:`MAX_TERMS` DNF terms
    is an error; input-bearing and output-only disjunctions are multiplied
    separately so the common VNN-COMP shapes stay linear in the file size.
  * Numbers are parsed to the nearest float64.  Expressions are folded exactly in
    rational arithmetic and rounded once to nearest; an input bound obtained by
    dividing by a coefficient other than +-1 is rounded outward (box only grows).
  * Disjuncts with bit-identical boxes are merged into one case (order of first
    appearance kept); a case's terms are ordered input-disjunct major, output
    disjunct minor, which reproduces the order of a file written by
    :func:`format_vnnlib`.
  * The writer prints each float as the shortest decimal that reads back to the
    same float64, in plain positional notation (no exponent, as strict SMT-LIB).
  * VNN-COMP files use closed comparisons only, so the writer prints a strict
    violation term (from a non-strict spec such as ``Spec.all_at_least``: Y < t)
    closed, ``(<= Y t)``, and says so in a comment: the file states the strict
    property (Y > t), whose proof proves the spec; a counterexample of the file
    lying exactly on Y = t is none of the spec.
"""
from __future__ import annotations

import gzip
import math
import re
from bisect import bisect_left
from fractions import Fraction
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np

from .spec import Case, Spec, SpecError, Term

__all__ = ["VnnlibError", "parse_vnnlib", "read_vnnlib", "write_vnnlib", "format_vnnlib", "MAX_TERMS"]

MAX_TERMS = 100_000  # cap on DNF terms (boxes x output conjunctions) before we give up

_TOKEN_RE = re.compile(r"[()]|;[^\n]*|[^\s();]+")
_NUMBER_RE = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\Z")
_VAR_RE = re.compile(r"([XY])_(0|[1-9]\d*)\Z")
_NONFINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}
_COMMANDS = {"assert", "declare-const"}
_IGNORED = {"check-sat", "get-model", "exit", "set-logic", "set-info", "set-option"}
_CMP = {"<=", ">=", "<", ">", "="}

_Var = Tuple[bool, int]            # (is_output, index)
_Lin = Tuple[Dict[_Var, Fraction], Fraction]   # sum coef*var + const


class VnnlibError(SpecError):
    """A VNN-LIB file we cannot read; ``str()`` is ``"path:line:col: reason"``.

    Attributes: ``path`` (source name or None), ``line`` and ``column`` (1-based, or
    None when the problem is not tied to one place), ``reason`` (message alone).
    """

    def __init__(self, reason: str, path: Optional[str] = None,
                 line: Optional[int] = None, column: Optional[int] = None) -> None:
        self.reason = reason
        self.path = path
        self.line = line
        self.column = column
        where = path if path is not None else "<string>"
        if line is not None:
            where += f":{line}" + (f":{column}" if column is not None else "")
        super().__init__(f"{where}: {reason}")


class _Node:
    """A parenthesised list: items are str tokens or nested _Node.

    Positions are token indices (``pos``: the '(' token, ``offsets``: each item's first
    token); they are turned into line/column only when a message needs them.
    """

    __slots__ = ("items", "offsets", "pos")

    def __init__(self, pos: int) -> None:
        self.items: List[Union[str, "_Node"]] = []
        self.offsets: List[int] = []
        self.pos = pos


class _Reader:
    """One parse of one text.  Atoms live in flat lists indexed by an atom id."""

    def __init__(self, text: str, source: str) -> None:
        self.text = text
        self.source = source
        self._newlines: Optional[List[int]] = None
        self._starts: Optional[List[int]] = None   # token index -> character offset
        self.decl: Dict[str, Tuple[bool, int, int]] = {}   # name -> (is_output, index, offset)
        self.assert_pos = 0
        # atom id -> kind 0 (input bound) / 1 (output row), payload, text offset
        self.kind: List[int] = []
        self.data: List[tuple] = []
        self.pos: List[int] = []

    # -- positions and errors ----------------------------------------------------------
    def where(self, pos: int) -> Tuple[int, int]:
        """(line, column), 1-based, of token number ``pos``."""
        if self._newlines is None:
            self._newlines = [m.start() for m in re.finditer("\n", self.text)]
            # Same regex as the tokenizer, so token k here is token k there.
            self._starts = [m.start() for m in _TOKEN_RE.finditer(self.text)]
        off = self._starts[pos]
        k = bisect_left(self._newlines, off)  # newlines before the token
        start = self._newlines[k - 1] + 1 if k else 0
        return k + 1, off - start + 1

    def line(self, pos: int) -> int:
        return self.where(pos)[0]

    def error(self, reason: str, pos: Optional[int] = None) -> VnnlibError:
        if pos is None:
            return VnnlibError(reason, self.source)
        line, col = self.where(pos)
        return VnnlibError(reason, self.source, line, col)

    # -- s-expressions ------------------------------------------------------------------
    def sexprs(self) -> List[_Node]:
        top: List[_Node] = []
        stack: List[_Node] = []
        cur: Optional[_Node] = None
        # findall (C speed) rather than finditer: positions are recomputed only on demand.
        for k, tok in enumerate(_TOKEN_RE.findall(self.text)):
            c = tok[0]
            if c == "(":
                node = _Node(k)
                if cur is not None:
                    cur.items.append(node)
                    cur.offsets.append(node.pos)
                    stack.append(cur)
                cur = node
            elif c == ")":
                if cur is None:
                    raise self.error("unmatched ')'", k)
                if stack:
                    cur = stack.pop()
                else:
                    top.append(cur)
                    cur = None
            elif c == ";":
                continue
            else:
                if cur is None:
                    raise self.error(f"unexpected {tok!r} outside parentheses", k)
                if stack and not cur.items and tok in _COMMANDS:
                    # A command nested in another one: the outer '(' was never closed.
                    raise self.error(
                        f"unmatched '(': this command is never closed "
                        f"('({tok}' on line {self.line(k)} is inside it)", stack[0].pos)
                cur.items.append(tok)
                cur.offsets.append(k)
        if cur is not None:
            raise self.error("unmatched '(': never closed before the end of the file",
                             (stack[0] if stack else cur).pos)
        return top

    def head(self, node: _Node) -> Union[str, _Node]:
        """First item of a list that is used as a command or an application."""
        if not node.items:
            raise self.error("empty list '()'", node.pos)
        return node.items[0]

    # -- commands -----------------------------------------------------------------------
    def run(self, n_in: Optional[int], n_out: Optional[int]) -> Spec:
        nodes = self.sexprs()
        if not nodes:
            raise self.error("empty file: no commands")
        asserts: List[_Node] = []
        for node in nodes:
            head = self.head(node)
            if not isinstance(head, str):
                raise self.error("expected a command name after '('", node.pos)
            if head == "declare-const":
                self.declare(node)
            elif head == "assert":
                asserts.append(node)
            elif head not in _IGNORED:
                raise self.error(f"unknown command {head!r}", node.pos)
        self.n_in = self.count(False, n_in)
        self.n_out = self.count(True, n_out)
        if not asserts:
            raise self.error("no assert commands: the file states no property")
        common: List[int] = []
        multi: List[List[Tuple[int, ...]]] = []
        for node in asserts:
            if len(node.items) != 2:
                raise self.error(f"assert takes exactly one formula, got {len(node.items) - 1}", node.pos)
            self.assert_pos = node.pos
            dnf = self.dnf(node.items[1], node.offsets[1])
            if len(dnf) == 1:
                common.extend(dnf[0])
            else:
                multi.append(dnf)
        return self.build(common, multi)

    def declare(self, node: _Node) -> None:
        items = node.items
        if len(items) != 3 or not all(isinstance(t, str) for t in items):
            raise self.error("declare-const takes a name and a sort: (declare-const X_0 Real)", node.pos)
        name, sort = items[1], items[2]
        m = _VAR_RE.match(name)
        if m is None:
            raise self.error(f"unsupported variable name {name!r}: expected X_<i> (inputs) "
                             f"or Y_<j> (outputs)", node.offsets[1])
        if sort != "Real":
            raise self.error(f"variable {name} has sort {sort!r}; only Real is supported", node.offsets[2])
        if name in self.decl:
            raise self.error(f"duplicate declaration of {name} (first declared on line "
                             f"{self.line(self.decl[name][2])})", node.pos)
        self.decl[name] = (m.group(1) == "Y", int(m.group(2)), node.pos)

    def count(self, output: bool, expected: Optional[int]) -> int:
        letter, what = ("Y", "output") if output else ("X", "input")
        found = sorted((i, p) for o, i, p in self.decl.values() if o == output)
        if not found:
            raise self.error(f"no {what} variables ({letter}_0, ...) declared")
        n = found[-1][0] + 1
        last_pos = max(p for _, p in found)
        if len(found) != n:
            have = {i for i, _ in found}
            missing = min(set(range(n)) - have)
            raise self.error(f"{what} variables are not contiguous: {letter}_{missing} is not "
                             f"declared but {letter}_{n - 1} is", found[-1][1])
        if expected is not None and n != expected:
            raise self.error(f"declares {n} {what}s but the network has {expected}", last_pos)
        return n

    # -- formulas -----------------------------------------------------------------------
    def dnf(self, item: Union[str, _Node], pos: int) -> List[Tuple[int, ...]]:
        """Disjunctive normal form of a boolean formula: a list of conjunctions of atom ids."""
        if isinstance(item, str):
            raise self.error(f"expected a constraint such as (<= X_0 1.0), got {item!r}", pos)
        head, args = self.head(item), item.items[1:]
        if head in _CMP:
            return [self.comparison(item)]
        if head not in ("and", "or"):
            if isinstance(head, str):
                raise self.error(f"unknown operator {head!r} (expected and, or, <=, >=, <, >, =)", item.pos)
            raise self.error("expected an operator after '('", item.pos)
        if not args:
            raise self.error(f"'{head}' needs at least one argument", item.pos)
        parts = [self.dnf(a, p) for a, p in zip(args, item.offsets[1:])]
        if head == "or":
            out = [t for p in parts for t in p]
            if len(out) > MAX_TERMS:
                raise self.error(f"more than {MAX_TERMS} disjuncts", item.pos)
            return out
        flat: List[int] = []
        multis = []
        for p in parts:
            if len(p) == 1:
                flat.extend(p[0])
            else:
                multis.append(p)
        result = [tuple(flat)]
        for p in multis:
            if len(result) * len(p) > MAX_TERMS:
                raise self.error(f"DNF of this 'and' has more than {MAX_TERMS} terms", item.pos)
            result = [a + b for a in result for b in p]
        return result

    def comparison(self, node: _Node) -> Tuple[int, ...]:
        op, args = node.items[0], node.items[1:]
        if len(args) < 2:
            raise self.error(f"'{op}' needs at least two arguments", node.pos)
        ids: List[int] = []
        offs = node.offsets
        for k in range(1, len(args)):
            a, b = (args[k - 1], offs[k]), (args[k], offs[k + 1])
            if op in ("<=", "<"):
                ids.append(self.le(a, b, node.pos))
            elif op in (">=", ">"):
                ids.append(self.le(b, a, node.pos))
            else:
                ids.append(self.le(a, b, node.pos))
                ids.append(self.le(b, a, node.pos))
        return tuple(ids)

    def le(self, uu: Tuple[Union[str, _Node], int], vv: Tuple[Union[str, _Node], int], pos: int) -> int:
        """Atom id of ``u <= v``; uu, vv are (expression, token position), pos the atom's."""
        (u, upos), (v, vpos) = uu, vv
        if isinstance(u, str) and isinstance(v, str):
            # Fast path for the shapes VNN-COMP files are made of: var/const and var/var.
            lu, lv = self.leaf(u, upos), self.leaf(v, vpos)
            uc, vc = isinstance(lu, float), isinstance(lv, float)
            if not uc and vc:
                if lu[0]:
                    return self.add(1, ((lu[1],), (1.0,), lv + 0.0), pos)   # + 0.0: no -0.0
                return self.add(0, (lu[1], True, lv), pos)
            if uc and not vc:
                if lv[0]:
                    return self.add(1, ((lv[1],), (-1.0,), 0.0 - lu), pos)
                return self.add(0, (lv[1], False, lu), pos)
            if not uc and not vc and lu[0] and lv[0]:
                return self.add(1, ((lu[1], lv[1]), (1.0, -1.0), 0.0), pos)
        # General linear atom: fold exactly in rationals, round once at the end.
        cu, ku = self.lin(u, upos)
        cv, kv = self.lin(v, vpos)
        coefs = dict(cu)
        for var, c in cv.items():
            coefs[var] = coefs.get(var, Fraction(0)) - c
        return self.from_linear(coefs, ku - kv, pos)

    def from_linear(self, coefs: Dict[_Var, Fraction], const: Fraction, pos: int) -> int:
        """Atom id of ``sum coefs*var + const <= 0``."""
        ins = sorted(i for o, i in coefs if not o)
        outs = sorted(i for o, i in coefs if o)
        if ins and outs:
            raise self.error("mixed input/output constraint not supported: it involves both "
                             f"X_{ins[0]} and Y_{outs[0]}", pos)
        if not ins and not outs:
            raise self.error("constraint has no variables", pos)
        try:
            if ins:
                if len(ins) > 1:
                    raise self.error(f"input constraint over X_{ins[0]} and X_{ins[1]} is not a simple "
                                     "bound on one input (not supported: the input set must be a box)", pos)
                c = coefs[(False, ins[0])]
                if c == 0:
                    raise self.error(f"input constraint has a zero coefficient on X_{ins[0]}", pos)
                q = -const / c
                f = float(q)
                # Round outward so that the box contains the stated set.
                if c > 0 and Fraction(f) < q:
                    f = math.nextafter(f, math.inf)
                elif c < 0 and Fraction(f) > q:
                    f = math.nextafter(f, -math.inf)
                return self.add(0, (ins[0], c > 0, f), pos)
            vals = tuple(float(coefs[(True, j)]) + 0.0 for j in outs)   # + 0.0: no -0.0
            return self.add(1, (tuple(outs), vals, 0.0 - float(const)), pos)
        except OverflowError:
            raise self.error("constant out of float64 range", pos) from None

    def add(self, kind: int, payload: tuple, pos: int) -> int:
        self.kind.append(kind)
        self.data.append(payload)
        self.pos.append(pos)
        return len(self.kind) - 1

    def leaf(self, tok: str, pos: int) -> Union[float, _Var]:
        d = self.decl.get(tok)
        if d is not None:
            if d[2] > self.assert_pos:
                raise self.error(f"{tok} used before its declaration on line {self.line(d[2])}", pos)
            return (d[0], d[1])
        if _NUMBER_RE.match(tok):
            v = float(tok)
            if not math.isfinite(v):
                raise self.error(f"constant {tok} is not finite in float64", pos)
            return v
        if tok.lower() in _NONFINITE:
            raise self.error(f"NaN/Inf constant {tok!r} not allowed", pos)
        if _VAR_RE.match(tok):
            raise self.error(f"undeclared variable {tok}", pos)
        if tok in _CMP or tok in ("and", "or", "+", "-", "*", "/"):
            raise self.error(f"operator {tok!r} used as a value", pos)
        raise self.error(f"unknown symbol {tok!r}", pos)

    def lin(self, item: Union[str, _Node], pos: int) -> _Lin:
        """Exact linear form of an arithmetic expression."""
        if isinstance(item, str):
            v = self.leaf(item, pos)
            if isinstance(v, float):
                return {}, Fraction(v)
            return {v: Fraction(1)}, Fraction(0)
        head = self.head(item)
        if head not in ("+", "-", "*", "/"):
            if isinstance(head, str):
                raise self.error(f"unknown operator {head!r} in an arithmetic expression "
                                 "(expected +, -, *, /)", item.pos)
            raise self.error("expected an operator after '('", item.pos)
        args = [self.lin(a, p) for a, p in zip(item.items[1:], item.offsets[1:])]
        if not args:
            raise self.error(f"'{head}' needs arguments", item.pos)
        if head == "+" or (head == "-" and len(args) > 1):
            coefs, const = dict(args[0][0]), args[0][1]
            sign = 1 if head == "+" else -1
            for c, k in args[1:]:
                for var, a in c.items():
                    coefs[var] = coefs.get(var, Fraction(0)) + sign * a
                const += sign * k
            return coefs, const
        if head == "-":
            return {var: -a for var, a in args[0][0].items()}, -args[0][1]
        if head == "*":
            nonconst = [a for a in args if a[0]]
            if len(nonconst) > 1:
                raise self.error("nonlinear product of variables not supported", item.pos)
            scale = Fraction(1)
            for c, k in args:
                if not c:
                    scale *= k
            base = nonconst[0] if nonconst else ({}, Fraction(1))
            return {var: a * scale for var, a in base[0].items()}, base[1] * scale
        # head == "/"
        if len(args) != 2 or args[1][0]:
            raise self.error("'/' must divide by a constant", item.pos)
        d = args[1][1]
        if d == 0:
            raise self.error("division by zero", item.pos)
        return {var: a / d for var, a in args[0][0].items()}, args[0][1] / d

    # -- assembling the Spec ---------------------------------------------------------
    def split(self, term: Tuple[int, ...]) -> Tuple[Tuple[int, ...], Tuple[int, ...]]:
        kind = self.kind
        return (tuple(i for i in term if kind[i] == 0), tuple(i for i in term if kind[i] == 1))

    def box(self, base: tuple, ids: Tuple[int, ...], label: str) -> Tuple[np.ndarray, np.ndarray]:
        lo, hi, lo_src, hi_src = (list(x) for x in base)
        self.apply(lo, hi, lo_src, hi_src, ids)
        for i in range(self.n_in):
            for side, val, src in (("lower", lo[i], lo_src), ("upper", hi[i], hi_src)):
                if src[i] < 0:
                    pos = self.pos[ids[0]] if ids else None
                    raise self.error(f"X_{i} has no {side} bound{label}; every input needs a finite box", pos)
            if lo[i] > hi[i]:
                pl, pu = self.pos[lo_src[i]], self.pos[hi_src[i]]
                raise self.error(f"empty input box{label}: X_{i} has lower bound {lo[i]!r} (line "
                                 f"{self.line(pl)}) above upper bound {hi[i]!r} (line {self.line(pu)})",
                                 max(pl, pu))
        return np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)

    def apply(self, lo: list, hi: list, lo_src: list, hi_src: list, ids) -> None:
        data = self.data
        for a in ids:
            i, upper, v = data[a]
            if upper:
                if v <= hi[i]:
                    hi[i], hi_src[i] = v, a
            elif v >= lo[i]:
                lo[i], lo_src[i] = v, a

    def term(self, ids: Tuple[int, ...]) -> Term:
        if not ids:
            raise self.error("an input disjunct has no output constraint (Y_j): the property would "
                             "be violated by every input")
        A = np.zeros((len(ids), self.n_out))
        b = np.empty(len(ids))
        for r, a in enumerate(ids):
            cols, vals, rhs = self.data[a]
            for c, v in zip(cols, vals):
                A[r, c] += v
            b[r] = rhs
        return Term(A, b)

    def build(self, common: List[int], multi: List[List[Tuple[int, ...]]]) -> Spec:
        n = self.n_in
        base = ([-math.inf] * n, [math.inf] * n, [-1] * n, [-1] * n)
        common_in, common_out = self.split(tuple(common))
        self.apply(*base, common_in)
        pairs: List[Tuple[Tuple[int, ...], Tuple[int, ...]]] = [((), ())]
        outs: List[Tuple[int, ...]] = [()]
        for dnf in multi:
            sp = [self.split(t) for t in dnf]
            if any(ti for ti, _ in sp):
                if len(pairs) * len(sp) > MAX_TERMS:
                    raise self.error(f"more than {MAX_TERMS} input disjuncts")
                pairs = [(pi + ti, po + to) for pi, po in pairs for ti, to in sp]
            else:
                if len(outs) * len(sp) > MAX_TERMS:
                    raise self.error(f"more than {MAX_TERMS} output disjuncts")
                outs = [o + to for o in outs for _, to in sp]
        if len(pairs) * len(outs) > MAX_TERMS:
            raise self.error(f"{len(pairs)} input disjuncts x {len(outs)} output disjuncts is "
                             f"more than {MAX_TERMS} terms")
        groups: Dict[bytes, Tuple[np.ndarray, np.ndarray, List[Tuple[int, ...]]]] = {}
        for k, (pi, po) in enumerate(pairs):
            label = f" in input disjunct {k + 1} of {len(pairs)}" if len(pairs) > 1 else ""
            lo, hi = self.box(base, pi, label)
            g = groups.setdefault(lo.tobytes() + hi.tobytes(), (lo, hi, []))
            head = common_out + po
            g[2].extend(head + o for o in outs)
        cache: Dict[Tuple[int, ...], Term] = {}   # identical conjunctions share one Term
        for ids in (ids for _, _, tl in groups.values() for ids in tl):
            if ids not in cache:
                cache[ids] = self.term(ids)
        cases = [Case(lo, hi, [cache[ids] for ids in tl]) for lo, hi, tl in groups.values()]
        return Spec(self.n_in, self.n_out, cases, source=self.source)


def parse_vnnlib(text: str, source: str = "<string>", n_in: Optional[int] = None,
                 n_out: Optional[int] = None) -> Spec:
    """Parse VNN-LIB text into a :class:`Spec`.

    ``source`` names the text in error messages; ``n_in`` / ``n_out``, when given, must
    equal the declared numbers of ``X_i`` / ``Y_j`` (the network's input/output sizes).
    Raises :class:`VnnlibError` (a :class:`SpecError`) naming source, line and column.
    """
    reader = _Reader(text, source)
    try:
        return reader.run(n_in, n_out)
    except VnnlibError:
        raise
    except SpecError as e:   # a Spec/Case/Term invariant we did not pre-check
        raise VnnlibError(str(e), source) from e
    except RecursionError:
        raise VnnlibError("formula nested too deeply", source) from None


def read_vnnlib(path: Union[str, Path], n_in: Optional[int] = None, n_out: Optional[int] = None) -> Spec:
    """Read a ``.vnnlib`` (or gzip-compressed ``.vnnlib.gz``) file; see :func:`parse_vnnlib`."""
    p = Path(path)
    try:
        if p.suffix == ".gz":
            with gzip.open(p, "rt", encoding="utf-8") as f:
                text = f.read()
        else:
            text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise VnnlibError(f"cannot read file: {e}", str(path)) from e
    return parse_vnnlib(text, str(path), n_in, n_out)


# -- writer --------------------------------------------------------------------------------
def _num(x: float) -> str:
    """Shortest decimal that reads back to the same float64, never in exponent notation."""
    x = float(x) + 0.0   # -0.0 -> 0.0, so equal specs give equal text
    if not math.isfinite(x):
        raise SpecError(f"cannot write non-finite number {x!r}")
    return np.format_float_positional(x, unique=True, trim="0")


def _row(a: np.ndarray, b: float) -> str:
    """One output row ``a . y <= b`` as a VNN-LIB atom (VNN-COMP short forms when possible)."""
    nz = [int(j) for j in np.flatnonzero(a)]
    if len(nz) == 1:
        j = nz[0]
        if a[j] == 1.0:
            return f"(<= Y_{j} {_num(b)})"
        if a[j] == -1.0:
            return f"(>= Y_{j} {_num(-b)})"
    if len(nz) == 2 and b == 0.0:
        i, j = nz
        if a[i] == 1.0 and a[j] == -1.0:
            return f"(<= Y_{i} Y_{j})"
        if a[i] == -1.0 and a[j] == 1.0:
            return f"(<= Y_{j} Y_{i})"
    if not nz:
        return f"(<= (* 0.0 Y_0) {_num(b)})"
    prods = [f"(* {_num(a[j])} Y_{j})" for j in nz]
    lhs = prods[0] if len(prods) == 1 else "(+ " + " ".join(prods) + ")"
    return f"(<= {lhs} {_num(b)})"


def _term_rows(t: Term) -> List[str]:
    if t.A.shape[0] == 0:
        raise SpecError("cannot write an output term with no rows")
    return [_row(t.A[r], float(t.b[r])) for r in range(t.A.shape[0])]


def _box_atoms(c: Case) -> List[str]:
    return [a for i, (lo, hi) in enumerate(zip(c.lower, c.upper))
            for a in (f"(<= X_{i} {_num(hi)})", f"(>= X_{i} {_num(lo)})")]


def _or_block(conjs: List[List[str]]) -> List[str]:
    return ["(assert (or"] + ["    (and " + " ".join(c) + ")" for c in conjs] + ["))"]


def _same_terms(a: List[Term], b: List[Term]) -> bool:
    return len(a) == len(b) and all(np.array_equal(s.A, t.A) and np.array_equal(s.b, t.b)
                                    and s.strict == t.strict for s, t in zip(a, b))


def format_vnnlib(spec: Spec, comment: Optional[str] = None) -> str:
    """VNN-LIB text of a spec; deterministic (equal specs give identical text).

    One case: flat bound asserts then the output (flat rows for one term, an ``or`` of
    ``and`` s otherwise).  Several cases sharing their terms: an ``or`` of boxes plus one
    output assert (prop_6 style).  Otherwise one ``or`` with a disjunct per (case, term)
    holding that case's box and the term's rows.  ``comment`` lines become ``;`` lines.
    """
    lines: List[str] = []
    if any(t.strict for c in spec.cases for t in c.terms):
        extra = ("the spec's violation is strict (Y < t: the property is Y >= t); VNN-LIB is written "
                 "closed (<=),\nso this file states the stricter property Y > t: a counterexample "
                 "with Y = t exactly is none of the spec")
        comment = f"{comment}\n{extra}" if comment else extra
    if comment:
        lines += [("; " + s).rstrip() for s in comment.splitlines()]
        lines.append("")
    lines += [f"(declare-const X_{i} Real)" for i in range(spec.n_in)] + [""]
    lines += [f"(declare-const Y_{j} Real)" for j in range(spec.n_out)] + [""]

    def output(terms: List[Term]) -> List[str]:
        if len(terms) == 1:
            return [f"(assert {r})" for r in _term_rows(terms[0])]
        return _or_block([_term_rows(t) for t in terms])

    cases = spec.cases
    if len(cases) == 1:
        lines += [f"(assert {atom})" for atom in _box_atoms(cases[0])] + [""]
        lines += output(cases[0].terms)
    elif all(_same_terms(cases[0].terms, c.terms) for c in cases[1:]):
        lines += _or_block([_box_atoms(c) for c in cases]) + [""]
        lines += output(cases[0].terms)
    else:
        lines += _or_block([_box_atoms(c) + _term_rows(t) for c in cases for t in c.terms])
    return "\n".join(lines) + "\n"


def write_vnnlib(spec: Spec, path: Union[str, Path], comment: Optional[str] = None) -> None:
    """Write :func:`format_vnnlib` text to ``path`` (UTF-8, ``\\n`` line ends)."""
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(format_vnnlib(spec, comment))
