"""ONNX operators as plain torch steps: the converter table behind :func:`load_onnx`.

This file holds the arithmetic, activation, linear, Clip/Min/Max and reduction
operators and the table of all converters; shape operators are in onnx_shape_ops.py,
values and the step builder in onnx_graph.py.  Only standard torch ops are emitted, in
forms that auto_LiRPA 0.3's tracer turns into operators it bounds soundly: Clip/Min/Max
are written with relu, and a MatMul on inputs of rank > 2 becomes a block-diagonal
Linear on the flattened features.
"""
from __future__ import annotations

import functools
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from . import onnx_shape_calc as calc
from . import onnx_shape_ops as shp
from .onnx_graph import (Builder, Const, Dyn, Node, Value, axes_arg, check_broadcast,
                         drop_batch_ones, dyn_reshape, norm_axis)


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


def _int_pow(x, *, n):
    y = x
    for _ in range(n - 1):
        y = y * x
    return y


def _batch_norm(x, mean, std, scale, bias):  # the operator's own order of operations
    return (x - mean) / std * scale + bias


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


def _binary(fn: Callable, int_fn: Optional[Callable] = None):
    def conv(b, node, ins):
        x, y = ins[0], ins[1]
        if isinstance(x, Const) and isinstance(y, Const):
            f = int_fn if (int_fn and not x.value.is_floating_point()) else fn
            return [Const(f(x.value, y.value))]
        check_broadcast(b, node, [x, y])
        return [b.emit(node, fn, drop_batch_ones([x, y]))]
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
                check_broadcast(b, node, [acc, v])
                acc = b.emit(node, rt_fn, drop_batch_ones([acc, v]))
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
    h = x if x.rank == 2 else dyn_reshape(b, node, x, [size])
    y = b.emit(node, F.linear, [h, Const(weight.contiguous())])
    return y if len(out_inner) == 1 else dyn_reshape(b, node, y, out_inner)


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
        return [b.emit(node, torch.matmul, drop_batch_ones([x, y]))]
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
        return [b.emit(node, torch.matmul, drop_batch_ones([x, y]))]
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
        check_broadcast(b, node, [cs, prod])
        return [b.emit(node, torch.add, drop_batch_ones([cs, prod]))]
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
    check_broadcast(b, node, [y, cs])
    return [b.emit(node, torch.add, drop_batch_ones([y, cs]))]


def _pow(b, node, ins):
    x, e = ins[0], ins[1]
    if isinstance(x, Const) and isinstance(e, Const):
        return [Const(torch.pow(x.value, e.value))]
    if not isinstance(e, Const) or e.value.numel() != 1:
        raise b.err(node, "the exponent must be a constant scalar")
    p = float(e.value.reshape(()))
    if p not in (1.0, 2.0, 3.0, 4.0):
        raise b.err(node, f"exponent {p}: only the integer exponents 1 to 4 are supported")
    # x * x ... : auto_LiRPA 0.3 bounds products, not Pow with a cast constant exponent.
    return [b.emit(node, functools.partial(_int_pow, n=int(p)), [x])]


def _dropout(b, node, ins):
    if len(ins) > 2 and ins[2] is not None:
        if not isinstance(ins[2], Const) or bool(ins[2].value.reshape(-1)[0]):
            raise b.err(node, "training_mode must be a constant false")
    return [ins[0]]  # inference: the identity


def _batchnorm(b, node, ins):
    x = ins[0]
    if int(node.attrs.get("training_mode", 0)):
        raise b.err(node, "training_mode=1 is unsupported")
    stats = ins[1:5]
    if len(stats) != 4 or not all(isinstance(v, Const) and v.value.dim() == 1 for v in stats):
        raise b.err(node, "scale, B, mean and var must be constant vectors")
    if not isinstance(x, Dyn) or x.rank < 2:
        raise b.err(node, "input must be a batch tensor of rank >= 2")
    eps = float(node.attrs.get("epsilon", 1e-5))
    ch = x.inner[0]
    scale, bias, mean, var = (v.value.reshape(ch, *[1] * (x.rank - 2)) for v in stats)
    std = torch.sqrt(var + torch.tensor(eps, dtype=var.dtype))
    return [b.emit(node, _batch_norm, [x] + [Const(t) for t in (mean, std, scale, bias)])]


def _reduce(torch_fn: Callable, attr_before: int):
    def conv(b, node, ins):
        x = ins[0]
        keep = bool(int(node.attrs.get("keepdims", 1)))
        axes = axes_arg(b, node, ins, attr_before)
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
        ax = tuple(sorted({norm_axis(b, node, a, x.rank) for a in axes}))
        if 0 in ax:
            raise b.err(node, "reduces over the batch dimension")
        return [b.emit(node, functools.partial(torch_fn, dim=ax, keepdim=keep), [x])]
    return conv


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
    "Reshape": shp.reshape_op,
    "Flatten": shp.flatten_op,
    "Squeeze": shp.squeeze_op,
    "Unsqueeze": shp.unsqueeze_op,
    "Transpose": shp.transpose_op,
    "ReduceSum": _reduce(torch.sum, 13),
    "ReduceMean": _reduce(torch.mean, 18),
    "Concat": shp.concat_op,
    "Gather": shp.gather_op,
    "Slice": shp.slice_op,
    "Shape": shp.shape_op,
    "Cast": shp.cast_op,
    "Identity": shp.identity_op,
    # beyond the core list: common in exported inference graphs
    "Sum": _pairwise(torch.add, torch.add),
    "Pow": _pow,
    "Dropout": _dropout,
    "BatchNormalization": _batchnorm,
    # shape computations as torch.onnx writes them for expand()/repeat()
    "Equal": calc.equal_op,
    "Where": calc.where_op,
    "ConstantOfShape": calc.constant_of_shape_op,
    "Expand": calc.expand_op,
    "Tile": calc.tile_op,
}
# "Constant" nodes are read by the loader itself (they carry no inputs).
