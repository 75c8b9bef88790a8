"""Load an ONNX network as a plain torch module that auto_LiRPA 0.3 can bound.

    net = load_onnx("ACASXU_run2a_1_1_batch_2000.onnx")   # checked against onnxruntime
    y = net(x)                                            # x: (N, 5) -> y: (N, 5)

The graph is converted node by node into standard torch operations (see
``onnx_ops.py``): initializers become constant tensors (neither parameters nor
registered buffers; see OnnxModule), so gradients only reach the input; every shape is
resolved at load time with the batch dimension kept dynamic; and with ``check=True``
the module is compared with onnxruntime on random inputs before it is returned, in
float32 and float64.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
import torch

from .onnx_error import OnnxError
from .onnx_graph import Builder, Const, Dyn, Node, Step
from .onnx_ops import CONVERTERS
from .ort import run_onnx

__all__ = ["OnnxError", "OnnxModule", "load_onnx", "check_against_onnxruntime",
           "SUPPORTED_OPERATORS"]

#: ONNX operators (default domain) that load_onnx converts.
SUPPORTED_OPERATORS = tuple(sorted([*CONVERTERS, "Constant"]))

_FLOAT_ELEM_TYPES = {1: "float32", 10: "float16", 11: "float64"}


class OnnxModule(torch.nn.Module):
    """An ONNX graph as a torch module on flat inputs.

    forward(x: (N, n_in) float tensor) -> (N, n_out): x is reshaped to the graph's input
    shape with the batch dimension replaced by N, the converted nodes run in order, and
    the output is flattened to (N, n_out).

    Attributes: n_in, n_out (ints); input_name, output_name (the graph's tensor names);
    input_shape, output_shape (the graph's shapes with the batch dimension written -1);
    file_batch (the file's fixed batch size, 1, or None where it is symbolic);
    path (the file, or None).
    """

    def __init__(self, steps: List[Step], n_values: int, out_idx: int,
                 input_shape: Tuple[int, ...], output_shape: Tuple[int, ...],
                 input_name: str, output_name: str,
                 buffers: Dict[str, torch.Tensor], path: Optional[str],
                 file_batch: Optional[int]) -> None:
        super().__init__()
        # Constants are plain tensors, not registered buffers: auto_LiRPA 0.3 marks buffers
        # as batch inputs (BoundBuffers.from_input), which breaks CROWN through x + b and
        # makes x / c a division by a "perturbed" denominator; tensors the tracer sees as
        # constants bound correctly.  _apply below keeps .to()/.double() working.
        self._consts: Dict[str, torch.Tensor] = dict(buffers)
        self._steps = steps
        self._n_values = n_values
        self._out_idx = out_idx
        self.input_shape = tuple(input_shape)
        self.n_in = int(np.prod(input_shape[1:]))
        self.output_shape = tuple(output_shape)
        self.n_out = int(np.prod(output_shape[1:]))
        self.input_name = input_name
        self.output_name = output_name
        self.path = path
        self.file_batch = file_batch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.jit.is_tracing() and (x.dim() != 2 or x.shape[1] != self.n_in):
            raise ValueError(f"OnnxModule({self.path}): expected input (N, {self.n_in}), "
                             f"got {tuple(x.shape)}")
        env: List[Optional[torch.Tensor]] = [None] * self._n_values
        consts = self._consts
        # A constant target shape with -1 for the batch keeps any batch size traceable.
        env[0] = x if len(self.input_shape) == 2 else x.reshape(-1, *self.input_shape[1:])
        for step in self._steps:
            args = [env[k] if kind == "v" else consts[k] for kind, k in step.args]
            env[step.out] = step.fn(*args)
        y = env[self._out_idx]
        return y if y.dim() == 2 else y.reshape(-1, self.n_out)

    def _apply(self, fn, recurse=True):  # .to(dtype/device), .double(), .float(), ...
        super()._apply(fn, recurse)
        self._consts = {k: fn(v) for k, v in self._consts.items()}
        return self

    def constants(self) -> Dict[str, torch.Tensor]:
        """The graph's constants (initializers and folded values) by internal name."""
        return dict(self._consts)

    def extra_repr(self) -> str:
        return (f"path={self.path!r}, input_shape={self.input_shape}, n_in={self.n_in}, "
                f"n_out={self.n_out}, steps={len(self._steps)}")


def _read_model(path: str):
    import onnx

    p = Path(path)
    if not p.is_file():
        raise OnnxError(f"{path}: file not found")
    try:
        model = onnx.load(str(p))
    except Exception as exc:  # protobuf DecodeError and friends
        raise OnnxError(f"{path}: not an ONNX file ({type(exc).__name__}: {exc})") from None
    g = model.graph
    if len(g.output) == 0 or len(g.input) == 0:
        raise OnnxError(f"{path}: not an ONNX file (no graph with inputs and outputs)")
    return model


def _opset(model) -> int:
    versions = [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")]
    return max(versions) if versions else 1


def _tensor(path: str, proto, what: str) -> torch.Tensor:
    from onnx import numpy_helper

    try:
        arr = numpy_helper.to_array(proto)
    except Exception as exc:
        raise OnnxError(f"{path}: cannot read {what} '{proto.name}': {exc}") from None
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise OnnxError(f"{path}: {what} '{proto.name}' contains NaN or Inf")
    if arr.dtype.kind not in "fiub":
        raise OnnxError(f"{path}: {what} '{proto.name}' has unsupported type {arr.dtype}")
    return torch.from_numpy(np.array(arr))  # copy: the proto buffer may be read-only


def _constant_node(path: str, node) -> torch.Tensor:
    import onnx.helper

    if len(node.attribute) != 1:
        raise OnnxError(f"{path}: Constant node '{node.name}' needs exactly one value attribute")
    attr = node.attribute[0]
    if attr.name == "value":
        t = attr.t
        if not t.name:
            t.name = node.output[0]
        return _tensor(path, t, "constant")
    val = onnx.helper.get_attribute_value(attr)
    if attr.name in ("value_float", "value_floats"):
        arr = np.asarray(val, dtype=np.float32)
        if not np.all(np.isfinite(arr)):
            raise OnnxError(f"{path}: constant '{node.output[0]}' contains NaN or Inf")
        return torch.from_numpy(arr)
    if attr.name in ("value_int", "value_ints"):
        return torch.from_numpy(np.asarray(val, dtype=np.int64))
    raise OnnxError(f"{path}: Constant node '{node.name}': unsupported attribute '{attr.name}'")


def _graph_input(path: str, g, init_names) -> Tuple[str, Tuple[int, ...], Optional[int]]:
    """The one non-initializer input: (name, shape with batch -1, fixed batch or None)."""
    real = [i for i in g.input if i.name not in init_names]
    if len(real) != 1:
        raise OnnxError(f"{path}: expected exactly one graph input that is not an "
                        f"initializer, found {[i.name for i in real]}")
    inp = real[0]
    tt = inp.type.tensor_type
    if tt.elem_type not in _FLOAT_ELEM_TYPES:
        raise OnnxError(f"{path}: input '{inp.name}' has non-float element type {tt.elem_type}")
    if not tt.HasField("shape"):
        raise OnnxError(f"{path}: input '{inp.name}' has no shape (dynamic shapes that cannot "
                        "be resolved)")
    dims = tt.shape.dim
    if len(dims) < 2:
        raise OnnxError(f"{path}: input '{inp.name}' has rank {len(dims)}; expected a batch "
                        "dimension followed by the feature dimensions")
    b0 = dims[0].dim_value if dims[0].HasField("dim_value") and dims[0].dim_value > 0 else None
    if b0 is not None and b0 != 1:
        raise OnnxError(f"{path}: input '{inp.name}' has a fixed batch dimension {b0}; only 1 "
                        "or a symbolic batch dimension is supported")
    inner = []
    for k, d in enumerate(dims[1:], start=1):
        if not (d.HasField("dim_value") and d.dim_value > 0):
            raise OnnxError(f"{path}: input '{inp.name}' dimension {k} is "
                            f"'{d.dim_param or '?'}' (dynamic shapes that cannot be resolved)")
        inner.append(int(d.dim_value))
    return inp.name, (-1, *inner), b0


def _unsupported(model) -> List[str]:
    bad = []
    for n in model.graph.node:
        if n.domain not in ("", "ai.onnx") or (n.op_type not in CONVERTERS
                                               and n.op_type != "Constant"):
            op = n.op_type if n.domain in ("", "ai.onnx") else f"{n.domain}.{n.op_type}"
            bad.append(f"{op} (node '{n.name}')" if n.name else op)
    return bad


def _convert(path: str, model) -> OnnxModule:
    import onnx.helper

    g = model.graph
    opset = _opset(model)
    bad = _unsupported(model)
    if bad:
        raise OnnxError(f"{path}: unsupported operator(s): {', '.join(bad)}")
    if len(g.output) != 1:
        raise OnnxError(f"{path}: expected exactly one graph output, found "
                        f"{[o.name for o in g.output]}")
    values: Dict[str, object] = {}
    for init in g.initializer:
        values[init.name] = Const(_tensor(path, init, "initializer"))
    in_name, input_shape, b0 = _graph_input(path, g, set(values))
    b = Builder(path=path, file_batch=b0)
    values[in_name] = b.new_input(input_shape[1:])
    for k, n in _topological(path, g.node, set(values)):
        name = n.name or f"#{k}"
        if n.op_type == "Constant":
            outs = [Const(_constant_node(path, n))]
        else:
            ins = []
            for i in n.input:
                if i == "":
                    ins.append(None)
                else:
                    ins.append(values[i])
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
            node = Node(name, n.op_type, opset, attrs)
            try:
                outs = CONVERTERS[n.op_type](b, node, ins)
            except OnnxError:
                raise
            except (IndexError, KeyError, RuntimeError, TypeError, ValueError) as exc:
                # Malformed attributes/inputs the converter did not anticipate.
                raise OnnxError(f"{path}: node '{name}' ({n.op_type}): cannot convert "
                                f"({type(exc).__name__}: {exc})") from None
        if len(n.output) > len(outs) and any(o for o in n.output[len(outs):]):
            raise OnnxError(f"{path}: node '{name}' ({n.op_type}): only its first output is "
                            "supported")
        for o, v in zip(n.output, outs):
            values[o] = v
    out_name = g.output[0].name
    out = values.get(out_name)
    if not isinstance(out, Dyn):
        raise OnnxError(f"{path}: output '{out_name}' does not depend on input '{in_name}'")
    steps, n_values, out_idx = _prune(b.steps, out.idx)
    used = {k for s in steps for kind, k in s.args if kind == "b"}
    buffers = {k: v for k, v in b.buffers.items() if k in used}
    return OnnxModule(steps, n_values, out_idx, input_shape, (-1, *out.inner), in_name,
                      out_name, buffers, path, b0)


def _topological(path: str, nodes, known) -> List[Tuple[int, object]]:
    """(index, node) in an order where every input is defined before use.

    ONNX requires graphs to be sorted already; this keeps that order where it holds and
    only moves nodes that come too early.  Raises OnnxError for undefined tensors."""
    known = set(known)
    pending = list(enumerate(nodes))
    out = []
    while pending:
        rest = []
        for k, n in pending:
            if all(i == "" or i in known for i in n.input):
                out.append((k, n))
                known.update(o for o in n.output if o)
            else:
                rest.append((k, n))
        if len(rest) == len(pending):
            k, n = rest[0]
            missing = [i for i in n.input if i and i not in known]
            raise OnnxError(f"{path}: node '{n.name or f'#{k}'}' ({n.op_type}) uses tensor "
                            f"'{missing[0]}' that no node or initializer defines (or a cycle)")
        pending = rest
    return out


def _prune(steps: List[Step], out_idx: int) -> Tuple[List[Step], int, int]:
    """Drop steps the output does not need and renumber value slots densely."""
    need = {out_idx}
    kept = []
    for s in reversed(steps):
        if s.out in need:
            kept.append(s)
            need.update(k for kind, k in s.args if kind == "v")
    kept.reverse()
    slot = {0: 0}
    for s in kept:
        slot[s.out] = len(slot)
    new = [Step(s.fn, tuple((kind, slot[k] if kind == "v" else k) for kind, k in s.args),
                slot[s.out]) for s in kept]
    return new, len(slot), slot[out_idx]


def check_against_onnxruntime(module: OnnxModule, path: Union[str, os.PathLike],
                              n_check: int = 64, seed: int = 0, scale: float = 1.0,
                              rtol: float = 1e-4) -> float:
    """Compare ``module`` (float32 and float64 copies) with onnxruntime on ``path``.

    Inputs: zeros plus n_check points uniform in [-scale, scale]^n_in.  A difference
    counts when |torch - ort| > rtol * max(1, max |ort|) (per output column).
    Returns the largest relative difference seen; raises OnnxError beyond rtol.
    """
    rng = np.random.default_rng(seed)
    x = np.concatenate([np.zeros((1, module.n_in)),
                        rng.uniform(-scale, scale, size=(n_check, module.n_in))])
    ref = run_onnx(path, x)
    if ref.shape != (x.shape[0], module.n_out):
        raise OnnxError(f"{path}: onnxruntime output has {ref.shape[1]} values per sample, "
                        f"the converted module {module.n_out}")
    finite_ref = np.where(np.isfinite(ref), np.abs(ref), 0.0)
    denom = np.maximum(1.0, finite_ref.max(axis=0)) if ref.size else 1.0
    worst = 0.0
    for dt in (torch.float32, torch.float64):
        m = copy.deepcopy(module).to(dt)
        with torch.no_grad():
            y = m(torch.as_tensor(x, dtype=dt)).double().numpy()
        fin = np.isfinite(y) & np.isfinite(ref)
        same_special = (y == ref) | (np.isnan(y) & np.isnan(ref))  # equal infs, or NaN
        if not np.all(fin | same_special):
            i, j = np.argwhere(~(fin | same_special))[0]
            raise OnnxError(f"{path}: converted module ({dt}) gives {y[i, j]!r} where "
                            f"onnxruntime gives {ref[i, j]!r} (sample {i}, output {j})")
        rel = np.where(fin, np.abs(np.where(fin, y - ref, 0.0)) / denom, 0.0)
        err = float(rel.max()) if rel.size else 0.0
        if err > rtol:
            i, j = np.unravel_index(np.argmax(rel), rel.shape)
            raise OnnxError(f"{path}: converted module ({dt}) differs from onnxruntime by "
                            f"{err:.3g} (relative) at sample {i}, output {j}: "
                            f"{y[i, j]!r} vs {ref[i, j]!r}; this is a converter bug")
        worst = max(worst, err)
    return worst


def load_onnx(path: Union[str, os.PathLike], check: bool = True, dtype: torch.dtype = torch.float32,
              n_check: int = 64, seed: int = 0) -> OnnxModule:
    """Load the ONNX network at ``path`` as an :class:`OnnxModule` in ``dtype``.

    check: compare with onnxruntime on n_check random inputs plus zeros (float32 and
    float64, relative tolerance 1e-4) and raise OnnxError on disagreement.
    Raises OnnxError naming the file for: a missing file, a file that is not ONNX,
    unsupported operators (all listed with node names), more than one non-initializer
    input or output, NaN/Inf in an initializer or constant, and shapes that cannot be
    resolved with a dynamic batch dimension.
    """
    path = os.fspath(path)
    model = _read_model(path)
    module = _convert(path, model)
    module.eval()
    if check:
        check_against_onnxruntime(module, path, n_check=n_check, seed=seed)
    return module.to(dtype)
