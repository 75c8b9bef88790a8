"""Values and the step builder behind :func:`load_onnx` (see onnx_ops.py for operators).

Every tensor of the graph becomes one of three kinds of value at load time:

* ``Const``: known now (initializers, Constant nodes, and anything computed only from
  them, folded here once);
* ``ShapeVal``: a list of ints that may contain the symbolic batch size ``BATCH``
  (what ``Shape`` of a batch tensor yields, and the Gather/Concat/... chains that
  exporters build from it to feed a Reshape);
* ``Dyn``: depends on the network input. Its batch dimension is always axis 0; every
  other dimension is static.  Each Dyn carries two probe tensors (batch 2 and 3, float64)
  that the builder runs every step on, so static shapes are known without an ONNX
  shape inference and any step that mixes the batch dimension is caught at load time.

Runtime steps are module-level torch functions (bound with functools.partial, so the
module can be copied and pickled) called on Dyn values and on constants.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch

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
    input: Optional["Dyn"] = None  # the graph input (a batch reference for constants)
    _buf_ids: Dict[int, str] = field(default_factory=dict)

    def err(self, node: Node, msg: str) -> OnnxError:
        return OnnxError(f"{self.path}: node '{node.name}' ({node.op}): {msg}")

    def new_input(self, inner: Sequence[int]) -> Dyn:
        gen = torch.Generator().manual_seed(1234)
        probes = tuple(torch.rand((p, *inner), generator=gen, dtype=torch.float64) * 2 - 1
                       for p in PROBE_BATCHES)
        self.n_values += 1
        self.input = Dyn(self.n_values - 1, probes)
        return self.input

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
            except (RuntimeError, IndexError, ValueError, TypeError) as exc:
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


def norm_axis(b: Builder, node: Node, axis: int, rank: int) -> int:
    a = axis + rank if axis < 0 else axis
    if not 0 <= a < rank:
        raise b.err(node, f"axis {axis} out of range for rank {rank}")
    return a


def shape_value(dims: List[Union[int, _Batch]], scalar: bool = False) -> Value:
    if BATCH in dims:
        return ShapeVal(dims, scalar)
    t = torch.tensor(dims, dtype=torch.int64)
    return Const(t.reshape(()) if scalar else t)


def _reshape(x, *, shape):
    return x.reshape(shape)


def check_broadcast(b: Builder, node: Node, args: Sequence[Value]) -> None:
    """Broadcasting must leave the batch dimension at axis 0."""
    if any(isinstance(a, ShapeVal) for a in args) or not any(isinstance(a, Dyn) for a in args):
        raise b.err(node, "arithmetic on the batch size (dynamic shapes that cannot be "
                          "resolved)")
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


def drop_batch_ones(args: Sequence[Value]) -> List[Value]:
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


def axes_arg(b, node, ins, attr_before: int) -> Optional[List[int]]:
    """Axes given as an attribute (opset < attr_before) or as the 2nd input."""
    if node.opset < attr_before:
        ax = node.attrs.get("axes")
        return None if ax is None else [int(a) for a in ax]
    if len(ins) > 1 and ins[1] is not None:
        return b.ints(node, ins[1], "axes")
    return None


def dyn_reshape(b: Builder, node: Node, x: Dyn, inner: Sequence[int]) -> Dyn:
    return b.emit(node, functools.partial(_reshape, shape=(-1, *[int(d) for d in inner])), [x])
