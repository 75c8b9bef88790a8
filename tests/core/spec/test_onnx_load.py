"""ONNX -> torch conversion (corwa_crown.spec.onnx_load) against onnxruntime.

Synthetic graphs are built with onnx.helper in tmp_path, one per operator family; each
is loaded (which already compares with onnxruntime) and compared again here on fresh,
wider inputs in float32 and float64.  CROWN bounds of converted modules are checked
against dense sampling (the bound must never exceed the sampled minimum).
"""
from __future__ import annotations

import copy
import pickle
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from corwa_crown.spec.onnx_load import OnnxError, OnnxModule, check_against_onnxruntime, load_onnx
from corwa_crown.spec.ort import run_onnx

from _onnx_graphs import RNG, arr, assert_agrees, crown_sound, ints, node, save_model

REPO = Path(__file__).resolve().parents[3]
_CANDIDATES = [REPO.parent / "shared", REPO / "shared"]
SHARED = next((p for p in _CANDIDATES if (p / "benchmarks" / "acasxu" / "onnx").is_dir()), None)
ACAS = sorted((SHARED / "benchmarks" / "acasxu" / "onnx").glob("*.onnx")) if SHARED else []
needs_acas = pytest.mark.skipif(not ACAS, reason="ACAS Xu benchmark not found beside the repo "
                                                  f"(looked in {[str(p) for p in _CANDIDATES]})")

@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


# ------------------------------------------------------------------ ACAS Xu

@needs_acas
@pytest.mark.parametrize("k", [0, 17, 44])
def test_acasxu_loads_and_agrees(k):
    path = ACAS[k % len(ACAS)]
    load_onnx(path)  # warm-up: first onnx/onnxruntime use
    t0 = time.perf_counter()
    m = load_onnx(path)
    t_load = time.perf_counter() - t0
    assert t_load < 0.5, f"load with check took {t_load:.3f} s"
    assert (m.n_in, m.n_out) == (5, 5)
    assert m.input_name == "input" and m.input_shape == (-1, 1, 1, 5) and m.file_batch == 1
    assert m.output_name == "linear_7_Add" and m.output_shape == (-1, 5)
    assert list(m.parameters()) == [] and len(m.constants()) > 0
    x = RNG.uniform(-0.6, 0.6, size=(1000, 5))
    xt = torch.as_tensor(x, dtype=torch.float32)
    t0 = time.perf_counter()
    with torch.no_grad():
        y = m(xt)
    assert time.perf_counter() - t0 < 0.2
    ref = run_onnx(path, x)
    np.testing.assert_allclose(y.double().numpy(), ref, rtol=0,
                               atol=1e-5 * max(1.0, np.abs(ref).max()))


@needs_acas
def test_every_acasxu_network_loads_with_check():
    t0 = time.perf_counter()
    for path in ACAS:
        m = load_onnx(path)  # raises if it disagrees with onnxruntime
        assert (m.n_in, m.n_out) == (5, 5)
    assert len(ACAS) == 45 and time.perf_counter() - t0 < 20


@needs_acas
def test_acasxu_float64_and_gradients_reach_only_the_input():
    m = load_onnx(ACAS[0], dtype=torch.float64)
    assert all(t.dtype == torch.float64 for t in m.constants().values())
    x = torch.zeros(3, 5, dtype=torch.float64, requires_grad=True)
    m(x).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert not any(t.requires_grad for t in m.constants().values())


# ------------------------------------------------------------------ operators

def test_gemm_transB_alpha_beta(tmp_path):
    nodes = [node("Gemm", ["x", "W1", "b1"], "h", alpha=0.7, beta=1.3, transB=1),
             node("Relu", ["h"], "r"),
             node("Gemm", ["r", "W2", "b2"], "y")]
    p = save_model(tmp_path, "gemm", nodes, ["N", 4],
                   {"W1": arr(6, 4), "b1": arr(6), "W2": arr(6, 3), "b2": arr(1, 3)})
    m = assert_agrees(p)
    assert m.file_batch is None and m.input_shape == (-1, 4)
    crown_sound(m, samples=5000)


def test_gemm_with_scalar_bias_and_batch_bias(tmp_path):
    nodes = [node("Gemm", ["x", "W1", "c"], "h", transB=1),
             node("Tanh", ["h"], "t"),
             node("Gemm", ["t", "W2"], "g"),
             node("Gemm", ["g", "W3", "t"], "y", beta=0.5)]  # C is a batch tensor
    p = save_model(tmp_path, "gemm2", nodes, [1, 4],
                   {"W1": arr(5, 4), "c": np.float32(0.3), "W2": arr(5, 5), "W3": arr(5, 5)})
    assert_agrees(p)


def test_matmul_add_sub_mul_div(tmp_path):
    nodes = [node("MatMul", ["x", "W"], "h"),
             node("Add", ["h", "b"], "h1"),
             node("Sub", ["c", "h1"], "h2"),       # constant minus tensor
             node("Mul", ["h2", "k"], "h3"),
             node("Div", ["h3", "d"], "h4"),       # by a constant
             node("Abs", ["h4"], "a"),
             node("Add", ["a", "one"], "den"),
             node("Div", ["h4", "den"], "h5"),     # by a tensor
             node("Sub", ["h5", "h1"], "h6"),      # two batch tensors
             node("Mul", ["h6", "h4"], "y")]
    p = save_model(tmp_path, "arith", nodes, ["N", 3],
                   {"W": arr(3, 4), "b": arr(4), "c": arr(1, 4), "k": arr(4),
                    "d": np.float32(2.5), "one": np.float32(1.0)})
    crown_sound(assert_agrees(p), radius=0.05, samples=5000)


@pytest.mark.parametrize("op,attrs", [("Relu", {}), ("LeakyRelu", {"alpha": 0.2}),
                                      ("LeakyRelu", {}), ("Tanh", {}), ("Sigmoid", {}),
                                      ("Softplus", {}), ("Sin", {}), ("Cos", {}), ("Exp", {}),
                                      ("Abs", {}), ("Neg", {})])
def test_unary(tmp_path, op, attrs):
    nodes = [node("MatMul", ["x", "W"], "h"), node("Add", ["h", "b"], "h1"),
             node(op, ["h1"], "y", **attrs)]
    p = save_model(tmp_path, op, nodes, ["N", 3], {"W": arr(3, 4), "b": arr(4)})
    crown_sound(assert_agrees(p), samples=2000, boxes=2)


def test_slice_steps_negative_indices_and_concat(tmp_path):
    big = np.iinfo(np.int64).max
    nodes = [node("Slice", ["x", "s1", "e1", "a1", "st1"], "p1"),     # 1:-1:2
             node("Slice", ["x", "s2", "e2", "a1", "st2"], "p2"),     # ::-3 from the end
             node("Slice", ["x", "s3", "e3"], "p3"),                  # no axes/steps
             node("Concat", ["p1", "p2", "p3", "p1"], "y", axis=-1)]
    p = save_model(tmp_path, "slice", nodes, ["N", 10],
                   {"s1": ints(1), "e1": ints(-1), "a1": ints(1), "st1": ints(2),
                    "s2": ints(-1), "e2": ints(-big - 1), "st2": ints(-3),
                    "s3": ints(0, 7), "e3": ints(big, 100)})
    m = assert_agrees(p)
    assert m.n_out == 4 + 4 + 3 + 4
    crown_sound(m, samples=5000)


def test_slice_multi_axis_3d_and_constant_inputs(tmp_path):
    nodes = [node("Constant", [], "s", value=numpy_helper.from_array(ints(1, -2), "s")),
             node("Constant", [], "e", value=numpy_helper.from_array(ints(4, -5), "e")),
             node("Constant", [], "ax", value=numpy_helper.from_array(ints(-1, 1), "ax")),
             node("Constant", [], "st", value=numpy_helper.from_array(ints(2, -1), "st")),
             node("Slice", ["x", "s", "e", "ax", "st"], "y")]
    p = save_model(tmp_path, "slice3d", nodes, ["N", 4, 6])
    m = assert_agrees(p)
    assert m.n_out == 3 * 2  # axis 1 (size 4): 2, 1, 0; axis 2 (size 6): 1, 3
    crown_sound(m, samples=5000)


def test_slice_opset9_attributes(tmp_path):
    nodes = [node("Slice", ["x"], "p", starts=[0, 1], ends=[1, 5], axes=[0, 1]),
             node("Slice", ["p"], "y", starts=[-3], ends=[10], axes=[1])]
    p = save_model(tmp_path, "slice9", nodes, [1, 6], opset=9)
    m = assert_agrees(p)
    assert m.n_out == 3


def test_gather_scalar_duplicates_negative_and_2d(tmp_path):
    nodes = [node("Gather", ["x", "i0"], "g0", axis=1),
             node("Gather", ["x", "i1"], "g1", axis=-1),
             node("Gather", ["x", "i2"], "g2", axis=1),
             node("Flatten", ["g2"], "f2"),
             node("Unsqueeze", ["g0", "ax"], "u0"),
             node("Concat", ["u0", "g1", "f2"], "y", axis=1)]
    p = save_model(tmp_path, "gather", nodes, ["N", 5],
                   {"i0": np.asarray(3, dtype=np.int64), "i1": ints(2, -1, 2, 0),
                    "i2": np.asarray([[0, 1], [4, 4]], dtype=np.int64), "ax": ints(1)})
    m = assert_agrees(p)
    assert m.n_out == 1 + 4 + 4
    crown_sound(m, samples=5000)


def test_reshape_zero_minus_one_transpose_flatten(tmp_path):
    nodes = [node("Reshape", ["x", "sh1"], "r1"),             # [0, -1, 4]: (N, 6, 4)
             node("Transpose", ["r1"], "t", perm=[0, 2, 1]),   # (N, 4, 6)
             node("Reshape", ["t", "sh2"], "r2"),             # [1, 4, 3, 2] (batch 1 in file)
             node("Reshape", ["r2", "sh3"], "r3"),            # [1, 1, 24]
             node("Flatten", ["r3"], "f", axis=2),             # (N, 24): dims before axis 2 are N, 1
             node("Tanh", ["f"], "y")]
    p = save_model(tmp_path, "reshape", nodes, [1, 2, 3, 4],
                   {"sh1": ints(0, -1, 4), "sh2": ints(1, 4, 3, 2), "sh3": ints(1, 1, 24)}, old_style=True)
    m = assert_agrees(p)
    assert m.input_shape == (-1, 2, 3, 4) and m.n_in == 24 and m.n_out == 24
    crown_sound(m, samples=5000)


def test_squeeze_unsqueeze_attribute_and_input_forms(tmp_path):
    for opset in (11, 13):
        if opset == 11:
            nodes = [node("Squeeze", ["x"], "s", axes=[1]),
                     node("Unsqueeze", ["s"], "u", axes=[2, -1]),
                     node("Squeeze", ["u"], "y")]
            inits = {}
        else:
            nodes = [node("Squeeze", ["x", "a1"], "s"),
                     node("Unsqueeze", ["s", "a2"], "u"),
                     node("Squeeze", ["u"], "y")]
            inits = {"a1": ints(1), "a2": ints(2, -1)}
        # batch 1 in the file: onnxruntime's Squeeze without axes then drops it too
        p = save_model(tmp_path, f"squeeze{opset}", nodes, [1, 1, 5], inits, opset=opset)
        m = assert_agrees(p)
        assert m.n_out == 5


def test_clip_min_max(tmp_path):
    nodes = [node("Clip", ["x", "lo", "hi"], "c1"),
             node("Clip", ["x", "lo"], "c2"),
             node("Clip", ["x", "", "hi"], "c3"),
             node("Min", ["x", "v", "c2"], "m1"),
             node("Max", ["x", "half"], "m2"),
             node("Max", ["c3"], "m3"),
             node("Concat", ["c1", "c2", "c3", "m1", "m2", "m3"], "y", axis=1)]
    p = save_model(tmp_path, "clip", nodes, ["N", 4],
                   {"lo": np.float32(-0.5), "hi": np.float32(0.8), "v": arr(4),
                    "half": np.float32(0.25)})
    crown_sound(assert_agrees(p, scale=1.5), radius=0.3, samples=5000)
    nodes = [node("Clip", ["x"], "c", min=-0.3, max=0.4), node("Clip", ["c"], "y", min=0.0)]
    p = save_model(tmp_path, "clip9", nodes, ["N", 4], opset=9)
    assert_agrees(p, scale=1.0)


def test_reduce_sum_mean(tmp_path):
    nodes = [node("ReduceSum", ["x", "ax"], "s", keepdims=0),      # (N, 3)
             node("ReduceMean", ["x"], "m", axes=[1, -1], keepdims=1),  # (N, 1, 1)
             node("Flatten", ["m"], "mf"),
             node("Concat", ["s", "mf"], "y", axis=1)]
    p = save_model(tmp_path, "reduce", nodes, ["N", 3, 4], {"ax": ints(2)}, opset=17)
    m = assert_agrees(p)
    assert m.n_out == 4
    crown_sound(m, samples=5000)


def test_cast_identity_constant_and_constant_concat(tmp_path):
    nodes = [node("Constant", [], "k", value_floats=[0.5, -2.0, 3.0]),
             node("Cast", ["x"], "xc", to=TensorProto.FLOAT),
             node("Identity", ["xc"], "xi"),
             node("Mul", ["xi", "k"], "h"),
             node("Concat", ["h", "cst"], "y", axis=1)]
    p = save_model(tmp_path, "cast", nodes, [1, 3], {"cst": arr(1, 2)})
    m = assert_agrees(p)
    assert m.n_out == 5
    crown_sound(m, samples=5000)


def test_shape_gather_concat_reshape_chain(tmp_path):
    # What torch.onnx.export writes for x.view(x.size(0), -1).
    nodes = [node("Shape", ["x"], "sh"),
             node("Gather", ["sh", "zero"], "n", axis=0),
             node("Unsqueeze", ["n", "ax0"], "n1"),
             node("Concat", ["n1", "minus1"], "target", axis=0),
             node("Reshape", ["x", "target"], "y")]
    p = save_model(tmp_path, "shapechain", nodes, ["N", 2, 3],
                   {"zero": np.asarray(0, dtype=np.int64), "ax0": ints(0), "minus1": ints(-1)})
    m = assert_agrees(p)
    assert m.n_out == 6
    crown_sound(m, samples=5000)


def test_batched_matmul_forms(tmp_path):
    nodes = [node("Reshape", ["x", "sh"], "r"),              # (N, 3, 4)
             node("MatMul", ["C", "r"], "cr"),                 # const @ batch: (N, 2, 4)
             node("MatMul", ["r", "W"], "rw"),                 # batch @ const: (N, 3, 5)
             node("Transpose", ["rw"], "rwt", perm=[0, 2, 1]),  # (N, 5, 3)
             node("MatMul", ["rwt", "r"], "rr"),               # batch @ batch: (N, 5, 4)
             node("Flatten", ["cr"], "f1"), node("Flatten", ["rr"], "f2"),
             node("Concat", ["f1", "f2"], "y", axis=1)]
    p = save_model(tmp_path, "bmm", nodes, ["N", 12], {"sh": ints(0, 3, 4), "C": arr(2, 3),
                                                       "W": arr(4, 5)})
    m = assert_agrees(p)
    assert m.n_out == 8 + 20
    crown_sound(m, samples=5000)


def test_reduce_attribute_form_and_double_input(tmp_path):
    nodes = [node("ReduceSum", ["x"], "s", axes=[-1], keepdims=1), node("Mul", ["s", "k"], "y")]
    p = save_model(tmp_path, "rsum11", nodes, ["N", 2, 3], {"k": np.float32(3.0)}, opset=11)
    assert assert_agrees(p).n_out == 2
    nodes = [node("Relu", ["x"], "r"), node("Mul", ["r", "k"], "y")]
    p = save_model(tmp_path, "dbl", nodes, ["N", 3], {"k": np.arange(3.0)},
                   in_type=TensorProto.DOUBLE, check=False)
    assert assert_agrees(p).n_out == 3


def test_sum_pow_dropout_batchnorm(tmp_path):
    nodes = [node("Reshape", ["x", "sh"], "r"),                       # (N, 2, 3)
             node("BatchNormalization", ["r", "sc", "bb", "mu", "var"], "bn", epsilon=1e-3),
             node("Dropout", ["bn"], "d"),
             node("Flatten", ["d"], "f"),
             node("Pow", ["f", "two"], "sq"),
             node("Pow", ["f", "three"], "cu"),
             node("Sum", ["f", "sq", "cu", "k"], "y")]
    p = save_model(tmp_path, "ext", nodes, ["N", 6],
                   {"sh": ints(0, 2, 3), "sc": arr(2), "bb": arr(2), "mu": arr(2),
                    "var": np.abs(arr(2)) + 0.1, "two": np.float32(2.0),
                    "three": np.float32(3.0), "k": arr(6)})
    m = assert_agrees(p, scale=1.0)
    crown_sound(m, radius=0.05, samples=5000)


def test_constant_of_batch_shape_and_where(tmp_path):
    val = numpy_helper.from_array(np.asarray([0.75], dtype=np.float32), "v")
    nodes = [node("Shape", ["x"], "sh"),
             node("ConstantOfShape", ["sh"], "filled", value=val),     # (N, 3) of 0.75
             node("Mul", ["filled", "k"], "fk"),
             node("Equal", ["sh", "minus1"], "eq"),                    # [False, False]
             node("Where", ["eq", "minus1", "sh"], "sh2"),             # = sh
             node("Reshape", ["x", "sh2"], "xr"),
             node("Where", ["cond", "xr", "fk"], "w"),                 # batch tensors
             node("Where", ["cond", "k", "xr"], "w2"),                 # constant and batch
             node("Concat", ["w", "w2", "filled"], "y", axis=1)]
    p = save_model(tmp_path, "cos", nodes, ["N", 3],
                   {"k": arr(3), "minus1": ints(-1), "cond": np.asarray([True, False, True])})
    m = assert_agrees(p)
    assert m.n_out == 9
    crown_sound(m, samples=5000)


# ------------------------------------------------------------------ CROWN through auto_LiRPA

@needs_acas
@pytest.mark.parametrize("k", [0, 30])
def test_acasxu_crown_bounds_are_sound(k):
    m = load_onnx(ACAS[k % len(ACAS)])
    crown_sound(m, radius=0.02, methods=("crown", "crown+ibp"))


def _mixed_graph(tmp_path, opset=17):
    """Gemm, Softplus, Slice (step 2, negative step), Gather (duplicates), Concat with a
    constant, Reshape with 0/-1, Sin, Clip/Min/Max, Div by a negative constant, ReduceSum."""
    big = np.iinfo(np.int64).max
    nodes = [node("Gemm", ["x", "W1", "b1"], "h", transB=1),
             node("Softplus", ["h"], "sp"),
             node("Slice", ["sp", "s1", "e1", "a1", "st1"], "p1"),      # 0::2 -> 4
             node("Slice", ["h", "s2", "e2", "a1", "st2"], "p2"),       # ::-1 -> 8
             node("Gather", ["p2", "gi"], "g", axis=1),                 # [1, 1, 6, -1]
             node("Sin", ["g"], "sn"),
             node("Concat", ["p1", "sn", "cst"], "cat", axis=1),        # 4 + 4 + 2 = 10
             node("Reshape", ["cat", "shp"], "r"),                      # (N, 2, 5)
             node("ReduceSum", ["r", "ax1"], "rs", keepdims=0),         # (N, 5)
             node("Clip", ["rs", "lo", "hi"], "cl"),
             node("Min", ["rs", "v"], "mn"),
             node("Max", ["cl", "mn"], "mx"),
             node("Div", ["mx", "negd"], "dv"),
             node("Sub", ["cl", "dv"], "sb"),
             node("Concat", ["sb", "mn"], "y", axis=1)]
    inits = {"W1": arr(8, 3), "b1": arr(8), "s1": ints(0), "e1": ints(big), "a1": ints(1),
             "st1": ints(2), "s2": ints(-1), "e2": ints(-big - 1), "st2": ints(-1),
             "gi": ints(1, 1, 6, -1), "cst": arr(1, 2), "shp": ints(0, 2, -1), "ax1": ints(1),
             "lo": np.float32(-0.5), "hi": np.float32(1.5), "v": arr(5),
             "negd": np.float32(-1.7)}
    # A fixed batch of 1: ONNX Concat does not broadcast the (1, 2) constant over a batch.
    return save_model(tmp_path, "mixed", nodes, [1, 3], inits, opset=opset)


def test_mixed_graph_agrees_and_crown_is_sound(tmp_path):
    m = assert_agrees(_mixed_graph(tmp_path))
    assert m.n_out == 10
    crown_sound(m, radius=0.1, methods=("crown", "crown+ibp"))


def test_activation_graph_crown_is_sound(tmp_path):
    nodes = [node("MatMul", ["x", "W1"], "h"), node("Add", ["h", "b1"], "h1"),
             node("Tanh", ["h1"], "t"), node("Sigmoid", ["h1"], "s"),
             node("LeakyRelu", ["h1"], "l", alpha=0.1), node("Abs", ["h1"], "a"),
             node("Cos", ["h1"], "c"), node("Relu", ["h1"], "rl"), node("Neg", ["rl"], "ng"),
             node("Concat", ["t", "s", "l", "a", "c", "ng"], "cat", axis=1),
             node("MatMul", ["cat", "W2"], "y")]
    p = save_model(tmp_path, "acts", nodes, ["N", 2], {"W1": arr(2, 4), "b1": arr(4),
                                                       "W2": arr(24, 3)})
    m = assert_agrees(p)
    crown_sound(m, radius=0.05)


def test_reshape_transpose_graph_crown_is_sound(tmp_path):
    nodes = [node("Reshape", ["x", "sh1"], "r1"),             # (N, 2, 3)
             node("Transpose", ["r1"], "t", perm=[0, 2, 1]),   # (N, 3, 2)
             node("MatMul", ["t", "W"], "mm"),                 # (N, 3, 4)
             node("Relu", ["mm"], "rl"),
             node("ReduceMean", ["rl"], "y", axes=[1], keepdims=0)]
    p = save_model(tmp_path, "rt", nodes, [1, 6], {"sh1": ints(1, 2, 3), "W": arr(2, 4)})
    m = assert_agrees(p)
    crown_sound(m, radius=0.1)
