"""Instances that cannot finish quickly, one per phase of a verification run, for
the deadline tests: each is built so that one phase alone takes far longer than
the timeout under test, and the run must still return on time."""
from pathlib import Path

import numpy as np
import torch

from corwa_crown import Spec, export_onnx, write_vnnlib
from corwa_crown.verify.attack import pgd_minimize


def _mlp(n_in, widths, act, seed, out_bias=0.0):
    g = torch.Generator().manual_seed(seed)
    layers, d = [], n_in
    for w in widths:
        lin = torch.nn.Linear(d, w)
        with torch.no_grad():
            lin.weight.copy_(torch.randn(w, d, generator=g) / d ** 0.5)
            lin.bias.copy_(0.1 * torch.randn(w, generator=g))
        layers += [lin, act()]
        d = w
    out = torch.nn.Linear(d, 1)
    with torch.no_grad():
        out.weight.copy_(torch.randn(1, d, generator=g) / d ** 0.5)
        out.bias.fill_(out_bias)
    return torch.nn.Sequential(*layers, out)


def slow_falsification(n_in=4, width=2048):
    """Two ReLU layers of 2048: the 131,072 probe samples alone take > 10 s on one core;
    the output is shifted far above 0, so nothing is found that would end the phase."""
    return _mlp(n_in, [width, width], torch.nn.ReLU, 3, out_bias=1e3), n_in


def slow_bab(n_in=8, width=64, margin=0.01):
    """tanh 8-64-64-1 whose minimum found by PGD (512 restarts) is ``margin``: the attack
    finds nothing and CROWN branch-and-bound certifies ~12% of the box in 20 s."""
    net = _mlp(n_in, [width, width], torch.nn.Tanh, 3)
    lo = -torch.ones(1, n_in)
    hi = torch.ones(1, n_in)
    _, fm = pgd_minimize(lambda z: net(z)[:, 0], lo, hi, steps=200, restarts=512)
    with torch.no_grad():
        net[-1].bias += float(margin - float(fm))
    return net, n_in


def write_deep_onnx(path: Path, n_in=4, depth=3000, width=32, seed=3) -> int:
    """MatMul-Add-Relu x depth, written with onnx.helper (torch's exporter needs ~30 s
    for 3000 layers).  Building the auto_LiRPA bounder of 3000 layers takes ~40 s on
    one core: a load phase that cannot finish in 10 s."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    rng = np.random.default_rng(seed)
    inits, nodes, prev, d = [], [], "X", n_in
    for i in range(depth):
        w = (rng.standard_normal((d, width)) / d ** 0.5).astype(np.float32)
        b = (0.1 * rng.standard_normal(width)).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"W{i}"), numpy_helper.from_array(b, f"B{i}")]
        nodes += [helper.make_node("MatMul", [prev, f"W{i}"], [f"m{i}"]),
                  helper.make_node("Add", [f"m{i}", f"B{i}"], [f"a{i}"]),
                  helper.make_node("Relu", [f"a{i}"], [f"h{i}"])]
        prev, d = f"h{i}", width
    inits += [numpy_helper.from_array(np.ones((d, 1), np.float32) / d, "Wo"),
              numpy_helper.from_array(np.full(1, 1e3, np.float32), "Bo")]
    nodes += [helper.make_node("MatMul", [prev, "Wo"], ["mo"]),
              helper.make_node("Add", ["mo", "Bo"], ["Y"])]
    g = helper.make_graph(nodes, "deep", [helper.make_tensor_value_info("X", TensorProto.FLOAT, [None, n_in])],
                          [helper.make_tensor_value_info("Y", TensorProto.FLOAT, [None, 1])],
                          initializer=inits)
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return n_in


KINDS = {"falsification": slow_falsification, "branch-and-bound": slow_bab}


def write_instance(kind: str, folder: Path, **kw) -> tuple:
    """Write ``folder/<kind>.onnx`` and ``.vnnlib`` (all outputs >= 0 on [-1, 1]^n).

    kind: "load", "falsification" or "branch-and-bound" (the phase that cannot finish).
    """
    stem = kind.replace("-", "_")
    onnx_path, spec_path = Path(folder) / f"{stem}.onnx", Path(folder) / f"{stem}.vnnlib"
    if kind == "load":
        n_in = write_deep_onnx(onnx_path, **kw)
    else:
        net, n_in = KINDS[kind](**kw)
        export_onnx(net.eval(), n_in, onnx_path)
    write_vnnlib(Spec.all_nonnegative(-np.ones(n_in), np.ones(n_in), 1), spec_path)
    return onnx_path, spec_path
