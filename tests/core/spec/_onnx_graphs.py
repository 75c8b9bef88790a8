"""Shared helpers for the ONNX import tests: graphs built with onnx.helper, agreement
with onnxruntime, and CROWN soundness against dense sampling."""
from __future__ import annotations

import copy

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from corwa_crown.spec.onnx_load import OnnxModule, load_onnx
from corwa_crown.spec.ort import run_onnx

RNG = np.random.default_rng(7)


def arr(*shape, scale=1.0):
    return (RNG.standard_normal(shape) * scale).astype(np.float32)


def ints(*v):
    return np.asarray(v, dtype=np.int64)


def save_model(tmp_path, name, nodes, in_shape, inits=None, opset=17, old_style=False,
               extra_inputs=(), outputs=("y",), in_type=TensorProto.FLOAT, check=True):
    """Write a one-input graph; inits maps initializer name -> array."""
    inits = inits or {}
    inp = [helper.make_tensor_value_info("x", in_type, in_shape), *extra_inputs]
    protos = [numpy_helper.from_array(np.asarray(v), name=k) for k, v in inits.items()]
    if old_style:  # initializers listed among the graph inputs, as in ACAS Xu
        inp += [helper.make_tensor_value_info(k, helper.np_dtype_to_tensor_dtype(
            np.asarray(v).dtype), list(np.asarray(v).shape)) for k, v in inits.items()]
    outs = [helper.make_tensor_value_info(o, in_type, None) for o in outputs]
    graph = helper.make_graph(nodes, name, inp, outs, initializer=protos)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    if check:  # also fills in the output shapes, which the checker requires
        model = onnx.shape_inference.infer_shapes(model, strict_mode=True)
        onnx.checker.check_model(model)
    path = tmp_path / f"{name}.onnx"
    onnx.save(model, str(path))
    return path


def assert_agrees(path, scale=2.0, n=300, **load_kw) -> OnnxModule:
    m = load_onnx(path, **load_kw)
    x = RNG.uniform(-scale, scale, size=(n, m.n_in))
    ref = run_onnx(path, x)
    assert ref.shape == (n, m.n_out)
    assert np.ptp(ref, axis=0).max() > 0, "test graph should depend on its input"
    for dt in (torch.float32, torch.float64):
        with torch.no_grad():
            y = copy.deepcopy(m).to(dt)(torch.as_tensor(x, dtype=dt))
        assert y.dtype == dt and y.shape == (n, m.n_out)
        tol = 1e-5 * max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(y.double().numpy(), ref, rtol=0, atol=tol)
    return m


def node(op, ins, outs, name=None, **attrs):
    return helper.make_node(op, ins, [outs] if isinstance(outs, str) else outs,
                            name=name or f"{op}_{outs}", **attrs)


def crown_sound(m: OnnxModule, boxes=4, radius=0.1, samples=20000, seed=0, methods=("crown",)):
    """CROWN lower bounds (float32 and float64) never exceed the minimum over samples."""
    from corwa_crown.verify.lirpa_adapter import CrownBounder

    gen = torch.Generator().manual_seed(seed)
    for dt in (torch.float32, torch.float64):
        md = copy.deepcopy(m).to(dt)
        cb = CrownBounder(md, m.n_in, dtype=dt)
        c = (torch.rand(boxes, m.n_in, generator=gen, dtype=torch.float64) * 2 - 1).to(dt)
        lo, hi = c - radius, c + radius
        u = torch.rand(boxes, samples, m.n_in, generator=gen, dtype=torch.float64).to(dt)
        corners = torch.stack([lo, hi], 1)  # two opposite corners and the centre
        pts = torch.cat([lo[:, None] + (hi - lo)[:, None] * u, corners, c[:, None]], 1)
        with torch.no_grad():
            y = md(pts.reshape(-1, m.n_in)).reshape(boxes, pts.shape[1], -1)
        ymin = y.min(1).values
        for method in methods:
            lb = cb.bound(lo, hi, method=method).lower
            assert lb.shape == ymin.shape and torch.all(torch.isfinite(lb))
            slack = 1e-5 * (1 + ymin.abs()) if dt == torch.float32 else 1e-10 * (1 + ymin.abs())
            excess = (lb - ymin - slack).max().item()
            assert excess <= 0, f"{dt} {method}: bound above sampled minimum by {excess}"
            assert (ymin - lb).max().item() < 1e3  # not vacuous
