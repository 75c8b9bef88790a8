"""Patch T: the tangent tables of S-shaped activations are computed once per key.

They must equal a fresh computation exactly (soundness rests on them), and a second
BoundedModule must not recompute them (the reason for the patch: without it, building
one small tanh/sigmoid module in float64 took over a minute on a loaded machine).
"""
import pytest
import torch

from corwa_crown.verify import lirpa_adapter as la


def _mlp(act2):
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 8),
                               act2(), torch.nn.Linear(8, 1))


def _s_nodes(bounder):
    from auto_LiRPA.operators.activation import BoundTanh
    return [n for n in bounder.lirpa._modules.values() if isinstance(n, BoundTanh)]


def test_second_build_reuses_tables(monkeypatch):
    la.CrownBounder(_mlp(torch.nn.Sigmoid), 3)  # fills the cache (if not filled already)
    from auto_LiRPA.operators.activation import BoundSigmoid, BoundTanh
    calls = {"n": 0}

    def counting(orig):
        def f(self, x):
            calls["n"] += 1
            return orig(self, x)
        return f

    monkeypatch.setattr(BoundTanh, "dtanh", counting(BoundTanh.dtanh))
    monkeypatch.setattr(BoundSigmoid, "dsigmoid", counting(BoundSigmoid.dsigmoid))
    la.CrownBounder(_mlp(torch.nn.Sigmoid), 3)
    assert calls["n"] == 0, "tangent tables were recomputed"


@pytest.mark.parametrize("act2,dtype", [(torch.nn.Sigmoid, torch.float32), (torch.nn.Tanh, torch.float64)])
def test_cached_tables_equal_fresh_ones(act2, dtype):
    from auto_LiRPA.operators.activation import BoundTanh
    fresh_fn = BoundTanh._corwa_uncached_precompute
    b = la.CrownBounder(_mlp(act2), 3, dtype=dtype)
    nodes = _s_nodes(b)
    assert len(nodes) == 2
    for node in nodes:
        cached = (node.d_lower.clone(), node.d_upper.clone())
        prev = torch.get_default_dtype()
        torch.set_default_dtype(dtype)  # the bounder builds its tables under its dtype
        try:
            name, func, dfunc = (("sigmoid", torch.sigmoid, node.dsigmoid) if hasattr(node, "dsigmoid")
                                 else ("tanh", torch.tanh, node.dtanh))
            fresh_fn(node, name, func, dfunc)
        finally:
            torch.set_default_dtype(prev)
        assert node.d_lower.dtype == dtype
        assert torch.equal(node.d_lower, cached[0]) and torch.equal(node.d_upper, cached[1])


def test_fast_setattr_names_are_never_parameters_buffers_or_modules():
    """Patch V writes these attributes straight to the node's __dict__; that is only the
    same as nn.Module.__setattr__ if no node ever registers them as anything else."""
    from auto_LiRPA.operators.base import Bound
    assert getattr(Bound, "_corwa_fast_setattr", False)
    b = la.CrownBounder(_mlp(torch.nn.Tanh), 3, dtype=torch.float64)
    lo = torch.zeros(4, 3, dtype=torch.float64)
    b.bound(lo, lo + 0.5, need_A=True)
    for node in b.lirpa._modules.values():
        for d in (node._parameters, node._buffers, node._modules):
            assert not (set(d) & la._FAST_ATTRS), (node.name, set(d) & la._FAST_ATTRS)


def test_fast_setattr_gives_the_same_bounds_as_without_it():
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path
    code = ("import json, torch\n"
            "from corwa_crown.verify import lirpa_adapter as la\n"
            "torch.manual_seed(0)\n"
            "m = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 8),"
            " torch.nn.ReLU(), torch.nn.Linear(8, 1))\n"
            "g = torch.Generator().manual_seed(1)\n"
            "lo = torch.rand(16, 3, generator=g, dtype=torch.float64)\n"
            "r = la.CrownBounder(m, 3, dtype=torch.float64).bound(lo, lo + 0.3, need_A=True)\n"
            "print('RESULT' + json.dumps([r.lower.tolist(), r.A.tolist(), sorted(la.applied_patches())]))\n")
    root = Path(__file__).resolve().parents[3]
    out = {}
    for skip in ("", "V"):
        env = dict(os.environ, CORWA_LIRPA_SKIP_PATCHES=skip, OMP_NUM_THREADS="1",
                   PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        p = subprocess.run([sys.executable, "-W", "ignore", "-c", code], cwd=root, env=env,
                           capture_output=True, text=True, timeout=300)
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT")]
        assert line, p.stderr[-500:]
        out[skip] = json.loads(line[-1][len("RESULT"):])
    assert "V" in out[""][2] and "V" not in out["V"][2]
    assert out[""][:2] == out["V"][:2]
