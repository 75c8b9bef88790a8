"""Errors of load_onnx: every message names the file and the node/tensor at fault."""
from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from corwa_crown.spec.onnx_load import OnnxError, check_against_onnxruntime, load_onnx

from _onnx_graphs import arr, ints, node, save_model


def test_missing_and_non_onnx_files(tmp_path):
    with pytest.raises(OnnxError, match="nope.onnx: file not found"):
        load_onnx(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00\xff this is not protobuf \x12\x34" * 10)
    with pytest.raises(OnnxError, match="bad.onnx: not an ONNX file"):
        load_onnx(bad)
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    with pytest.raises(OnnxError, match="empty.onnx: not an ONNX file"):
        load_onnx(empty)


def test_unsupported_operators_all_listed(tmp_path):
    nodes = [node("Conv", ["x", "w"], "c", name="conv1"),
             helper.make_node("LSTM", ["c", "w", "w"], ["l"]),
             node("Relu", ["l"], "r"),
             node("Erf", ["r"], "y", name="erf_7")]
    p = save_model(tmp_path, "unsup", nodes, [1, 1, 4, 4], {"w": arr(1, 1, 3, 3)}, check=False)
    with pytest.raises(OnnxError) as ei:
        load_onnx(p)
    msg = str(ei.value)
    assert msg.startswith(str(p)) and "unsupported operator(s)" in msg
    assert "Conv (node 'conv1')" in msg and "LSTM" in msg and "Erf (node 'erf_7')" in msg
    assert "Relu" not in msg


def test_two_inputs_or_two_outputs(tmp_path):
    x2 = helper.make_tensor_value_info("x2", TensorProto.FLOAT, ["N", 3])
    p = save_model(tmp_path, "two_in", [node("Add", ["x", "x2"], "y")], ["N", 3],
                   extra_inputs=[x2])
    with pytest.raises(OnnxError, match=r"two_in.onnx: expected exactly one graph input.*x2"):
        load_onnx(p)
    p = save_model(tmp_path, "two_out", [node("Relu", ["x"], "y"), node("Tanh", ["x"], "z")],
                   ["N", 3], outputs=("y", "z"))
    with pytest.raises(OnnxError, match=r"two_out.onnx: expected exactly one graph output"):
        load_onnx(p)


def test_nan_or_inf_in_initializer_or_constant(tmp_path):
    w = arr(3, 3)
    w[1, 2] = np.nan
    p = save_model(tmp_path, "nan", [node("MatMul", ["x", "W_bad"], "y")], ["N", 3],
                   {"W_bad": w})
    with pytest.raises(OnnxError, match=r"nan.onnx: initializer 'W_bad' contains NaN or Inf"):
        load_onnx(p)
    nodes = [node("Constant", [], "kinf", value=numpy_helper.from_array(
        np.asarray([1.0, np.inf, 0.0], dtype=np.float32), "kinf")),
        node("Mul", ["x", "kinf"], "y")]
    p = save_model(tmp_path, "inf", nodes, ["N", 3])
    with pytest.raises(OnnxError, match=r"inf.onnx: constant 'kinf' contains NaN or Inf"):
        load_onnx(p)


def test_unresolvable_shapes(tmp_path):
    p = save_model(tmp_path, "dyn", [node("Relu", ["x"], "y")], ["N", "M"])
    with pytest.raises(OnnxError, match=r"dyn.onnx: input 'x' dimension 1 is 'M'"):
        load_onnx(p)
    p = save_model(tmp_path, "rank1", [node("Relu", ["x"], "y")], [5])
    with pytest.raises(OnnxError, match=r"rank1.onnx: input 'x' has rank 1"):
        load_onnx(p)


@pytest.mark.parametrize("case,nodes,inits,pattern", [
    ("mixreshape", [node("Reshape", ["x", "s"], "y", name="rs")], {"s": ints(-1)},
     r"node 'rs' \(Reshape\): .*batch"),
    ("mixreshape2", [node("Reshape", ["x", "s"], "y", name="rs")], {"s": ints(3, -1)},
     r"node 'rs' \(Reshape\): .*batch"),
    ("transpose", [node("Transpose", ["x"], "y", name="tr")], {},
     r"node 'tr' \(Transpose\): permutation \[1, 0\] moves the batch"),
    ("gather0", [node("Gather", ["x", "i"], "y", name="g", axis=0)], {"i": ints(0)},
     r"node 'g' \(Gather\): gathers along the batch"),
    ("reduceall", [node("ReduceSum", ["x"], "y", name="rsum")], {},
     r"node 'rsum' \(ReduceSum\): reducing over all axes"),
    ("slicebatch", [node("Slice", ["x", "s", "e", "a"], "y", name="sl")],
     {"s": ints(1), "e": ints(3), "a": ints(0)}, r"node 'sl' \(Slice\): slices the batch"),
    ("shapemath", [node("Shape", ["x"], "sh"), node("Gather", ["sh", "i"], "n"),
                   node("Mul", ["n", "two"], "n2"), node("Unsqueeze", ["n2", "a"], "n3"),
                   node("Reshape", ["x", "n3"], "y")],
     {"i": np.asarray(0, dtype=np.int64), "two": np.asarray(2, dtype=np.int64), "a": ints(0)},
     r"node 'Mul_n2' \(Mul\): arithmetic on the batch size"),
    ("pow", [node("Pow", ["x", "e"], "y", name="pw")], {"e": np.float32(0.5)},
     r"node 'pw' \(Pow\): exponent 0.5: only the integer exponents 1 to 4"),
    ("tile", [node("Tile", ["x", "r"], "y", name="tl")], {"r": ints(2, 1)},
     r"node 'tl' \(Tile\): tiles the batch dimension"),
    ("expand", [node("Expand", ["x", "s"], "y", name="ex")], {"s": ints(3, 1, 6)},
     r"node 'ex' \(Expand\): moves the batch dimension"),
    ("noaxis", [node("Concat", ["x", "x"], "y", name="cc")], {},
     r"node 'cc' \(Concat\): cannot convert \(KeyError: 'axis'\)"),
    ("dynindex", [node("Cast", ["x"], "xi", to=TensorProto.INT64),
                  node("Gather", ["x", "xi"], "y", name="gd", axis=1)], {},
     r"node 'Cast_xi' \(Cast\): casts the network input to a non-float type"),
])
def test_batch_mixing_graphs_are_refused(tmp_path, case, nodes, inits, pattern):
    p = save_model(tmp_path, case, nodes, ["N", 6], inits, check=False)
    with pytest.raises(OnnxError, match=rf"{case}.onnx: " + pattern):
        load_onnx(p)


def test_output_independent_of_input_and_onnxruntime_failure(tmp_path):
    nodes = [node("Relu", ["x"], "r"), node("Constant", [], "y", value_floats=[1.0, 2.0])]
    p = save_model(tmp_path, "constout", nodes, ["N", 3])
    with pytest.raises(OnnxError, match=r"constout.onnx: output 'y' does not depend on input"):
        load_onnx(p)
    # Valid only for a batch of 1 (ONNX Concat does not broadcast): onnxruntime fails on
    # the check's batch, and that must surface as an OnnxError naming the file.
    nodes = [node("Concat", ["x", "c"], "y", axis=1)]
    p = save_model(tmp_path, "concatN", nodes, ["N", 3], {"c": arr(1, 2)}, check=False)
    with pytest.raises(OnnxError, match=r"concatN.onnx: onnxruntime failed to evaluate"):
        load_onnx(p)


def test_unsorted_graph_is_sorted_and_undefined_tensor_is_named(tmp_path):
    nodes = [node("Tanh", ["h"], "y"), node("MatMul", ["x", "W"], "h")]
    p = save_model(tmp_path, "unsorted", nodes, ["N", 3], {"W": arr(3, 2)}, check=False)
    m = load_onnx(p)  # agrees with onnxruntime (which sorts too)
    assert m.n_out == 2
    nodes = [node("MatMul", ["x", "W"], "h"), node("Add", ["h", "ghost"], "y", name="add1")]
    p = save_model(tmp_path, "ghost", nodes, ["N", 3], {"W": arr(3, 2)}, check=False)
    with pytest.raises(OnnxError, match=r"ghost.onnx: node 'add1' \(Add\) uses tensor 'ghost'"):
        load_onnx(p)


def test_graph_without_nodes(tmp_path):
    p = save_model(tmp_path, "nonode", [], ["N", 3], outputs=("x",), check=False)
    m = load_onnx(p)
    x = torch.rand(4, 3)
    assert torch.equal(m(x), x)


def test_forward_rejects_wrong_input_shape(tmp_path):
    p = save_model(tmp_path, "fw", [node("Relu", ["x"], "y")], ["N", 3])
    m = load_onnx(p)
    with pytest.raises(ValueError, match=r"expected input \(N, 3\)"):
        m(torch.zeros(2, 4))


def test_check_catches_a_wrong_module(tmp_path):
    p = save_model(tmp_path, "wrong", [node("MatMul", ["x", "W"], "h"),
                                       node("Tanh", ["h"], "y")], ["N", 3], {"W": arr(3, 2)})
    m = load_onnx(p, check=False)
    assert check_against_onnxruntime(m, p) < 1e-5
    name, w = next(iter(m.constants().items()))
    m._consts[name] = w * 1.001  # a converter bug of 0.1%
    with pytest.raises(OnnxError, match=r"wrong.onnx: converted module .* differs from "
                                        r"onnxruntime"):
        check_against_onnxruntime(m, p)


def test_copy_pickle_and_dtype_moves(tmp_path):
    p = save_model(tmp_path, "pk", [node("Gemm", ["x", "W", "b"], "h", transB=1),
                                    node("Softplus", ["h"], "y")], ["N", 3],
                   {"W": arr(4, 3), "b": arr(4)})
    m = load_onnx(p)
    x = torch.rand(5, 3)
    y = m(x)
    m2 = pickle.loads(pickle.dumps(m))
    torch.testing.assert_close(m2(x), y, rtol=0, atol=0)
    m3 = copy.deepcopy(m).double()
    assert m3(x.double()).dtype == torch.float64
    assert m(x).dtype == torch.float32  # the original was not changed
