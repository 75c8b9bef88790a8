"""One VNN-COMP instance from files: ONNX + VNN-LIB in, a result file out.

The clock starts before anything is read, as in VNN-COMP (the command line also
counts the process's own start-up, see ``already_elapsed``).  Every phase watches
the deadline, with a SIGALRM hard stop 0.5 s after it as a backstop (for one step
that runs long, e.g. tracing a huge graph), so a run returns within about timeout + 1 s.  Any failure to read or convert the inputs becomes an
``error`` verdict with the reason; it never raises, so a batch job can go on.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Optional

from .deadline import Deadline, DeadlineExceeded, hard_stop
from .result import ERROR, SAT, TIMEOUT, WALL_CAP, VerifyResult


def format_result_file(res: VerifyResult) -> str:
    """VNN-COMP result text: the verdict line, then for sat ``((X_0 v) ... (Y_0 v))``."""
    lines = [res.verdict]
    cex = res.counterexample
    if res.verdict == SAT and cex is not None:
        parts = [f"(X_{i} {float(v)!r})" for i, v in enumerate(cex.x)]
        parts += [f"(Y_{j} {float(v)!r})" for j, v in enumerate(cex.y)]
        lines.append("(" + "\n".join(parts) + ")")
    return "\n".join(lines) + "\n"


def write_result_file(res: VerifyResult, path: str) -> None:
    """Write atomically (temp file + rename) so readers never see half a result."""
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(format_result_file(res))
    os.replace(tmp, p)


def timeout_result(exc: DeadlineExceeded, elapsed_s: float) -> VerifyResult:
    """The ``timeout`` result of a run stopped by the wall-clock cap (``exc`` names the phase)."""
    return VerifyResult(verdict=TIMEOUT, time_s=float(elapsed_s), message=f"{exc} (wall-clock cap)",
                        stopped_by=WALL_CAP)


def verify_files(onnx_path: str, vnnlib_path: str, timeout: float, verifier=None,
                 result_file: Optional[str] = None, progress=None,
                 already_elapsed: float = 0.0, deadline: Optional[Deadline] = None) -> VerifyResult:
    """Verify one (ONNX, VNN-LIB) pair; errors become an ``error`` result.

    already_elapsed: seconds of the timeout spent before this call (the process's
    start-up for ``corwa verify``); they count in the deadline and in ``time_s``.
    deadline: the caller's Deadline (``corwa verify`` arms its hard stop on it before
    the heavy imports); default: ``timeout`` after the start counted above.
    """
    t0 = time.monotonic() - max(0.0, float(already_elapsed))
    dl = deadline if deadline is not None else Deadline(t0 + float(timeout))
    stop, res = None, None
    try:
        from .preload import preload_heavy_modules
        # outside this call's hard stop (a cut import breaks the process's later instances);
        # under ``corwa verify``'s own stop, armed earlier, a cut only ends that child process
        preload_heavy_modules()
        with hard_stop(dl, grace_s=0.5) as stop:
            dl.check()  # "start-up": the process's own start may have used the timeout
            from ..spec.onnx_load import load_onnx  # noqa: F401  (import errors surface here)
            from ..spec.vnnlib import read_vnnlib
            from .api import Verifier
            verifier = verifier or Verifier()
            if not os.path.isfile(onnx_path):
                raise FileNotFoundError(f"{onnx_path}: no such ONNX file")
            if not os.path.isfile(vnnlib_path):
                raise FileNotFoundError(f"{vnnlib_path}: no such VNN-LIB file")
            model = verifier.model_for(onnx_path, deadline=dl)
            dl.enter("reading the VNN-LIB file")
            spec = read_vnnlib(vnnlib_path, n_in=model.n_in, n_out=model.n_out)
            dl.check()
            res = verifier.verify(onnx_path, spec, progress=progress, deadline=dl)
            res.time_s = time.monotonic() - t0
    except DeadlineExceeded as exc:
        # (an alarm in the instant after the result was made must not replace it)
        if res is None:
            res = timeout_result(exc, time.monotonic() - t0)
    except Exception as exc:  # noqa: BLE001 - every failure must become a result row
        msg = str(exc) or type(exc).__name__
        if not isinstance(exc, (ValueError, FileNotFoundError, OSError)):
            msg = f"{type(exc).__name__}: {msg}"
        res = VerifyResult(verdict=ERROR, time_s=time.monotonic() - t0, message=msg)
    if stop is not None and stop.fired and verifier is not None:
        # the alarm may have cut a bound computation short: rebuild this network next time
        verifier.forget(onnx_path)
    if result_file:
        write_result_file(res, result_file)
    return res
