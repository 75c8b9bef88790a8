"""ONNX operators as plain torch steps (the converter behind :func:`load_onnx`).

Every tensor of the graph becomes one of three kinds of value at load time:

* ``Const``: known now (initializers, Constant nodes, and anything computed only from
  them, folded here once);
* ``ShapeVal``: a list of ints that may contain the symbolic batch size ``BATCH``
  (what ``Shape`` of a batch tensor yields, and the Gather/Concat/... chains that
  exporters build from it to feed a Reshape);
* ``Dyn``: depends on the network input. Its batch dimension is always axis 0; every
  other dimension is static.  Each Dyn carries two probe tensors (batch 2 and 3, float64)
  that the converter runs every step on, so static shapes are known without an ONNX
  shape inference and any step that mixes the batch dimension is caught at load time.

Runtime steps are module-level torch functions (bound with functools.partial, so the
module can be copied and pickled) called on Dyn values and on buffers.  Only standard
torch ops are used, in forms that auto_LiRPA 0.3's tracer turns into operators it
bounds soundly: slicing is ``narrow`` with step 1 (its Slice bound handles only steps of
+-1), list indexing is a concatenation of such slices (its Gather bound would *overwrite*,
not add, the coefficients of repeated indices), and Clip/Min/Max are written with relu.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from .onnx_error import OnnxError

PROBE_BATCHES = (2, 3)


class _Batch:
    """Sentinel for the symbolic batch size inside shape values."""

    def __repr__(self) -> str:
        return "BATCH"


BATCH = _Batch()


@dataclass
class Const:
    value: torch.Tensor  # in the file's dtype (float32, int64, ...)


@dataclass
class ShapeVal:
    dims: List[Union[int, _Batch]]
    scalar: bool = False  # a 0-d shape value (one dimension picked by Gather)


@dataclass
class Dyn:
    idx: int  # slot in the module's value list
    probes: Tuple[torch.Tensor, ...]  # one per PROBE_BATCHES entry, float64

    @property
    def inner(self) -> Tuple[int, ...]:
        return tuple(self.probes[0].shape[1:])

    @property
    def rank(self) -> int:
        return self.probes[0].dim()


Value = Union[Const, ShapeVal, Dyn]


@dataclass
class Node:
    name: str
    op: str
    opset: int
    attrs: dict


@dataclass
class Step:
    fn: Callable
    args: Tuple[Tuple[str, Union[int, str]], ...]  # ("v", value slot) or ("b", buffer name)
    out: int


@dataclass
class Builder:
    """Collects steps and buffers while the graph is walked in order."""

    path: str
    file_batch: Optional[int]  # the file's fixed batch size (1) or None if symbolic
    steps: List[Step] = field(default_factory=list)
    buffers: Dict[str, torch.Tensor] = field(default_factory=dict)
    n_values: int = 0
    _buf_ids: Dict[int, str] = field(default_factory=dict)

    def err(self, node: Node, msg: str) -> OnnxError:
        return OnnxError(f"{self.path}: node '{node.name}' ({node.op}): {msg}")

    def new_input(self, inner: Sequence[int]) -> Dyn:
        gen = torch.Generator().manual_seed(1234)
        probes = tuple(torch.rand((p, *inner), generator=gen, dtype=torch.float64) * 2 - 1
                       for p in PROBE_BATCHES)
        self.n_values += 1
        return Dyn(self.n_values - 1, probes)

    def _buffer(self, c: Const) -> str:
        key = id(c.value)
        if key not in self._buf_ids:
            name = f"c{len(self.buffers)}"
            self.buffers[name] = c.value
            self._buf_ids[key] = name
        return self._buf_ids[key]

    def emit(self, node: Node, fn: Callable, args: Sequence[Value]) -> Dyn:
        """Add the runtime step ``fn(*args)``; Const args become buffers."""
        spec = []
        for a in args:
            if isinstance(a, Dyn):
                spec.append(("v", a.idx))
            elif isinstance(a, Const):
                spec.append(("b", self._buffer(a)))
            else:
                raise self.err(node, "an input depends on the dynamic batch size "
                                     "in a way that cannot be resolved")
        probes = []
        for k, p in enumerate(PROBE_BATCHES):
            vals = [a.probes[k] if isinstance(a, Dyn) else _as_probe(a.value) for a in args]
            try:
                out = fn(*vals)
            except (RuntimeError, IndexError, ValueError) as exc:
                raise self.err(node, f"cannot evaluate with a batch of {p}: {exc}") from None
            if out.dim() == 0 or out.shape[0] != p or not out.is_floating_point():
                raise self.err(node, f"result shape {tuple(out.shape)} for a batch of {p} "
                                     "does not keep the batch dimension first")
            probes.append(out)
        if probes[0].shape[1:] != probes[1].shape[1:]:
            raise self.err(node, "result shape depends on the batch size "
                                 f"({tuple(probes[0].shape)} vs {tuple(probes[1].shape)})")
        self.steps.append(Step(fn, tuple(spec), self.n_values))
        self.n_values += 1
        return Dyn(self.n_values - 1, tuple(probes))

    def ints(self, node: Node, v: Optional[Value], what: str) -> List[int]:
        """A constant int input (Slice starts, Reshape shape, ...) as Python ints."""
        if isinstance(v, Const) and not v.value.is_floating_point():
            return [int(t) for t in v.value.reshape(-1).tolist()]
        if isinstance(v, ShapeVal) and BATCH not in v.dims:
            return [int(d) for d in v.dims]
        raise self.err(node, f"{what} must be a constant integer tensor")


def _as_probe(t: torch.Tensor) -> torch.Tensor:
    return t.to(torch.float64) if t.is_floating_point() else t


def _norm_axis(b: Builder, node: Node, axis: int, rank: int) -> int:
    a = axis + rank if axis < 0 else axis
    if not 0 <= a < rank:
        raise b.err(node, f"axis {axis} out of range for rank {rank}")
    return a


def _shape_value(dims: List[Union[int, _Batch]], scalar: bool = False) -> Value:
    if BATCH in dims:
        return ShapeVal(dims, scalar)
    t = torch.tensor(dims, dtype=torch.int64)
    return Const(t.reshape(()) if scalar else t)


# ---------------------------------------------------------------- runtime functions

def _reshape(x, *, shape):
    return x.reshape(shape)


def _narrow(x, *, axis, start, stop):
    return x[(slice(None),) * axis + (slice(start, stop),)]


def _select(x, *, axis, index):
    return x[(slice(None),) * axis + (index,)]


def _take_runs(x, *, axis, runs):
    parts = [_narrow(x, axis=axis, start=s, stop=e) for s, e in runs]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=axis)


def _const_like(x, c, *, axis):
    # A constant Concat operand as a batch tensor: auto_LiRPA's Concat needs all its
    # inputs to carry the batch dimension, so add the constant to a zero slice of x.
    return x.narrow(axis, 0, 1) * 0.0 + c


def _cat(*xs, axis):
    return torch.cat(xs, dim=axis)


def _permute(x, *, perm):
    return x.permute(perm)


def _clip_both(x, lo, hi):  # clamp(x, lo, hi) with lo <= hi
    return lo + torch.relu(x - lo) - torch.relu(x - hi)


def _clip_low(x, lo):  # max(x, lo)
    return lo + torch.relu(x - lo)


def _clip_high(x, hi):  # min(x, hi)
    return x - torch.relu(x - hi)


def _min2(u, v):
    return v - torch.relu(v - u)


def _max2(u, v):
    return u + torch.relu(v - u)


def _identity(x):
    return x


# ---------------------------------------------------------------- converters

def _unary(fn: Callable, fold: Optional[Callable] = None):
    def conv(b: Builder, node: Node, ins: List[Optional[Value]]) -> List[Value]:
        x = ins[0]
        if isinstance(x, Const):
            return [Const((fold or fn)(x.value))]
        return [b.emit(node, fn, [x])]
    return conv


def _leaky_relu(b, node, ins):
    alpha = float(node.attrs.get("alpha", 0.01))
    return _unary(functools.partial(F.leaky_relu, negative_slope=alpha))(b, node, ins)


def _check_broadcast(b: Builder, node: Node, args: Sequence[Value]) -> None:
    """Broadcasting must leave the batch dimension at axis 0."""
    dyn_ranks = {a.rank for a in args if isinstance(a, Dyn)}
    if len(dyn_ranks) > 1:
        raise b.err(node, f"inputs of ranks {sorted(dyn_ranks)} would broadcast the batch "
                          "dimension against another dimension")
    r = dyn_ranks.pop()
    for a in args:
        if isinstance(a, Const):
            s = tuple(a.value.shape)
            if len(s) > r or (len(s) == r and s[0] != 1):
                raise b.err(node, f"constant of shape {s} does not broadcast over the batch "
                                  f"of a rank-{r} input")


def _drop_batch_ones(args: Sequence[Value]) -> List[Value]:
    """Constants shaped (1, ...) like a batch tensor lose that leading 1 (same broadcast):
    auto_LiRPA 0.3 cannot broadcast bounds back to a constant with a batch-like dim."""
    r = max(a.rank for a in args if isinstance(a, Dyn))
    out = []
    for a in args:
        if isinstance(a, Const):
            v = a.value
            while v.dim() >= r and v.dim() > 0 and v.shape[0] == 1:
                v = v.reshape(v.shape[1:])
            a = Const(v) if v is not a.value else a
        out.append(a)
    return out


def _binary(fn: Callable, int_fn: Optional[Callable] = None):
    def conv(b, node, ins):
        x, y = ins[0], ins[1]
        if isinstance(x, Const) and isinstance(y, Const):
            f = int_fn if (int_fn and not x.value.is_floating_point()) else fn
            return [Const(f(x.value, y.value))]
        _check_broadcast(b, node, [x, y])
        return [b.emit(node, fn, _drop_batch_ones([x, y]))]
    return conv


def _pairwise(rt_fn: Callable, fold_fn: Callable):
    def conv(b, node, ins):
        vals = [v for v in ins if v is not None]
        if not vals:
            raise b.err(node, "needs at least one input")
        acc = vals[0]
        for v in vals[1:]:
            if isinstance(acc, Const) and isinstance(v, Const):
                acc = Const(fold_fn(acc.value, v.value))
            else:
                _check_broadcast(b, node, [acc, v])
                acc = b.emit(node, rt_fn, _drop_batch_ones([acc, v]))
        return [acc]
    return conv


def _scalar_attr_const(x: float, like: Value) -> Const:
    dt = like.value.dtype if isinstance(like, Const) else torch.float32
    return Const(torch.tensor(x, dtype=dt))


def _clip(b, node, ins):
    x = ins[0]
    if node.opset < 11:
        lo = _scalar_attr_const(node.attrs["min"], x) if "min" in node.attrs else None
        hi = _scalar_attr_const(node.attrs["max"], x) if "max" in node.attrs else None
    else:
        lo = ins[1] if len(ins) > 1 else None
        hi = ins[2] if len(ins) > 2 else None
    for bound in (lo, hi):
        if bound is not None and not isinstance(bound, Const):
            raise b.err(node, "min/max must be constants")
    if lo is not None and hi is not None and bool(torch.any(lo.value > hi.value)):
        raise b.err(node, f"min {lo.value.tolist()} > max {hi.value.tolist()}")
    if isinstance(x, Const):
        return [Const(torch.clamp(x.value, None if lo is None else lo.value,
                                  None if hi is None else hi.value))]
    for bound in (lo, hi):
        if bound is not None and bound.value.numel() != 1:
            raise b.err(node, "min/max must be scalars")
    if lo is not None and hi is not None:
        return [b.emit(node, _clip_both, [x, lo, hi])]
    if lo is not None:
        return [b.emit(node, _clip_low, [x, lo])]
    if hi is not None:
        return [b.emit(node, _clip_high, [x, hi])]
    return [x]


_KRON_MAX = 4_000_000  # entries of an expanded block-diagonal weight (float32: 16 MB)


def _flat_linear(b: Builder, node: Node, x: Dyn, weight: torch.Tensor,
                 out_inner: Sequence[int]) -> Dyn:
    """x (N, *inner) -> reshape(F.linear(flatten(x), weight), (N, *out_inner))."""
    size = int(np.prod(x.inner))
    h = x if x.rank == 2 else _dyn_reshape(b, node, x, [size])
    y = b.emit(node, F.linear, [h, Const(weight.contiguous())])
    return y if len(out_inner) == 1 else _dyn_reshape(b, node, y, out_inner)


def _matmul(b, node, ins):
    x, y = ins[0], ins[1]
    if isinstance(x, Const) and isinstance(y, Const):
        return [Const(torch.matmul(x.value, y.value))]
    if isinstance(x, Dyn) and isinstance(y, Const) and y.value.dim() == 2 and x.rank >= 2:
        w = y.value
        lead = int(np.prod(x.inner[:-1]))
        if lead == 1:  # x @ W as a Linear layer (auto_LiRPA's best-supported form)
            return [_flat_linear(b, node, x, w.t(), [*x.inner[:-1], w.shape[1]])]
        if lead * lead * w.numel() <= _KRON_MAX:
            # auto_LiRPA 0.3's MatMul bound fails on inputs of rank > 2 (its sparse
            # intermediate specs index the weight rows with flattened neuron indices), so
            # use the equivalent block-diagonal Linear on the flattened features.
            k = torch.kron(torch.eye(lead, dtype=w.dtype), w.t().contiguous())
            return [_flat_linear(b, node, x, k, [*x.inner[:-1], w.shape[1]])]
        return [b.emit(node, torch.matmul, [x, y])]
    if isinstance(x, Dyn) and isinstance(y, Const):
        if y.value.dim() == 1 or y.value.dim() > x.rank or \
                (y.value.dim() == x.rank and y.value.shape[0] != 1) or x.rank < 2:
            raise b.err(node, f"cannot multiply a rank-{x.rank} batch tensor by a constant "
                              f"of shape {tuple(y.value.shape)} keeping the batch first")
        return [b.emit(node, torch.matmul, _drop_batch_ones([x, y]))]
    if isinstance(x, Const) and isinstance(y, Dyn):
        if y.rank < 3 or x.value.dim() > y.rank or \
                (x.value.dim() == y.rank and x.value.shape[0] != 1):
            raise b.err(node, f"constant of shape {tuple(x.value.shape)} times a rank-{y.rank} "
                              "batch tensor would mix the batch dimension")
        c = x.value
        a, kk = y.inner[-2], y.inner[-1]
        lead = int(np.prod(y.inner[:-2]))
        if c.dim() == 2 and (lead * kk) ** 2 * c.numel() <= _KRON_MAX:
            # C @ y on each (a, k) block = kron(C, I_k) on the flattened block.
            blk = torch.kron(c.contiguous(), torch.eye(kk, dtype=c.dtype))
            k = torch.kron(torch.eye(lead, dtype=c.dtype), blk) if lead > 1 else blk
            return [_flat_linear(b, node, y, k, [*y.inner[:-2], c.shape[0], kk])]
        return [b.emit(node, torch.matmul, _drop_batch_ones([x, y]))]
    if isinstance(x, Dyn) and isinstance(y, Dyn):
        if x.rank < 3 or x.rank != y.rank:
            raise b.err(node, f"product of batch tensors of ranks {x.rank} and {y.rank} "
                              "would mix the batch dimension")
        return [b.emit(node, torch.matmul, [x, y])]
    raise b.err(node, "unsupported input kinds")


def _gemm(b, node, ins):
    a, w = ins[0], ins[1]
    c = ins[2] if len(ins) > 2 else None
    alpha = float(node.attrs.get("alpha", 1.0))
    beta = float(node.attrs.get("beta", 1.0))
    trans_a = int(node.attrs.get("transA", 0))
    trans_b = int(node.attrs.get("transB", 0))
    if isinstance(a, Const) and isinstance(w, Const):
        av = a.value.t() if trans_a else a.value
        wv = w.value.t() if trans_b else w.value
        prod = Const(alpha * (av @ wv))
        if c is None:
            return [prod]
        if isinstance(c, Const):
            return [Const(prod.value + beta * c.value)]
        cs = c if beta == 1.0 else b.emit(node, torch.mul, [c, Const(torch.tensor(beta))])
        _check_broadcast(b, node, [cs, prod])
        return [b.emit(node, torch.add, _drop_batch_ones([cs, prod]))]
    if not (isinstance(a, Dyn) and isinstance(w, Const)) or trans_a or a.rank != 2:
        raise b.err(node, "only Gemm(batch input A (not transposed), constant B) is supported")
    # F.linear weight is (out, in) = B'^T; alpha is folded into it.
    wt = w.value if trans_b else w.value.t()
    wt = (wt * alpha if alpha != 1.0 else wt).contiguous()
    n_out = wt.shape[0]
    if isinstance(c, Const):
        cv = c.value * beta if beta != 1.0 else c.value
        ok = (cv.dim() == 0 or (cv.dim() <= 2 and cv.shape[-1] in (1, n_out)
                                and (cv.dim() == 1 or cv.shape[0] == 1)))
        if not ok:
            raise b.err(node, f"bias C of shape {tuple(c.value.shape)} does not broadcast "
                              f"to (batch, {n_out})")
        bias = cv.reshape(-1).expand(n_out) if cv.numel() == 1 else cv.reshape(-1)
        return [b.emit(node, F.linear, [a, Const(wt), Const(bias.contiguous())])]
    y = b.emit(node, F.linear, [a, Const(wt)])
    if c is None:
        return [y]
    cs = c if beta == 1.0 else b.emit(node, torch.mul, [c, Const(torch.tensor(beta))])
    _check_broadcast(b, node, [y, cs])
    return [b.emit(node, torch.add, _drop_batch_ones([y, cs]))]


def _axes_arg(b, node, ins, attr_before: int) -> Optional[List[int]]:
    """Axes given as an attribute (opset < attr_before) or as the 2nd input."""
    if node.opset < attr_before:
        ax = node.attrs.get("axes")
        return None if ax is None else [int(a) for a in ax]
    if len(ins) > 1 and ins[1] is not None:
        return b.ints(node, ins[1], "axes")
    return None


def _dyn_reshape(b: Builder, node: Node, x: Dyn, inner: Sequence[int]) -> Dyn:
    return b.emit(node, functools.partial(_reshape, shape=(-1, *[int(d) for d in inner])), [x])


def _reshape_conv(b, node, ins):
    x, shp = ins[0], ins[1]
    allowzero = int(node.attrs.get("allowzero", 0))
    if isinstance(shp, ShapeVal):
        target = list(shp.dims)
    else:
        target = b.ints(node, shp, "the shape input")
    if allowzero and 0 in target:
        raise b.err(node, "allowzero with a 0 in the shape (empty tensor) is unsupported")
    if isinstance(x, Const):
        t = [x.value.shape[i] if d == 0 else d for i, d in enumerate(target)]
        if BATCH in t:
            raise b.err(node, "constant reshaped by the batch size")
        return [Const(x.value.reshape(t))]
    if not isinstance(x, Dyn):
        raise b.err(node, "reshaping a shape value is unsupported")
    inner = list(x.inner)
    size = int(np.prod(inner)) if inner else 1
    t = list(target)
    for i, d in enumerate(t):
        if d == 0 and not isinstance(d, _Batch):
            if i == 0:
                t[0] = BATCH
            elif i - 1 < len(inner):
                t[i] = inner[i - 1]
            else:
                raise b.err(node, f"0 at position {i} of shape {target} has no input dimension")
    if not t:
        raise b.err(node, "reshape of a batch tensor to a scalar")
    head, rest = t[0], t[1:]
    if BATCH in rest:
        raise b.err(node, f"shape {target} moves the batch dimension away from axis 0")
    if head is BATCH or head == -1 or (b.file_batch is not None and head == b.file_batch):
        n_free = sum(1 for d in rest if d == -1)
        known = int(np.prod([d for d in rest if d != -1])) if rest else 1
        if head == -1 and n_free:
            raise b.err(node, f"shape {target} has two -1 entries")
        if n_free > 1 or any(d < -1 for d in rest):
            raise b.err(node, f"invalid shape {target}")
        if n_free == 1:
            if known == 0 or size % known:
                raise b.err(node, f"cannot reshape inner shape {tuple(inner)} to {target}")
            rest = [size // known if d == -1 else d for d in rest]
        elif known != size:
            raise b.err(node, f"shape {target} would mix the batch dimension into other "
                              f"dimensions (inner size {size}, target inner size {known})")
        return [_dyn_reshape(b, node, x, rest)]
    raise b.err(node, f"shape {target} would mix the batch dimension (dynamic shapes that "
                      "cannot be resolved)")


def _flatten(b, node, ins):
    x = ins[0]
    axis = int(node.attrs.get("axis", 1))
    if isinstance(x, Const):
        a = axis + x.value.dim() if axis < 0 else axis
        return [Const(x.value.reshape(int(np.prod(x.value.shape[:a])), -1))]
    a = axis + x.rank if axis < 0 else axis
    if not 0 <= a <= x.rank:
        raise b.err(node, f"axis {axis} out of range for rank {x.rank}")
    inner = x.inner
    if a == 0 or int(np.prod(inner[:a - 1])) != 1:
        raise b.err(node, f"axis {axis} would merge the batch dimension with others")
    return [_dyn_reshape(b, node, x, [int(np.prod(inner[a - 1:]))])]


def _squeeze(b, node, ins):
    x = ins[0]
    axes = _axes_arg(b, node, ins, 13)
    if isinstance(x, Const):
        v = x.value
        if axes is None:
            return [Const(v.squeeze())]
        axes = sorted({a + v.dim() if a < 0 else a for a in axes}, reverse=True)
        for a in axes:
            v = v.squeeze(a)
        return [Const(v)]
    if isinstance(x, ShapeVal):
        if len(x.dims) == 1 and not x.scalar and axes in (None, [0], [-1]):
            return [ShapeVal(x.dims, scalar=True)]
        raise b.err(node, "unsupported squeeze of a shape value")
    inner = list(x.inner)
    if axes is None:
        keep = [d for d in inner if d != 1]  # the batch dimension is never squeezed
    else:
        ax = {_norm_axis(b, node, a, x.rank) for a in axes}
        if 0 in ax:
            raise b.err(node, "squeezes the batch dimension")
        for a in ax:
            if inner[a - 1] != 1:
                raise b.err(node, f"axis {a} has size {inner[a - 1]}, not 1")
        keep = [d for i, d in enumerate(inner) if i + 1 not in ax]
    return [_dyn_reshape(b, node, x, keep)]


def _unsqueeze(b, node, ins):
    x = ins[0]
    axes = _axes_arg(b, node, ins, 13)
    if axes is None:
        raise b.err(node, "missing axes")
    if isinstance(x, Const):
        r = x.value.dim() + len(axes)
        v = x.value
        for a in sorted(a + r if a < 0 else a for a in axes):
            v = v.unsqueeze(a)
        return [Const(v)]
    if isinstance(x, ShapeVal):
        if x.scalar and axes in ([0], [-1]):
            return [ShapeVal(x.dims, scalar=False)]
        raise b.err(node, "unsupported unsqueeze of a shape value")
    r = x.rank + len(axes)
    ax = sorted({_norm_axis(b, node, a, r) for a in axes})
    if 0 in ax:
        raise b.err(node, "inserts a dimension before the batch dimension")
    shape = [None] * r
    for a in ax:
        shape[a] = 1
    it = iter([BATCH, *x.inner])
    shape = [d if d is not None else next(it) for d in shape]
    return [_dyn_reshape(b, node, x, shape[1:])]


def _transpose(b, node, ins):
    x = ins[0]
    rank = x.value.dim() if isinstance(x, Const) else getattr(x, "rank", 1)
    perm = node.attrs.get("perm")
    perm = list(range(rank))[::-1] if perm is None else [int(p) for p in perm]
    if isinstance(x, Const):
        return [Const(x.value.permute(perm))]
    if not isinstance(x, Dyn) or perm[0] != 0:
        raise b.err(node, f"permutation {perm} moves the batch dimension")
    return [b.emit(node, functools.partial(_permute, perm=tuple(perm)), [x])]


def _reduce(torch_fn: Callable, attr_before: int):
    def conv(b, node, ins):
        x = ins[0]
        keep = bool(int(node.attrs.get("keepdims", 1)))
        axes = _axes_arg(b, node, ins, attr_before)
        if not axes:
            if int(node.attrs.get("noop_with_empty_axes", 0)):
                return [x]
            axes = None
        if isinstance(x, Const):
            v = x.value
            if axes is None:
                axes = list(range(v.dim()))
            return [Const(torch_fn(v, dim=tuple(axes), keepdim=keep))]
        if axes is None:
            raise b.err(node, "reducing over all axes includes the batch dimension")
        ax = tuple(sorted({_norm_axis(b, node, a, x.rank) for a in axes}))
        if 0 in ax:
            raise b.err(node, "reduces over the batch dimension")
        return [b.emit(node, functools.partial(torch_fn, dim=ax, keepdim=keep), [x])]
    return conv


def _concat(b, node, ins):
    vals = [v for v in ins if v is not None]
    axis = int(node.attrs["axis"])
    if all(isinstance(v, Const) for v in vals):
        return [Const(torch.cat([v.value for v in vals], dim=axis))]
    if all(isinstance(v, (Const, ShapeVal)) for v in vals):
        dims: list = []
        for v in vals:
            dims.extend(v.dims if isinstance(v, ShapeVal) else v.value.reshape(-1).tolist())
        return [_shape_value(dims)]
    if any(isinstance(v, ShapeVal) for v in vals):
        raise b.err(node, "concatenates a shape value with a batch tensor")
    first = next(v for v in vals if isinstance(v, Dyn))
    a = _norm_axis(b, node, axis, first.rank)
    if a == 0:
        raise b.err(node, "concatenates along the batch dimension")
    parts = []
    for v in vals:
        if isinstance(v, Const):
            _check_broadcast(b, node, [first, v])
            v = b.emit(node, functools.partial(_const_like, axis=a), _drop_batch_ones([first, v]))
        parts.append(v)
    if len(parts) == 1:
        return parts
    return [b.emit(node, functools.partial(_cat, axis=a), parts)]


def _runs(idx: Sequence[int]) -> List[Tuple[int, int]]:
    """Maximal runs of consecutive increasing indices, as (start, stop) pairs."""
    runs: List[Tuple[int, int]] = []
    for i in idx:
        if runs and runs[-1][1] == i:
            runs[-1] = (runs[-1][0], i + 1)
        else:
            runs.append((i, i + 1))
    return runs


def _take(b: Builder, node: Node, x: Dyn, axis: int, idx: Sequence[int]) -> Dyn:
    dim = x.inner[axis - 1]
    if list(idx) == list(range(dim)):
        return x
    runs = _runs(idx)
    if len(runs) == 1:
        s, e = runs[0]
        return b.emit(node, functools.partial(_narrow, axis=axis, start=s, stop=e), [x])
    return b.emit(node, functools.partial(_take_runs, axis=axis, runs=tuple(runs)), [x])


def _gather(b, node, ins):
    x, ind = ins[0], ins[1]
    axis = int(node.attrs.get("axis", 0))
    if not isinstance(ind, Const) or ind.value.is_floating_point():
        raise b.err(node, "indices must be a constant integer tensor")
    iv = ind.value.to(torch.int64)
    if isinstance(x, Const):
        a = axis + x.value.dim() if axis < 0 else axis
        d = x.value.shape[a]
        return [Const(torch.index_select(x.value, a, torch.where(iv < 0, iv + d, iv)
                                         .reshape(-1)).reshape(
            *x.value.shape[:a], *iv.shape, *x.value.shape[a + 1:]))]
    if isinstance(x, ShapeVal):
        n = len(x.dims)
        picked = [x.dims[i + n if i < 0 else i] for i in iv.reshape(-1).tolist()]
        if iv.dim() == 0:
            return [_shape_value(picked, scalar=True)]
        if iv.dim() == 1:
            return [_shape_value(picked)]
        raise b.err(node, "multi-dimensional indices into a shape value")
    a = _norm_axis(b, node, axis, x.rank)
    if a == 0:
        raise b.err(node, "gathers along the batch dimension")
    d = x.inner[a - 1]
    flat = [i + d if i < 0 else i for i in iv.reshape(-1).tolist()]
    if any(not 0 <= i < d for i in flat):
        raise b.err(node, f"index out of range for a dimension of size {d}")
    if iv.dim() == 0:
        return [b.emit(node, functools.partial(_select, axis=a, index=flat[0]), [x])]
    y = _take(b, node, x, a, flat)
    if iv.dim() > 1:
        inner = list(x.inner)
        y = _dyn_reshape(b, node, y, inner[:a - 1] + list(iv.shape) + inner[a:])
    return [y]


def _slice_indices(dim: int, start: int, end: int, step: int) -> List[int]:
    """The indices ONNX Slice picks along one axis of size ``dim``."""
    if start < 0:
        start += dim
    if end < 0:
        end += dim
    if step > 0:
        start, end = min(max(start, 0), dim), min(max(end, 0), dim)
    else:
        start, end = min(max(start, 0), dim - 1), min(max(end, -1), dim - 1)
    return list(range(start, end, step))


def _slice(b, node, ins):
    x = ins[0]
    if node.opset < 10:
        starts = [int(v) for v in node.attrs["starts"]]
        ends = [int(v) for v in node.attrs["ends"]]
        axes = node.attrs.get("axes")
        steps = None
    else:
        starts = b.ints(node, ins[1], "starts")
        ends = b.ints(node, ins[2], "ends")
        axes = b.ints(node, ins[3], "axes") if len(ins) > 3 and ins[3] is not None else None
        steps = b.ints(node, ins[4], "steps") if len(ins) > 4 and ins[4] is not None else None
    axes = list(range(len(starts))) if axes is None else [int(a) for a in axes]
    steps = [1] * len(starts) if steps is None else steps
    if not len(starts) == len(ends) == len(axes) == len(steps):
        raise b.err(node, "starts, ends, axes and steps differ in length")
    if 0 in steps:
        raise b.err(node, "step 0")
    if isinstance(x, ShapeVal):
        if axes not in ([0], [-1]) or x.scalar:
            raise b.err(node, "unsupported slice of a shape value")
        idx = _slice_indices(len(x.dims), starts[0], ends[0], steps[0])
        return [_shape_value([x.dims[i] for i in idx])]
    if isinstance(x, Const):
        v = x.value
        for s, e, a, st in zip(starts, ends, axes, steps):
            a = a + v.dim() if a < 0 else a
            idx = _slice_indices(v.shape[a], s, e, st)
            v = torch.index_select(v, a, torch.tensor(idx, dtype=torch.int64))
        return [Const(v)]
    y = x
    for s, e, a, st in zip(starts, ends, axes, steps):
        a = _norm_axis(b, node, a, x.rank)
        if a == 0:
            # Only the identity slice of the batch dimension is allowed.
            big = (1 << 31) - 1
            full_end = e >= big if b.file_batch is None else e >= b.file_batch
            if st == 1 and s == 0 and full_end:
                continue
            raise b.err(node, "slices the batch dimension")
        idx = _slice_indices(x.inner[a - 1], s, e, st)
        if not idx:
            raise b.err(node, f"empty slice along axis {a}")
        y = _take(b, node, y, a, idx)
    return [y]


def _shape(b, node, ins):
    x = ins[0]
    start = int(node.attrs.get("start", 0))
    end = node.attrs.get("end")
    dims = list(x.value.shape) if isinstance(x, Const) else \
        [BATCH, *x.inner] if isinstance(x, Dyn) else None
    if dims is None:
        raise b.err(node, "shape of a shape value")
    dims = dims[start:] if end is None else dims[start:int(end)]
    return [_shape_value(dims)]


_FLOAT_TYPES = {1, 10, 11, 16}  # FLOAT, FLOAT16, DOUBLE, BFLOAT16


def _cast(b, node, ins):
    x = ins[0]
    to = int(node.attrs["to"])
    if isinstance(x, Dyn):
        if to not in _FLOAT_TYPES:
            raise b.err(node, "casts the network input to a non-float type")
        return [x]  # float -> float: the module computes in one dtype
    if isinstance(x, ShapeVal):
        if to in _FLOAT_TYPES:
            raise b.err(node, "casts the batch size to float")
        return [x]
    import onnx.helper

    np_dtype = onnx.helper.tensor_dtype_to_np_dtype(to)
    return [Const(torch.from_numpy(np.asarray(x.value.numpy().astype(np_dtype))))]


def _identity_conv(b, node, ins):
    return [ins[0]]


CONVERTERS: Dict[str, Callable] = {
    "Relu": _unary(torch.relu),
    "LeakyRelu": _leaky_relu,
    "Tanh": _unary(torch.tanh),
    "Sigmoid": _unary(torch.sigmoid),
    "Softplus": _unary(F.softplus),
    "Sin": _unary(torch.sin),
    "Cos": _unary(torch.cos),
    "Exp": _unary(torch.exp),
    "Abs": _unary(torch.abs),
    "Neg": _unary(torch.neg),
    "Add": _binary(torch.add),
    "Sub": _binary(torch.sub),
    "Mul": _binary(torch.mul),
    "Div": _binary(torch.div, functools.partial(torch.div, rounding_mode="trunc")),
    "Min": _pairwise(_min2, torch.minimum),
    "Max": _pairwise(_max2, torch.maximum),
    "Clip": _clip,
    "MatMul": _matmul,
    "Gemm": _gemm,
    "Reshape": _reshape_conv,
    "Flatten": _flatten,
    "Squeeze": _squeeze,
    "Unsqueeze": _unsqueeze,
    "Transpose": _transpose,
    "ReduceSum": _reduce(torch.sum, 13),
    "ReduceMean": _reduce(torch.mean, 18),
    "Concat": _concat,
    "Gather": _gather,
    "Slice": _slice,
    "Shape": _shape,
    "Cast": _cast,
    "Identity": _identity_conv,
}
# "Constant" nodes are read by the loader itself (they carry no inputs).
