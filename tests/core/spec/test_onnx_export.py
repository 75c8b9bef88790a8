"""export_onnx: torch module -> ONNX -> onnxruntime and back through load_onnx."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from corwa_crown.spec.onnx_export import export_onnx
from corwa_crown.spec.onnx_load import OnnxError, load_onnx
from corwa_crown.spec.ort import run_onnx


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


class Mixed(torch.nn.Module):
    """tanh / relu / softplus, slicing, list indexing, cat, clamp, min, a batch reshape."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.l1 = torch.nn.Linear(4, 8)
        self.l2 = torch.nn.Linear(9, 2)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g))

    def forward(self, x):
        h = torch.tanh(self.l1(x))
        z = torch.cat([torch.relu(h[:, :3]), torch.nn.functional.softplus(h[:, 3:]),
                       x[:, 1:3]], 1)                               # (N, 10)
        z = z.reshape(z.shape[0], 2, 5).sum(1)                       # Shape/Gather chain
        z = torch.cat([z, torch.clamp(x[:, :1], -0.3, 0.4),
                       torch.minimum(x[:, 2:3], x[:, 3:4])], 1)      # (N, 7)
        return self.l2(torch.cat([z, z[:, [0, 0]]], 1))


def _io(path):
    g = onnx.load(str(path)).graph
    assert [i.name for i in g.input] == ["X"] and [o.name for o in g.output] == ["Y"]
    return g.input[0].type.tensor_type.shape.dim, g.output[0].type.tensor_type.shape.dim


def test_round_trip(tmp_path):
    m = Mixed().eval()
    path = tmp_path / "mixed.onnx"
    export_onnx(m, 4, path)
    din, dout = _io(path)
    assert din[0].dim_param and din[1].dim_value == 4
    assert dout[0].dim_param and dout[1].dim_value == 2
    assert not list(tmp_path.glob("*.data"))  # weights inside the file
    x = np.random.default_rng(0).uniform(-2, 2, size=(500, 4))
    with torch.no_grad():
        ref = m(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    got = run_onnx(path, x)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * max(1.0, np.abs(ref).max()))
    back = load_onnx(path)
    assert (back.n_in, back.n_out, back.input_name, back.output_name) == (4, 2, "X", "Y")
    with torch.no_grad():
        y = back(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-5 * max(1.0, np.abs(ref).max()))


class Broadcasts(torch.nn.Module):
    """expand / repeat / stack: exported as Expand, Tile, ConstantOfShape, Equal, Where."""

    def __init__(self):
        super().__init__()
        self.c = torch.nn.Parameter(torch.randn(1, 2, generator=torch.Generator().manual_seed(4)))
        self.lin = torch.nn.Linear(4, 3)

    def forward(self, x):
        e = torch.tanh(x.unsqueeze(1).expand(-1, 3, -1) * torch.arange(3.0).view(1, 3, 1))
        f = self.c.expand(x.shape[0], -1)
        g = x[:, None, :2].repeat(1, 2, 1)
        h = torch.stack([torch.relu(x[:, 0]), x[:, 1]], 1)
        return torch.cat([self.lin(e).flatten(1), f, g.flatten(1), h], 1)


def test_round_trip_of_broadcasting_ops(tmp_path):
    from corwa_crown.verify.lirpa_adapter import CrownBounder

    m = Broadcasts()
    path = tmp_path / "bc.onnx"
    export_onnx(m, 4, path)
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert {"Expand", "Tile", "Where", "ConstantOfShape"} <= ops
    back = load_onnx(path)
    x = torch.rand(50, 4) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(back(x), m(x), rtol=0, atol=1e-5)
    lo, hi = x[:3] - 0.05, x[:3] + 0.05
    lb = CrownBounder(back, 4).bound(lo, hi).lower
    pts = lo[:, None] + (hi - lo)[:, None] * torch.rand(3, 20000, 4)
    with torch.no_grad():
        ymin = back(pts.reshape(-1, 4)).reshape(3, 20000, -1).min(1).values
    assert torch.all(torch.isfinite(lb)) and torch.all(lb <= ymin + 1e-5 * (1 + ymin.abs()))


def test_float64_module_and_rank1_output(tmp_path):
    class Sum(torch.nn.Module):
        def forward(self, x):
            return torch.sin(x).sum(1) - x[:, 0] * 0.5   # (N,)

    path = tmp_path / "sum.onnx"
    export_onnx(Sum().double(), 3, path)
    _, dout = _io(path)
    assert len(dout) == 2 and dout[1].dim_value == 1
    x = np.random.default_rng(1).uniform(-1, 1, size=(20, 3))
    ref = np.sin(x).sum(1, keepdims=True) - 0.5 * x[:, :1]
    np.testing.assert_allclose(run_onnx(path, x), ref, atol=1e-6)
    np.testing.assert_allclose(load_onnx(path, dtype=torch.float64)(torch.as_tensor(x))
                               .detach().numpy(), ref, atol=1e-6)


def test_export_check_detects_trace_mismatch(tmp_path):
    class Branchy(torch.nn.Module):
        def forward(self, x):
            # Data-dependent Python control flow: the trace keeps one branch only.
            if float(x.sum()) > 0:
                return x * 2.0
            return -x

    with pytest.raises(OnnxError, match=r"branchy.onnx: onnxruntime differs from the torch"):
        export_onnx(Branchy(), 3, tmp_path / "branchy.onnx")


def test_export_bad_arguments(tmp_path):
    with pytest.raises(OnnxError, match="n_in must be a positive int"):
        export_onnx(torch.nn.Identity(), 0, tmp_path / "a.onnx")

    class Scalar(torch.nn.Module):
        def forward(self, x):
            return x.sum()

    with pytest.raises(OnnxError, match="does not start with the batch dimension"):
        export_onnx(Scalar(), 2, tmp_path / "b.onnx")
    with pytest.raises(OnnxError, match=r"c.onnx: the module fails on a \(2, 3\) input"):
        export_onnx(torch.nn.Linear(4, 1), 3, tmp_path / "c.onnx")


def test_round_trip_module_bounds_soundly_with_crown(tmp_path):
    from corwa_crown.verify.lirpa_adapter import CrownBounder

    path = tmp_path / "mixed.onnx"
    export_onnx(Mixed(), 4, path)
    back = load_onnx(path)
    gen = torch.Generator().manual_seed(5)
    for dt in (torch.float32, torch.float64):
        m = back.to(dt)
        c = (torch.rand(3, 4, generator=gen, dtype=torch.float64) * 2 - 1).to(dt)
        lo, hi = c - 0.05, c + 0.05
        lb = CrownBounder(m, 4, dtype=dt).bound(lo, hi).lower
        pts = lo[:, None] + (hi - lo)[:, None] * torch.rand(3, 20000, 4, generator=gen,
                                                            dtype=torch.float64).to(dt)
        with torch.no_grad():
            ymin = m(pts.reshape(-1, 4)).reshape(3, 20000, -1).min(1).values
        slack = (1e-5 if dt == torch.float32 else 1e-10) * (1 + ymin.abs())
        assert torch.all(torch.isfinite(lb)) and torch.all(lb <= ymin + slack)


def test_run_onnx_session_cache_and_errors(tmp_path):
    import onnxruntime as ort

    path = tmp_path / "lin.onnx"
    export_onnx(torch.nn.Linear(3, 2), 3, path)
    x = np.random.default_rng(2).uniform(-1, 1, size=(7, 3))
    y1 = run_onnx(path, x)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    np.testing.assert_array_equal(run_onnx(sess, x), y1)
    # Rewriting the file at the same path must not reuse the cached session.
    export_onnx(torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Tanh()), 3, path)
    y2 = run_onnx(path, x)
    assert np.abs(y2 - y1).max() > 1e-3 and np.all(np.abs(y2) <= 1)
    with pytest.raises(OnnxError, match=r"lin.onnx: expected x of shape \(N, 3\)"):
        run_onnx(path, x[:, :2])
    with pytest.raises(OnnxError, match=r"missing.onnx: cannot read file"):
        run_onnx(tmp_path / "missing.onnx", x)
