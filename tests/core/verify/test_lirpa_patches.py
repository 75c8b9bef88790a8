"""Each auto_LiRPA 0.3 patch in corwa_crown/verify/lirpa_adapter.py is needed and works.

For every patch id P there is a scenario function ``scenario_P``.  The patched side runs the
scenario in this process (all patches on) and checks its result; the unpatched side runs the
same scenario in a fresh interpreter with CORWA_LIRPA_SKIP_PATCHES=P and checks that it fails
(import error, crash, exception) or gives an unsound bound.  So each test can fail: if a patch
did nothing, its unpatched run would succeed.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[3]
HERE = Path(__file__).resolve()


def _box(n: int, lo: float, hi: float, dtype=torch.float32):
    return torch.full((1, n), lo, dtype=dtype), torch.full((1, n), hi, dtype=dtype)


def _sampled_min(model, lo, hi, n: int = 20000) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    xs = lo + torch.rand((n, lo.shape[1]), generator=g, dtype=lo.dtype) * (hi - lo)
    with torch.no_grad():
        return model(xs).min(0).values


# --------------------------------------------------------------- scenarios (run in either mode)
class _Mixed(torch.nn.Module):
    """Constants, slicing, relu(a - b), matmul with a buffer: exercises A-F."""

    def __init__(self):
        super().__init__()
        g = torch.Generator().manual_seed(1)
        self.l = torch.nn.Linear(3, 4)
        self.register_buffer("W", torch.randn(4, 2, generator=g))

    def forward(self, x):
        h = self.l(x)
        return torch.relu(h[:, :2] - h[:, 2:]) + (h @ self.W) * 0.5 + torch.tensor([1.0, 2.0])


def scenario_mixed() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    m = _Mixed()
    lo, hi = _box(3, -1.0, 1.0)
    b = CrownBounder(m, 3)
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


def scenario_D() -> dict:
    # torch._six.string_classes is used only by BoundedModule.register_parameter.
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    b = CrownBounder(torch.nn.Sequential(torch.nn.Linear(2, 2)), 2)
    b.lirpa.register_parameter("extra", torch.nn.Parameter(torch.zeros(1)))
    return {"sound": True}


class _Div(torch.nn.Module):
    def forward(self, x):  # numerator can be negative; denominator in (2, 3)
        return x[:, :1] / (2.0 + torch.sigmoid(x[:, 1:2]))


def scenario_I() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    lo, hi = _box(2, -1.0, 1.0)
    b = CrownBounder(_Div(), 2)
    lb = b.bound(lo, hi, method="ibp").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-6)), "lb": lb.tolist(), "true": true.tolist()}


class _Rec(torch.nn.Module):
    def forward(self, x):
        return torch.reciprocal(x[:, :1]) + x[:, 1:2]


def scenario_J() -> dict:
    # Denominator in [-2, -0.5]: 1/y is concave there; 0.3's tangent "lower" line is above it.
    from corwa_crown.verify.lirpa_adapter import CrownBounder, LirpaUnsupported
    lo, hi = _box(2, -2.0, -0.5)
    # intersect_ibp=False: 0.3's IBP rule only asserts (gone under python -O); test CROWN's.
    b = CrownBounder(_Rec(), 2, intersect_ibp=False)
    try:
        lb = b.bound(lo, hi, method="crown").lower[0]
    except LirpaUnsupported:
        return {"sound": True, "refused": True}
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-6)), "refused": False, "lb": lb.tolist(),
            "true": true.tolist()}


class _Softplus(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(2, 3)

    def forward(self, x):
        return torch.nn.functional.softplus(self.l(x))


def scenario_L() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(2, -2.0, 2.0)
    b = CrownBounder(_Softplus(), 2)
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


def scenario_G() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    lo, hi = _box(2, -1.0, 1.0)
    b = CrownBounder(_Div(), 2)  # no parameters at all
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


class _SinProd(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(2, 3)

    def forward(self, x):
        h = self.l(x)
        return torch.sin(h) * h  # nothing alpha-CROWN can optimise


def scenario_H() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(2, -1.0, 1.0)
    b = CrownBounder(_SinProd(), 2)
    lb = b.bound(lo, hi, method="alpha-crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


class _Gather(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(3, 4)

    def forward(self, x):
        return self.l(x)[:, [1, 1, 3]]  # repeated index


def scenario_N() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(3, -1.0, 1.0)
    b = CrownBounder(_Gather(), 3)
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist(), "true": true.tolist()}


class _MatMulLast(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(3, 4)
        self.register_buffer("W", torch.randn(4, 2, generator=torch.Generator().manual_seed(3)))

    def forward(self, x):
        return torch.relu(self.l(x)) @ self.W


def scenario_O() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(3, -1.0, 1.0)
    b = CrownBounder(_MatMulLast(), 3)
    C = torch.tensor([[1.0, -1.0]])
    lb = b.bound(lo, hi, C=C, method="ibp").lower[0]
    true = _sampled_min(lambda z: b.model(z) @ C.T, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


class _Pow(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(2, 3)

    def forward(self, x):
        return self.l(x) ** 2


def scenario_K() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(2, -1.0, 1.0)
    b = CrownBounder(_Pow(), 2)
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


class _Sqrt(torch.nn.Module):
    def forward(self, x):
        return -torch.sqrt(x[:, :1])  # needs sqrt's upper line


def scenario_P() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    lo, hi = _box(1, 1.0, 4.0)
    b = CrownBounder(_Sqrt(), 1)
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-6)), "lb": lb.tolist(), "true": true.tolist()}


class _BufAdd(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(3, 4)
        self.register_buffer("b", torch.tensor([0.5, -1.0, 2.0, 0.0]))

    def forward(self, x):
        return torch.relu(self.l(x) + self.b)


def scenario_Q() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(3, -1.0, 1.0)
    b = CrownBounder(_BufAdd(), 3)
    lb = b.bound(torch.cat([lo, lo, lo]), torch.cat([hi, hi, hi]), method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


class _LitRow(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.l = torch.nn.Linear(3, 4)

    def forward(self, x):
        return torch.relu(self.l(x) - torch.tensor([[0.5, -1.0, 2.0, 0.0]]))


def scenario_R() -> dict:
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    torch.manual_seed(0)
    lo, hi = _box(3, -1.0, 1.0)
    b = CrownBounder(_LitRow(), 3)
    lb = b.bound(lo, hi, method="crown").lower[0]
    true = _sampled_min(b.model, lo, hi)
    return {"sound": bool(torch.all(lb <= true + 1e-5)), "lb": lb.tolist()}


class _Log(torch.nn.Module):
    def forward(self, x):
        return torch.log(x[:, :1] + 0.0)


def scenario_S() -> dict:
    # On [1e-14, 1] log reaches -32.2, but 0.3 evaluates log(max(x, 1e-12)) >= -27.7.
    from corwa_crown.verify.lirpa_adapter import CrownBounder, LirpaUnsupported
    lo, hi = torch.tensor([[1e-14]]), torch.tensor([[1.0]])
    b = CrownBounder(_Log(), 1)
    try:
        lb = b.bound(lo, hi, method="ibp").lower[0]
    except LirpaUnsupported:
        return {"sound": True, "refused": True}
    true = torch.log(lo[0])
    return {"sound": bool(torch.all(lb <= true + 1e-6)), "lb": lb.tolist(), "true": true.tolist()}


class _SinPair(torch.nn.Module):
    def forward(self, x):
        return torch.cat([torch.sin(x[:, :1]), -torch.cos(x[:, :1])], dim=1)


def scenario_U() -> dict:
    # CROWN's lower planes of sin(x) and -cos(x) (the upper side of cos) over 4,000 random
    # intervals, float64, checked on 2,001 points each: 0.3's table interpolation cuts the curve.
    import math
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    g = torch.Generator().manual_seed(0)
    lo = (torch.rand(4000, 1, generator=g, dtype=torch.float64) * 4 - 2) * math.pi
    hi = lo + torch.rand(4000, 1, generator=g, dtype=torch.float64) ** 2 * 3
    res = CrownBounder(_SinPair(), 1, dtype=torch.float64).bound(lo, hi, need_A=True)
    t = lo + torch.linspace(0, 1, 2001, dtype=torch.float64).unsqueeze(0) * (hi - lo)  # (N, 2001)
    true = torch.stack([torch.sin(t), -torch.cos(t)], dim=1)                          # (N, 2, 2001)
    plane = res.A[:, :, :1] * t.unsqueeze(1) + res.bias.unsqueeze(2)
    worst = float((plane - true).max())
    return {"sound": worst <= 0.0, "worst_excess": worst}


SCENARIOS = {"A": scenario_mixed, "B": scenario_mixed, "C": scenario_mixed, "D": scenario_D,
             "E": scenario_mixed, "F": scenario_mixed, "G": scenario_G, "H": scenario_H,
             "I": scenario_I, "J": scenario_J, "K": scenario_K, "L": scenario_L, "M": scenario_mixed, "N": scenario_N,
             "O": scenario_O, "P": scenario_P,
             "Q": scenario_Q, "R": scenario_R, "S": scenario_S, "U": scenario_U}


def _run_unpatched(pid: str) -> dict:
    """Run SCENARIOS[pid] in a fresh interpreter with patch pid switched off."""
    code = (
        "import json, runpy, sys\n"
        f"ns = runpy.run_path({str(HERE)!r})\n"
        "try:\n"
        f"    out = ns['SCENARIOS'][{pid!r}]()\n"
        "    out['error'] = None\n"
        "except BaseException as e:\n"
        "    out = {'sound': None, 'error': type(e).__name__ + ': ' + str(e)[:300]}\n"
        "print('RESULT' + json.dumps(out))\n")
    env = dict(os.environ, CORWA_LIRPA_SKIP_PATCHES=pid, OMP_NUM_THREADS="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-W", "ignore", "-c", code], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT")]
    if not lines:  # the import itself died: that counts as "fails without the patch"
        return {"sound": None, "error": (p.stderr or "no output")[-400:]}
    return json.loads(lines[-1][len("RESULT"):])


@pytest.fixture(scope="module")
def unpatched_results() -> dict:
    """All unpatched runs, two interpreters at a time (each one is mostly import time)."""
    from concurrent.futures import ThreadPoolExecutor
    pids = [p for p in sorted(SCENARIOS) if not (p == "M" and _appdirs_installed())]
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(pids, pool.map(_run_unpatched, pids)))


def _appdirs_installed() -> bool:
    p = subprocess.run([sys.executable, "-c", "import appdirs"], capture_output=True)
    return p.returncode == 0


# Expected failure text (or unsoundness) of each scenario without its patch.
EXPECTED = {
    "A": "_set_opset_version",
    "B": "arraysetops",
    "C": "not subscriptable",
    "D": "_six",
    "E": "remove_duplicate",
    "F": "IndexError",
    "G": "IndexError",
    "H": "does not require grad",
    "I": "UNSOUND",
    "J": "UNSOUND",
    "K": "has no attribute 'lower'",
    "L": "bound_relax",
    "M": "appdirs",
    "N": "UNSOUND",
    "O": "unexpected keyword argument 'C'",
    "P": "UNSOUND",
    "Q": "RuntimeError",
    "R": "AssertionError",
    "S": "UNSOUND",
    "U": "UNSOUND",
}


@pytest.mark.parametrize("pid", sorted(SCENARIOS))
def test_patched_scenario_is_sound(pid):
    torch.set_num_threads(1)
    out = SCENARIOS[pid]()
    assert out["sound"], out


@pytest.mark.parametrize("pid", sorted(SCENARIOS))
def test_scenario_fails_without_patch(pid, unpatched_results):
    if pid == "M" and _appdirs_installed():
        # The patch is a no-op then; check the guard really left it out (cannot fail otherwise).
        from corwa_crown.verify.lirpa_adapter import applied_patches
        assert "M" not in applied_patches()
        return
    out = unpatched_results[pid]
    want = EXPECTED[pid]
    if want == "UNSOUND":
        assert out.get("error") is None and out["sound"] is False, out
    else:
        assert out["sound"] is None and want in out["error"], out


def test_apply_patches_idempotent_and_reports():
    from corwa_crown.verify import lirpa_adapter as la
    first = la.apply_patches()
    assert la.apply_patches() == first
    needed = {"A", "B", "C", "D", "E", "F", "G", "H", "I", "J", "K", "L", "N", "O", "P", "Q", "R", "S"}
    assert needed <= set(first), first


def test_skip_env_rejects_unknown_ids():
    env = dict(os.environ, CORWA_LIRPA_SKIP_PATCHES="Z",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-c", "import corwa_crown.verify.lirpa_adapter"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "unknown patch ids" in p.stderr


def test_division_refuses_denominator_containing_zero():
    from corwa_crown.verify.lirpa_adapter import CrownBounder, LirpaUnsupported

    class DivZ(torch.nn.Module):
        def forward(self, x):
            return x[:, :1] / x[:, 1:2]

    b = CrownBounder(DivZ(), 2)
    lo, hi = torch.tensor([[-1.0, -0.5]]), torch.tensor([[1.0, 1.0]])
    for method in ("ibp", "crown"):
        with pytest.raises(LirpaUnsupported):
            b.bound(lo, hi, method=method)


def test_const_over_perturbed_division_is_refused_in_crown():
    # 0.3 bounds c / y (c a buffer) as y / c; we refuse in CROWN (IBP is the corner rule).
    from corwa_crown.verify.lirpa_adapter import CrownBounder, LirpaUnsupported

    class CDiv(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("c", torch.tensor([[3.0]]))

        def forward(self, x):
            return self.c / (x[:, :1] + 2.0)

    b = CrownBounder(CDiv(), 1)
    lo, hi = torch.tensor([[0.0]]), torch.tensor([[1.0]])
    with pytest.raises(LirpaUnsupported):
        b.bound(lo, hi, method="crown")
    lb = b.bound(lo, hi, method="ibp").lower
    assert torch.allclose(lb, torch.tensor([[1.0]]))  # min of 3/(x+2) on [0,1] is 3/3


def test_sin_bounders_of_both_dtypes_in_one_process():
    """0.3 keeps the Sin tables on the class, in the dtype of the first Sin node built; a
    float32 bounder built after a float64 one then failed with a dtype error (patch U)."""
    from corwa_crown.verify.lirpa_adapter import CrownBounder
    lo, hi = _box(1, -0.3, 0.9, torch.float64)
    b64 = CrownBounder(_SinPair(), 1, dtype=torch.float64).bound(lo, hi).lower
    b32 = CrownBounder(_SinPair(), 1, dtype=torch.float32).bound(lo.float(), hi.float()).lower
    assert torch.allclose(b64.float(), b32, atol=1e-5)
    true = _sampled_min(_SinPair().double(), lo, hi)
    assert bool(torch.all(b64[0] <= true))
