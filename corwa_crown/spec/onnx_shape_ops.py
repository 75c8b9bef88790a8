"""ONNX shape operators (Reshape, Flatten, Squeeze, Unsqueeze, Transpose, Concat,
Gather, Slice, Shape, Cast, Identity) as plain torch steps.

The batch dimension stays at axis 0 and is never sliced, gathered, merged or moved.
Slicing is emitted as ``narrow``-style slices with step 1 (auto_LiRPA 0.3's Slice bound
handles only steps of +-1), and any list of indices (steps, negative steps, Gather) as a
concatenation of such slices (its Gather bound would *overwrite*, not add, the
coefficients of repeated indices).
"""
from __future__ import annotations

import functools
from typing import List, Sequence, Tuple

import numpy as np
import torch

from .onnx_graph import (BATCH, Builder, Const, Dyn, Node, ShapeVal, _Batch, axes_arg,
                         check_broadcast, drop_batch_ones, dyn_reshape, norm_axis,
                         shape_value)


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


def reshape_op(b, node, ins):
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
    if isinstance(x, ShapeVal):
        if len(target) == 1 and target[0] in (-1, len(x.dims)) and not x.scalar:
            return [x]  # a 1-D shape value reshaped to itself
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
        return [dyn_reshape(b, node, x, rest)]
    raise b.err(node, f"shape {target} would mix the batch dimension (dynamic shapes that "
                      "cannot be resolved)")


def flatten_op(b, node, ins):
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
    return [dyn_reshape(b, node, x, [int(np.prod(inner[a - 1:]))])]


def squeeze_op(b, node, ins):
    x = ins[0]
    axes = axes_arg(b, node, ins, 13)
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
        ax = {norm_axis(b, node, a, x.rank) for a in axes}
        if 0 in ax:
            raise b.err(node, "squeezes the batch dimension")
        for a in ax:
            if inner[a - 1] != 1:
                raise b.err(node, f"axis {a} has size {inner[a - 1]}, not 1")
        keep = [d for i, d in enumerate(inner) if i + 1 not in ax]
    return [dyn_reshape(b, node, x, keep)]


def unsqueeze_op(b, node, ins):
    x = ins[0]
    axes = axes_arg(b, node, ins, 13)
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
    ax = sorted({norm_axis(b, node, a, r) for a in axes})
    if 0 in ax:
        raise b.err(node, "inserts a dimension before the batch dimension")
    shape = [None] * r
    for a in ax:
        shape[a] = 1
    it = iter([BATCH, *x.inner])
    shape = [d if d is not None else next(it) for d in shape]
    return [dyn_reshape(b, node, x, shape[1:])]


def transpose_op(b, node, ins):
    x = ins[0]
    rank = x.value.dim() if isinstance(x, Const) else getattr(x, "rank", 1)
    perm = node.attrs.get("perm")
    perm = list(range(rank))[::-1] if perm is None else [int(p) for p in perm]
    if isinstance(x, Const):
        return [Const(x.value.permute(perm))]
    if not isinstance(x, Dyn) or perm[0] != 0:
        raise b.err(node, f"permutation {perm} moves the batch dimension")
    return [b.emit(node, functools.partial(_permute, perm=tuple(perm)), [x])]


def concat_op(b, node, ins):
    vals = [v for v in ins if v is not None]
    axis = int(node.attrs["axis"])
    if all(isinstance(v, Const) for v in vals):
        return [Const(torch.cat([v.value for v in vals], dim=axis))]
    if all(isinstance(v, (Const, ShapeVal)) for v in vals):
        dims: list = []
        for v in vals:
            dims.extend(v.dims if isinstance(v, ShapeVal) else v.value.reshape(-1).tolist())
        return [shape_value(dims)]
    if any(isinstance(v, ShapeVal) for v in vals):
        raise b.err(node, "concatenates a shape value with a batch tensor")
    first = next(v for v in vals if isinstance(v, Dyn))
    a = norm_axis(b, node, axis, first.rank)
    if a == 0:
        raise b.err(node, "concatenates along the batch dimension")
    parts = []
    for v in vals:
        if isinstance(v, Const):
            check_broadcast(b, node, [first, v])
            v = b.emit(node, functools.partial(_const_like, axis=a), drop_batch_ones([first, v]))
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


def gather_op(b, node, ins):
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
            return [shape_value(picked, scalar=True)]
        if iv.dim() == 1:
            return [shape_value(picked)]
        raise b.err(node, "multi-dimensional indices into a shape value")
    a = norm_axis(b, node, axis, x.rank)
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
        y = dyn_reshape(b, node, y, inner[:a - 1] + list(iv.shape) + inner[a:])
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


def slice_op(b, node, ins):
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
        return [shape_value([x.dims[i] for i in idx])]
    if isinstance(x, Const):
        v = x.value
        for s, e, a, st in zip(starts, ends, axes, steps):
            a = a + v.dim() if a < 0 else a
            idx = _slice_indices(v.shape[a], s, e, st)
            v = torch.index_select(v, a, torch.tensor(idx, dtype=torch.int64))
        return [Const(v)]
    y = x
    for s, e, a, st in zip(starts, ends, axes, steps):
        a = norm_axis(b, node, a, x.rank)
        if a == 0:
            # Only the identity slice of the batch dimension is allowed.
            if b.file_batch is not None:
                keeps_all = _slice_indices(b.file_batch, s, e, st) == list(range(b.file_batch))
            else:
                keeps_all = st == 1 and s == 0 and e >= (1 << 31) - 1
            if keeps_all:
                continue
            raise b.err(node, "slices the batch dimension")
        idx = _slice_indices(x.inner[a - 1], s, e, st)
        if not idx:
            raise b.err(node, f"empty slice along axis {a}")
        y = _take(b, node, y, a, idx)
    return [y]


def shape_op(b, node, ins):
    x = ins[0]
    start = int(node.attrs.get("start", 0))
    end = node.attrs.get("end")
    dims = list(x.value.shape) if isinstance(x, Const) else \
        [BATCH, *x.inner] if isinstance(x, Dyn) else ([] if x.scalar else [len(x.dims)])
    dims = dims[start:] if end is None else dims[start:int(end)]
    return [shape_value(dims)]


_FLOAT_TYPES = {1, 10, 11, 16}  # FLOAT, FLOAT16, DOUBLE, BFLOAT16


def cast_op(b, node, ins):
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


def identity_op(b, node, ins):
    return [ins[0]]
