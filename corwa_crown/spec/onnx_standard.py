"""Rewrite exported condition graphs to a small, standard operator set.

torch exports a condition module with a few operators that other verifiers
(Marabou, nnenum) do not read: ``Abs`` and ``ReduceSum`` (from the Lyapunov net's
1-norms), ``Neg`` and ``Identity`` (shared weights).  :func:`standardize` replaces
them by exact equivalents:

  Identity(x)              -> x (the consumers read x directly)
  Neg(x)                   -> Mul(x, -1)
  Abs(x)                   -> Add(Relu(x), Relu(Mul(x, -1)))      (exact: one term is 0)
  ReduceSum(x, axes=[1])   -> MatMul(x, ones(k, 1))               (x of shape (N, k))
  Slice(x, a:b, axis 1)    -> MatMul(x, S), S the 0/1 column selection (k, b - a)

and a second pass puts every Sub and Mul in the "variable first, constant
second" linear form that simple parsers (Marabou 2.0: Sub only as var - const of
equal shape, Mul only as var * scalar) accept:

  Sub(a, b) -> Add(a, Mul(b, -1))
  Sub(a, c) -> Gemm(a, I, -c);  Sub(c, b) -> Gemm(Mul(b, -1), I, c);  Add(a, c) -> Gemm(a, I, c)
  Mul(a, c) -> Mul(a, c) for a scalar c, MatMul(a, diag(c)) for a (k,) vector c

Why Gemm for "tensor + constant": Marabou 2.0 implements Add(a, c) by editing the
constant of the equation that defines a, which is wrong when a has other
consumers (measured: outputs off by exactly 2.0 on a barrier query, so Marabou
returned a false sat); Gemm always gets fresh variables.

(a, b: computed tensors; c: an initializer or Constant).  All rewrites are exact
in floating point (negation, multiplication by 1, addition of exact zeros).

The Slice rewrite is exact too (each output is 1 * x_j plus exact zeros) and is
done because Marabou 2.0's ONNX parser has no Slice (measured: "Operation Slice
not implemented"), while every tool reads MatMul.

and strips doc strings, so that the same weights always give the same bytes.
Finally chains of constant affine maps are fused (:func:`_fuse_affine`) and
"x + 0" nodes dropped; fusion is the one step that is not bit-exact (float32
rounding of W1 W2), which is why benchmark export compares onnxruntime with
torch afterwards.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Dict, Iterable, List, Union

import numpy as np

from .onnx_error import OnnxError

#: Operators allowed in benchmark networks (smooth flavour).
STANDARD_OPS = ("Gemm", "MatMul", "Add", "Sub", "Mul", "Relu", "Tanh", "Sigmoid", "Concat", "Slice", "Constant")
#: Operators allowed in ReLU-only networks (piecewise linear: Marabou, nnenum).
RELU_OPS = ("Gemm", "MatMul", "Add", "Sub", "Mul", "Relu", "Concat", "Slice", "Constant")
PRODUCER = "corwa-crown"


def op_types(model_or_path) -> Counter:
    """Counter of the node op types of an ONNX model (ModelProto or path)."""
    import onnx

    m = onnx.load(str(model_or_path)) if isinstance(model_or_path, (str, Path)) else model_or_path
    return Counter(n.op_type for n in m.graph.node)


def check_ops(model_or_path, allowed: Iterable[str], where: str = "") -> None:
    """Raise OnnxError naming the file and the offending op types if any node is outside ``allowed``."""
    bad = sorted(set(op_types(model_or_path)) - set(allowed))
    if bad:
        raise OnnxError(f"{where or model_or_path}: operators {bad} are outside the allowed set {sorted(allowed)}")


def is_piecewise_linear(model_or_path) -> bool:
    """True iff every node is in RELU_OPS and every Mul / Gemm / MatMul has a constant
    operand (so the network is piecewise linear: what Marabou / nnenum solve exactly)."""
    import onnx

    m = onnx.load(str(model_or_path)) if isinstance(model_or_path, (str, Path)) else model_or_path
    consts = _const_values(m.graph)
    for n in m.graph.node:
        if n.op_type not in RELU_OPS:
            return False
        if n.op_type in ("Mul", "MatMul", "Gemm") and not any(x in consts for x in n.input[:2]):
            return False
    return True


def _const_values(graph) -> Dict[str, np.ndarray]:
    from onnx import numpy_helper

    vals = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for n in graph.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    vals[n.output[0]] = numpy_helper.to_array(a.t)
    return vals


def _static_shapes(model) -> Dict[str, List]:
    import onnx

    inf = onnx.shape_inference.infer_shapes(model)
    out = {}
    for vi in list(inf.graph.value_info) + list(inf.graph.input) + list(inf.graph.output):
        dims = vi.type.tensor_type.shape.dim
        out[vi.name] = [d.dim_value if d.HasField("dim_value") else None for d in dims]
    return out


def _slice_as_matmul(node, ins, consts, shapes, const):
    """Slice along axis 1 of an (N, k) tensor (constant starts/ends/steps) as
    MatMul with a 0/1 selection matrix (k, m)."""
    from onnx import helper

    shp = shapes.get(node.input[0])
    vals = []
    for j in range(1, 5):
        if j < len(ins) and ins[j]:
            if ins[j] not in consts:
                raise OnnxError(f"node {node.name}: Slice input {j} is not a constant")
            vals.append(consts[ins[j]].reshape(-1).tolist())
        else:
            vals.append(None)
    starts, ends, axes, steps = vals
    axes = axes if axes is not None else list(range(len(starts)))
    if shp is None or len(shp) != 2 or shp[1] is None or len(starts) != 1 or axes[0] not in (1, -1):
        raise OnnxError(f"node {node.name}: only Slice along axis 1 of an (N, k) tensor with static k "
                        f"is rewritten (got axes={axes}, shape={shp})")
    step = 1 if steps is None else int(steps[0])
    k = int(shp[1])
    cols = np.arange(k)[slice(int(starts[0]), int(ends[0]), step)]
    if cols.size == 0:
        raise OnnxError(f"node {node.name}: Slice selects no columns")
    sel = np.zeros((k, cols.size), dtype=np.float32)
    sel[cols, np.arange(cols.size)] = 1.0
    return helper.make_node("MatMul", [ins[0], const("select", sel)], [node.output[0]],
                            name=node.name + "/as_matmul")


def _fold_shifts(g) -> None:
    """Third pass: merge chains of "x + c" nodes (Gemm(x, I, c)) and drop "x + 0".

    Why: Marabou 2.0 mis-solves a query whose output is Gemm(Gemm(v, I, c1), I, c2)
    (measured: a false sat; removing the second Gemm made it unsat, as our verifier
    and onnxruntime say).  Merging gives Gemm(v, I, c1 + c2); the float32 sum c1 + c2
    is rounded once, so the result may differ from the chain by one rounding."""
    from onnx import helper, numpy_helper

    inits = {t.name: t for t in g.initializer}

    def shift_bias(n):
        if n.op_type != "Gemm" or len(n.input) != 3 or n.attribute:
            return None
        w, b = inits.get(n.input[1]), inits.get(n.input[2])
        if w is None or b is None:
            return None
        W = numpy_helper.to_array(w)
        if W.ndim != 2 or W.shape[0] != W.shape[1] or not np.array_equal(W, np.eye(W.shape[0], dtype=W.dtype)):
            return None
        return numpy_helper.to_array(b)

    outputs = {o.name for o in g.output}
    uses: Counter = Counter(x for n in g.node for x in n.input)
    producer = {o: n for n in g.node for o in n.output}
    rename: Dict[str, str] = {}
    for n in g.node:
        n.input[:] = [rename.get(x, x) for x in n.input]
        bias = shift_bias(n)
        if bias is None:
            continue
        src = n.input[0]
        prev = producer.get(src)
        pb = shift_bias(prev) if prev is not None else None
        if pb is not None and uses[src] == 1 and src not in outputs:
            name = n.input[2] + "_merged"
            g.initializer.append(numpy_helper.from_array((pb + bias).astype(np.float32), name))
            inits[name] = g.initializer[-1]
            n.input[:] = [prev.input[0], n.input[1], name]
            uses[prev.input[0]] += 1  # prev becomes dead and is dropped later
            bias = pb + bias
            src = n.input[0]
        if not np.any(bias) and n.output[0] not in outputs:
            rename[n.output[0]] = src  # x + 0 = x exactly (up to the sign of a zero)
            uses[src] += uses[n.output[0]]
    for o in g.output:
        if o.name in rename:
            raise OnnxError(f"graph output {o.name} would be renamed")


def _fuse_affine(g) -> None:
    """Fourth pass: a constant-weight MatMul / Gemm whose input comes from another
    one (used nowhere else) becomes a single Gemm(x, W1 W2, b1 W2 + b2).

    Why: Marabou 2.0 lost the bias of Gemm(x, I, c) followed by MatMul(., D)
    (measured: outputs off by c D, hence a spurious sat on a Lyapunov query).
    Fusing changes float32 rounding slightly (checked against torch within 1e-5)."""
    from onnx import helper, numpy_helper

    inits = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    outputs = {o.name for o in g.output}
    uses: Counter = Counter(x for n in g.node for x in n.input)

    def affine(n):
        """(x, W, b or None) for an attribute-free MatMul / Gemm with constant W (and b)."""
        if n.op_type not in ("MatMul", "Gemm") or n.attribute or n.input[0] in inits:
            return None
        W = inits.get(n.input[1])
        if W is None or W.ndim != 2:
            return None
        b = None
        if n.op_type == "Gemm" and len(n.input) > 2:
            if n.input[2] not in inits:
                return None
            b = np.broadcast_to(inits[n.input[2]], (W.shape[1],)).astype(np.float64)
        return n.input[0], W.astype(np.float64), b

    producer, count = {}, [0]
    for n in g.node:
        cur = affine(n)
        prev = producer.get(n.input[0]) if cur is not None else None
        if prev is not None and uses[n.input[0]] == 1 and n.input[0] not in outputs:
            x, W1, b1 = affine(prev)
            _, W2, b2 = cur
            W = W1 @ W2
            b = None if b1 is None and b2 is None else \
                (b1 @ W2 if b1 is not None else 0.0) + (b2 if b2 is not None else 0.0)
            count[0] += 1
            wn = f"/fuse/W_{count[0]}"
            g.initializer.append(numpy_helper.from_array(W.astype(np.float32), wn))
            inits[wn] = W.astype(np.float32)
            ins = [x, wn]
            if b is not None:
                bn = f"/fuse/b_{count[0]}"
                g.initializer.append(numpy_helper.from_array(np.asarray(b, dtype=np.float32), bn))
                inits[bn] = np.asarray(b, dtype=np.float32)
                ins.append(bn)
            new = helper.make_node("Gemm" if b is not None else "MatMul", ins, [n.output[0]], name=n.name + "/fused")
            n.CopyFrom(new)
            uses[x] += 1  # prev becomes dead (dropped later)
        if affine(n) is not None:
            producer[n.output[0]] = n


def _fold_constants(model) -> None:
    """Replace every node whose inputs are all constants by initializers holding
    its outputs (in place).  Such subgraphs come from e.g. an anchored policy,
    net(y) - net(y*), whose net(y*) branch is constant: Marabou 2.0's parser
    expects a Gemm's weight operand to be an initializer and fails with a
    KeyError on a computed one (measured on the trained ReLU certificate)."""
    from onnx import TensorProto, helper, numpy_helper
    from onnx.reference import ReferenceEvaluator

    g = model.graph
    consts = _const_values(g)
    keep = []
    for n in g.node:
        ins = [x for x in n.input if x]
        if n.op_type == "Constant" or not ins or not all(x in consts for x in ins):
            keep.append(n)
            continue
        sub = helper.make_graph([n], "fold", [], [helper.make_tensor_value_info(o, TensorProto.FLOAT, None)
                                                  for o in n.output],
                                initializer=[numpy_helper.from_array(consts[x], x) for x in ins])
        vals = ReferenceEvaluator(helper.make_model(sub, opset_imports=list(model.opset_import))).run(None, {})
        for o, v in zip(n.output, vals):
            consts[o] = np.asarray(v)
            g.initializer.append(numpy_helper.from_array(np.asarray(v), o))
    del g.node[:]
    g.node.extend(keep)


def _drop_dead_nodes(g) -> None:
    """Remove nodes (e.g. Constant nodes whose value was copied into a rewrite)
    whose outputs nothing reads; in place, keeping the order."""
    needed = {o.name for o in g.output}
    keep = []
    for n in reversed(list(g.node)):
        if any(o in needed for o in n.output):
            keep.append(n)
            needed.update(n.input)
    keep.reverse()
    del g.node[:]
    g.node.extend(keep)


def standardize(model):
    """Return a copy of ``model`` (onnx.ModelProto) using only :data:`STANDARD_OPS`
    where the source used Identity / Neg / Abs / ReduceSum (see module docstring).

    Raises OnnxError for a ReduceSum that is not a sum over axis 1 of a rank-2
    tensor with a static width (the only form our condition modules produce)."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.ModelProto.FromString(model.SerializeToString())
    g = model.graph
    consts = _const_values(g)
    shapes = _static_shapes(model)
    alias: Dict[str, str] = {}
    new_nodes, new_inits = [], []
    counter = [0]

    def fresh(stem: str) -> str:
        counter[0] += 1
        return f"/std/{stem}_{counter[0]}"

    def const(stem: str, arr: np.ndarray) -> str:
        name = fresh(stem)
        new_inits.append(numpy_helper.from_array(np.asarray(arr, dtype=np.float32), name))
        return name

    for node in g.node:
        ins = [alias.get(x, x) for x in node.input]
        op = node.op_type
        if op == "Identity":
            alias[node.output[0]] = ins[0]
            continue
        if op == "Neg":
            new_nodes.append(helper.make_node("Mul", [ins[0], const("minus_one", -1.0)], [node.output[0]],
                                              name=node.name + "/as_mul"))
            continue
        if op == "Abs":
            neg, rp, rn = fresh("abs_neg"), fresh("abs_pos_part"), fresh("abs_neg_part")
            new_nodes += [helper.make_node("Relu", [ins[0]], [rp], name=rp),
                          helper.make_node("Mul", [ins[0], const("minus_one", -1.0)], [neg], name=neg),
                          helper.make_node("Relu", [neg], [rn], name=rn),
                          helper.make_node("Add", [rp, rn], [node.output[0]], name=node.name + "/as_relu")]
            continue
        if op == "ReduceSum":
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            axes = attrs.get("axes")
            if axes is None and len(ins) > 1 and ins[1]:
                if ins[1] not in consts:
                    raise OnnxError(f"node {node.name}: ReduceSum axes are not a constant")
                axes = consts[ins[1]].reshape(-1).tolist()
            shp = shapes.get(node.input[0])
            keep = int(attrs.get("keepdims", 1))
            if shp is None or len(shp) != 2 or list(axes or []) not in ([1], [-1]) or shp[1] is None:
                raise OnnxError(f"node {node.name}: only ReduceSum over axis 1 of an (N, k) tensor with "
                                f"static k is rewritten (got axes={axes}, shape={shp})")
            ones = np.ones((shp[1], 1) if keep else (shp[1],), dtype=np.float32)
            new_nodes.append(helper.make_node("MatMul", [ins[0], const("ones", ones)], [node.output[0]],
                                              name=node.name + "/as_matmul"))
            continue
        if op == "Slice":
            new_nodes.append(_slice_as_matmul(node, ins, consts, shapes, const))
            continue
        node = onnx.NodeProto.FromString(node.SerializeToString())
        del node.input[:]
        node.input.extend(ins)
        node.doc_string = ""
        new_nodes.append(node)
    # a graph output produced by an Identity: rename the aliased tensor to the output name
    for out in g.output:
        src = alias.get(out.name)
        if src is None:
            continue
        if src in {i.name for i in g.input} or src in consts:
            raise OnnxError(f"graph output {out.name} is an input or constant; nothing to compute")
        for n in new_nodes:
            n.output[:] = [out.name if o == src else o for o in n.output]
            n.input[:] = [out.name if x == src else x for x in n.input]
    del g.node[:]
    g.node.extend(new_nodes)
    g.initializer.extend(new_inits)
    _fold_constants(model)
    _linear_form(model, _const_values(g), _static_shapes(model))
    _fold_shifts(g)
    _fuse_affine(g)
    _drop_dead_nodes(g)
    used = {x for n in g.node for x in n.input}
    keep_inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(keep_inits)
    del g.value_info[:]
    g.doc_string = ""
    model.doc_string = ""
    model.producer_name, model.producer_version = PRODUCER, "1"
    return model


def _linear_form(model, consts: Dict[str, np.ndarray], shapes: Dict[str, List]):
    """Second pass (see module docstring): Sub / Mul into var-first linear form, in place."""
    from onnx import helper, numpy_helper

    g = model.graph
    nodes, inits, count = [], [], [0]

    def const(stem: str, arr) -> str:
        count[0] += 1
        name = f"/lin/{stem}_{count[0]}"
        inits.append(numpy_helper.from_array(np.asarray(arr, dtype=np.float32), name))
        return name

    def neg(x: str, base: str) -> str:
        count[0] += 1
        out = f"/lin/neg_{count[0]}"
        nodes.append(helper.make_node("Mul", [x, const("minus_one", np.float32(-1.0))], [out], name=base + "/neg"))
        return out

    for node in g.node:
        op, ins, out = node.op_type, list(node.input), node.output[0]
        if op not in ("Sub", "Mul", "Add"):
            nodes.append(node)
            continue
        a, b = ins
        ca, cb = a in consts, b in consts
        if ca and cb:
            raise OnnxError(f"node {node.name}: {op} of two constants was not folded")

        def add_const(var: str, shape_of: str, c: np.ndarray) -> None:
            shp = shapes.get(shape_of)
            if shp is None or len(shp) != 2 or shp[1] is None:
                raise OnnxError(f"node {node.name}: {op} with a constant needs an (N, k) tensor with static k, "
                                f"got shape {shp}")
            k = int(shp[1])
            bias = np.broadcast_to(np.asarray(c, dtype=np.float32).reshape(-1) if np.size(c) > 1
                                   else np.asarray(c, dtype=np.float32).reshape(()), (k,))
            nodes.append(helper.make_node("Gemm", [var, const("eye", np.eye(k)), const("bias", bias)], [out],
                                          name=node.name + "/as_gemm"))

        if op == "Add":
            if ca or cb:
                var, c = (b, consts[a]) if ca else (a, consts[b])
                add_const(var, var, c)
            else:
                nodes.append(node)
            continue
        if op == "Sub":
            if cb:
                add_const(a, a, -consts[b])
            elif ca:
                add_const(neg(b, node.name), b, consts[a])
            else:
                nodes.append(helper.make_node("Add", [a, neg(b, node.name)], [out], name=node.name + "/as_add"))
            continue
        if not (ca or cb):
            nodes.append(node)  # a product of two computed tensors (e.g. a square): smooth, kept as is
            continue
        var, c = (b, consts[a]) if ca else (a, consts[b])
        if c.size == 1:
            nodes.append(helper.make_node("Mul", [var, const("scale", np.float32(c.reshape(())))], [out],
                                          name=node.name + "/scalar"))
            continue
        shp = shapes.get(var)
        if shp is None or len(shp) != 2 or shp[1] is None or c.reshape(-1).size != shp[1] or \
                c.ndim > 2 or (c.ndim == 2 and c.shape[0] != 1):
            raise OnnxError(f"node {node.name}: only Mul of an (N, k) tensor by a scalar or a (k,) vector is "
                            f"rewritten (got constant shape {c.shape}, tensor shape {shp})")
        nodes.append(helper.make_node("MatMul", [var, const("diag", np.diag(c.reshape(-1)))], [out],
                                      name=node.name + "/as_matmul"))
    del g.node[:]
    g.node.extend(nodes)
    g.initializer.extend(inits)


def standardize_file(src: Union[str, Path], dst: Union[str, Path]) -> None:
    """Read ``src``, :func:`standardize` it, check it with onnx.checker and write ``dst``."""
    import onnx

    m = standardize(onnx.load(str(src)))
    try:
        onnx.checker.check_model(m, full_check=True)
    except Exception as exc:
        raise OnnxError(f"{dst}: rewritten model fails onnx.checker: {exc}") from None
    with open(dst, "wb") as fh:
        fh.write(m.SerializeToString())
