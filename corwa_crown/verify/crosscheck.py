"""Cross-check a benchmark folder's expected verdicts with another verifier (Marabou).

``crosscheck(root, timeout)`` runs Marabou (maraboupy 2.0) on every instance of
``root/instances.csv`` whose network is ReLU-only (all op types in RELU_OPS) and
compares its answer with ``root/expected.csv``:

  agree         both give the same definite verdict (sat / unsat)
  disagree      one says sat, the other unsat: a real conflict, always reported
  inconclusive  Marabou (or we) gave no definite verdict (timeout, unknown, error)
  skipped       the network is not ReLU-only (Marabou is exact only on piecewise-linear nets;
                measured: Tanh gives UNKNOWN)

A Marabou ``sat`` is re-checked: its input must lie in the box and onnxruntime on
the ONNX file must give a violating output; otherwise it counts as ``error``.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np

from ..spec.onnx_standard import is_piecewise_linear


class MarabouUnavailable(RuntimeError):
    """maraboupy cannot be imported."""


@dataclass
class CrossResult:
    onnx: str
    vnnlib: str
    expected: str      # our verdict from expected.csv ("" if missing)
    other: str         # Marabou's verdict (sat / unsat / timeout / unknown / error / skipped)
    status: str        # agree / disagree / inconclusive / skipped
    time_s: float
    message: str = ""


def import_marabou():
    """The maraboupy ``Marabou`` module, or MarabouUnavailable with how to install it."""
    try:
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Tensorflow parser is unavailable"
            from maraboupy import Marabou
    except Exception as exc:  # ImportError, or a broken binary extension
        raise MarabouUnavailable(f"maraboupy is not importable ({type(exc).__name__}: {exc}); install it with "
                                 "`pip install maraboupy==2.0.0` (the `marabou` extra of corwa-crown)") from None
    return Marabou


def relu_only(onnx_path) -> bool:
    """ReLU-only (piecewise-linear) network: see onnx_standard.is_piecewise_linear."""
    return is_piecewise_linear(str(onnx_path))


def _check_sat(onnx_path: Path, vnnlib_path: Path, x) -> str:
    """'' if Marabou's sat input x is a real violation (onnxruntime), else why not."""
    from ..spec.ort import run_onnx
    from ..spec.vnnlib import read_vnnlib

    spec = read_vnnlib(vnnlib_path)
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if x.size != spec.n_in:
        return f"Marabou returned {x.size} input values, the property has {spec.n_in}"
    # Marabou works in float64 with LP tolerances: accept inputs on the box up to 1e-6
    inside = [c for c in spec.cases if c.contains(x[None, :], tol=1e-6)[0]]
    if not inside:
        return f"Marabou's input {x.tolist()} is outside the box"
    x = np.clip(x, inside[0].lower, inside[0].upper)
    y = run_onnx(str(onnx_path), x[None, :])
    if spec.is_violation(x[None, :], y)[0]:
        return ""
    # tolerate Marabou's tolerance: a violation within 1e-5 of the threshold still counts
    worst = min(float(t.margins(y).max()) for t in inside[0].terms)
    if worst <= 1e-5:
        return ""
    return f"onnxruntime output {y.ravel().tolist()} at Marabou's input does not violate the property"


# The child process runs this script (python -c): it imports only maraboupy and
# numpy, not corwa_crown (whose torch import would add seconds per instance).
_WORKER = r"""
import contextlib, io, json, sys, warnings
import numpy as np
warnings.simplefilter("ignore")
out = {"verdict": "error", "x": None, "message": ""}
try:
    from maraboupy import Marabou
    net = Marabou.read_onnx(sys.argv[1])
    opts = Marabou.createOptions(verbosity=0, timeoutInSeconds=int(sys.argv[3]))
    with contextlib.redirect_stdout(io.StringIO()):
        res = net.solve(options=opts, propertyFilename=sys.argv[2], verbose=False)
    out["verdict"] = str(res[0]).strip().lower()
    if out["verdict"] == "sat":
        out["x"] = [float(res[1][v]) for v in np.asarray(net.inputVars[0]).reshape(-1)]
except Exception as exc:
    out["message"] = "%s: %s" % (type(exc).__name__, exc)
sys.stdout.write("\nCORWA-RESULT " + json.dumps(out) + "\n")
"""


def run_marabou(onnx_path, vnnlib_path, timeout: float) -> tuple:
    """(verdict, seconds, message) of Marabou on one instance; verdict in sat / unsat /
    timeout / unknown / error.

    Each instance runs in a child process killed after timeout + 10 s: Marabou
    2.0 does not always honour its own timeout (measured: a 2-input query ran
    for minutes with timeoutInSeconds=30, and ignored SIGTERM)."""
    import json
    import subprocess

    import_marabou()
    t0 = time.monotonic()
    tmo = max(1, int(round(timeout)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    try:
        proc = subprocess.run([sys.executable, "-c", _WORKER, str(onnx_path), str(vnnlib_path), str(tmo)],
                              capture_output=True, text=True, timeout=tmo + 10, env=env)
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - t0, f"killed after {tmo + 10} s (Marabou ignored its timeout)"
    dt = time.monotonic() - t0
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("CORWA-RESULT ")]
    if not line:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        return "error", dt, f"Marabou process exited with {proc.returncode}: {tail[0]}"
    res = json.loads(line[-1][len("CORWA-RESULT "):])
    verdict = res["verdict"]
    if verdict == "sat":
        why = _check_sat(Path(onnx_path), Path(vnnlib_path), res["x"])
        return ("error", dt, f"Marabou sat not confirmed: {why}") if why else ("sat", dt, "")
    if verdict in ("unsat", "timeout", "unknown"):
        return verdict, dt, ""
    return ("error" if res["message"] else "unknown"), dt, res["message"] or f"Marabou returned {verdict!r}"


def _status(expected: str, other: str) -> str:
    definite = ("sat", "unsat")
    if expected in definite and other in definite:
        return "agree" if expected == other else "disagree"
    return "inconclusive"


def crosscheck(root, timeout: float = 60.0, log: Optional[Callable[[str], None]] = None,
               limit: Optional[int] = None) -> List[CrossResult]:
    """Run Marabou on the ReLU-only instances of a benchmark folder (see module doc).

    Raises MarabouUnavailable if maraboupy cannot be imported, FileNotFoundError
    if instances.csv / expected.csv are missing."""
    from ..spec.benchmark_folder import read_expected_csv
    from .batch import read_instances

    import_marabou()
    root = Path(root)
    insts = read_instances(root / "instances.csv", malformed="raise")
    exp_path = root / "expected.csv"
    if not exp_path.is_file():
        raise FileNotFoundError(f"{exp_path}: no expected verdicts to compare with")
    expected = read_expected_csv(exp_path)
    out: List[CrossResult] = []
    for inst in insts[:limit] if limit else insts:
        onnx_p, vnn_p = root / inst.onnx, root / inst.vnnlib
        ours = expected.get((inst.onnx, inst.vnnlib), {}).get("result", "")
        if not relu_only(onnx_p):
            r = CrossResult(inst.onnx, inst.vnnlib, ours, "skipped", "skipped", 0.0, "not ReLU-only")
        else:
            v, dt, msg = run_marabou(onnx_p, vnn_p, min(timeout, inst.timeout))
            if not ours:
                msg = (msg + "; " if msg else "") + "no expected verdict in expected.csv"
            r = CrossResult(inst.onnx, inst.vnnlib, ours, v, _status(ours, v), dt, msg)
        out.append(r)
        if log:
            log(f"{r.status:12s} ours={r.expected or '-':7s} marabou={r.other:8s} {r.time_s:6.2f}s "
                f"{inst.vnnlib}{'  (' + r.message + ')' if r.message else ''}")
    return out


def summary(results: List[CrossResult]) -> dict:
    from collections import Counter

    c = Counter(r.status for r in results)
    return {"instances": len(results), "agree": c["agree"], "disagree": c["disagree"],
            "inconclusive": c["inconclusive"], "skipped": c["skipped"],
            "marabou_time_s": round(sum(r.time_s for r in results), 3),
            "disagreements": [asdict(r) for r in results if r.status == "disagree"]}
