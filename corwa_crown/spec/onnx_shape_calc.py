"""Shape-computation operators: Equal, Where, ConstantOfShape, Expand, Tile.

torch.onnx.export writes ``t.expand(x.shape[0], -1)`` and ``x.expand(-1, 3, -1)`` as
chains of Shape, ConstantOfShape, Equal, Where and Expand over shape values.  They are
evaluated here at load time on Python ints with the symbolic batch size ``BATCH``
(known to be >= 1), so only Expand and Tile leave runtime steps, written as additions of
constant zeros and concatenations of slices (forms auto_LiRPA 0.3 bounds; its own Expand
bound breaks the batch dimension).
"""
from __future__ import annotations

import functools
from typing import List, Sequence, Union

import numpy as np
import torch

from .onnx_graph import (BATCH, Builder, Const, Dyn, Node, ShapeVal, Value, _Batch,
                         drop_batch_ones, shape_value)
from .onnx_shape_ops import _take


def _dims(b: Builder, node: Node, v: Value, what: str) -> List[Union[int, _Batch]]:
    """A 1-D shape-like value as a list of ints / BATCH."""
    if isinstance(v, ShapeVal):
        return list(v.dims)
    if isinstance(v, Const) and not v.value.is_floating_point() and v.value.dim() <= 1:
        return [int(t) for t in v.value.reshape(-1).tolist()]
    raise b.err(node, f"{what} must be a constant or a shape value")


def _bcast(b: Builder, node: Node, *lists):
    n = max(len(x) for x in lists)
    out = []
    for x in lists:
        if len(x) not in (1, n):
            raise b.err(node, f"shape values of lengths {[len(y) for y in lists]} do not broadcast")
        out.append(x * n if len(x) == 1 else x)
    return out


def _add_zeros(x, z):
    return x + z


def _batch_const(ref, c, *, rank):
    # A constant repeated over the batch: zero times one input feature, plus c.
    z = torch.flatten(ref, 1)[:, :1] * 0.0
    return z.reshape((-1,) + (1,) * (rank - 1)) + c


def equal_op(b, node, ins):
    x, y = ins[0], ins[1]
    if isinstance(x, Const) and isinstance(y, Const):
        return [Const(torch.eq(x.value, y.value))]
    xs, ys = _bcast(b, node, _dims(b, node, x, "input A"), _dims(b, node, y, "input B"))
    out = []
    for u, v in zip(xs, ys):
        if u is BATCH and v is BATCH:
            out.append(True)
        elif (u is BATCH and v < 1) or (v is BATCH and u < 1):
            out.append(False)  # the batch size is >= 1
        elif u is BATCH or v is BATCH:
            raise b.err(node, "compares the batch size with a positive number (dynamic "
                              "shapes that cannot be resolved)")
        else:
            out.append(u == v)
    return [Const(torch.tensor(out, dtype=torch.bool))]


def where_op(b, node, ins):
    cond, x, y = ins[0], ins[1], ins[2]
    if not isinstance(cond, Const):
        raise b.err(node, "the condition must be a constant")
    if isinstance(x, Const) and isinstance(y, Const):
        return [Const(torch.where(cond.value.bool(), x.value, y.value))]
    if isinstance(x, Dyn) or isinstance(y, Dyn):
        if isinstance(x, ShapeVal) or isinstance(y, ShapeVal):
            raise b.err(node, "mixes a shape value with a batch tensor")
        # where(c, x, y) = x*m + y*(1-m) with a constant 0/1 mask (exact for finite x, y).
        m = cond.value.to(torch.float32)
        tx = b.emit(node, torch.mul, drop_batch_ones([x, Const(m)])) if isinstance(x, Dyn) \
            else Const(x.value * m)
        ty = b.emit(node, torch.mul, drop_batch_ones([y, Const(1.0 - m)])) if isinstance(y, Dyn) \
            else Const(y.value * (1.0 - m))
        return [b.emit(node, torch.add, drop_batch_ones([tx, ty]))]
    cs = [bool(t) for t in cond.value.reshape(-1).tolist()]
    cs, xs, ys = _bcast(b, node, cs, _dims(b, node, x, "X"), _dims(b, node, y, "Y"))
    return [shape_value([u if c else v for c, u, v in zip(cs, xs, ys)])]


def _fill_value(node: Node) -> torch.Tensor:
    from onnx import numpy_helper

    t = node.attrs.get("value")
    if t is None:
        return torch.zeros((), dtype=torch.float32)
    return torch.from_numpy(np.array(numpy_helper.to_array(t))).reshape(())


def constant_of_shape_op(b, node, ins):
    dims = _dims(b, node, ins[0], "the shape")
    val = _fill_value(node)
    if BATCH in dims[1:]:
        raise b.err(node, "the batch size appears after axis 0")
    if not dims or dims[0] is not BATCH:
        return [Const(torch.full([int(d) for d in dims], val.item(), dtype=val.dtype))]
    if not val.is_floating_point():
        raise b.err(node, "an integer tensor shaped by the batch size")
    c = torch.full([int(d) for d in dims[1:]], val.item(), dtype=val.dtype)
    return [b.emit(node, functools.partial(_batch_const, rank=len(dims)), [b.input, Const(c)])]


def expand_op(b, node, ins):
    x, target = ins[0], _dims(b, node, ins[1], "the shape")
    if isinstance(x, ShapeVal):
        raise b.err(node, "expands a shape value")
    xshape = [BATCH, *x.inner] if isinstance(x, Dyn) else list(x.value.shape)
    r = max(len(xshape), len(target))
    xs = [1] * (r - len(xshape)) + xshape
    ts = [1] * (r - len(target)) + target
    out = []
    for k, (u, v) in enumerate(zip(xs, ts)):
        if u is BATCH or v is BATCH:
            # the batch stays the batch: a 1 (or the file's batch) on the other side
            other = v if u is BATCH else u
            if other is not BATCH and other not in (1, b.file_batch):
                raise b.err(node, f"dimension {k} mixes the batch size with {other}")
            out.append(BATCH)
        elif u != v and 1 not in (u, v):
            raise b.err(node, f"shape {xshape} does not broadcast to {target}")
        else:
            out.append(max(u, v))
    if BATCH in out[1:] or (isinstance(x, Dyn) and (r != len(xshape))):
        raise b.err(node, "moves the batch dimension away from axis 0")
    if isinstance(x, Const):
        if BATCH not in out:
            return [Const(x.value.expand(out).clone())]
        c = x.value.expand([1, *out[1:]]).reshape(out[1:]).clone()
        return [b.emit(node, functools.partial(_batch_const, rank=len(out)),
                       [b.input, Const(c)])]
    if list(out[1:]) == list(x.inner):
        return [x]
    zeros = Const(torch.zeros(out[1:], dtype=torch.float32))
    return [b.emit(node, _add_zeros, [x, zeros])]


def tile_op(b, node, ins):
    x = ins[0]
    reps = b.ints(node, ins[1], "repeats")
    if isinstance(x, Const):
        return [Const(x.value.repeat(reps))]
    if not isinstance(x, Dyn) or len(reps) != x.rank:
        raise b.err(node, "repeats must have one entry per input dimension")
    if reps[0] != 1:
        raise b.err(node, "tiles the batch dimension")
    y = x
    for axis, r in enumerate(reps[1:], start=1):
        if r < 1:
            raise b.err(node, f"repeat {r} along axis {axis}")
        if r > 1:
            y = _take(b, node, y, axis, list(range(x.inner[axis - 1])) * r)
    return [y]
