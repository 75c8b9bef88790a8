"""``corwa verify NET.onnx SPEC.vnnlib``: one VNN-COMP instance."""
from __future__ import annotations

import argparse
import sys

from . import register
from ..verify.executor_options import depth_or_off, positive_int

EXIT_ERROR = 2


def add_verify_options(p: argparse.ArgumentParser) -> None:
    """Search options shared by ``verify`` and ``batch``."""
    p.add_argument("--branching", choices=["smart", "widest", "mixed"], default="smart",
                   help="split rule: smart = dimension where |CROWN coefficient| x width most "
                        "raises the worst bound (default); widest = widest dimension")
    p.add_argument("--method", choices=["crown", "ibp", "crown+ibp", "alpha-crown"], default="crown",
                   help="bound method for the float32 search (default crown)")
    p.add_argument("--batch-size", type=positive_int, default=512, help="boxes per bound call (default 512)")
    p.add_argument("--max-boxes", type=positive_int, default=None,
                   help="work budget per instance in bounded boxes (default: none); the search "
                        "ends 'unknown' once spent, the same on a quiet or a busy machine, while "
                        "--timeout stays a wall-clock cap")
    p.add_argument("--float64-search", action="store_true",
                   help="branch and bound in float64 from the start (for margins below float32 "
                        "resolution, e.g. the band-chain queries of corwa band-certify)")
    p.add_argument("--probe-samples", type=positive_int, default=CLI_PROBE_SAMPLES, metavar="N",
                   help=f"uniform samples per case box before the first PGD (default {CLI_PROBE_SAMPLES}; "
                        "the Python API's VerifyConfig keeps 131072)")
    p.add_argument("--alpha-depth", type=int, default=None, metavar="D",
                   help="bound open boxes at split depth >= D again with alpha-CROWN (default: "
                        "never; it did not pay on the measured benchmarks, see README); each "
                        "such box costs 1 + --alpha-iters boxes of --max-boxes")
    p.add_argument("--alpha-iters", type=positive_int, default=5,
                   help="alpha-CROWN optimisation steps per box (default 5)")
    p.add_argument("--alpha-gap", type=float, default=None, metavar="G",
                   help="with --alpha-depth: only boxes whose CROWN bound is >= -G (default: any)")
    p.add_argument("--lp-depth", type=depth_or_off, default=18, metavar="D|off",
                   help="ReLU chains only: bound open boxes at split depth >= D again with a "
                        "linear program over the whole net (triangle relaxation, one variable for "
                        "the max over a term's rows) with a weak-duality certificate; each LP "
                        "costs --lp-cost boxes of --max-boxes (default 18; 'off' disables it)")
    p.add_argument("--lp-cost", type=positive_int, default=20,
                   help="boxes of the budget one LP costs (default 20, about its time in CROWN boxes)")
    p.add_argument("--quad-head", choices=["on", "off"], default="on",
                   help="where the output is affine in products of two tensors (sums of squares, "
                        "e.g. (1 - k) V(s) - V(s')): bound open boxes again by the exact quadratic "
                        "over CROWN planes of the factors, one box of --max-boxes each (default on)")


#: probe samples of the command line's falsification.  ACAS Xu (one thread, load 5-7):
#: 16,384 found all 47 sat instances as 131,072 did (sat total 32.2 s vs 34.0 s) and
#: took 40.9 s instead of 59.8 s on 30 unsat instances, where sampling is pure cost;
#: quiet, 0.1-0.2 s per small unsat instance (README, "Timeouts, budgets and threads").
CLI_PROBE_SAMPLES = 16384


def bab_options(args) -> dict:
    """The BabConfig fields set by :func:`add_verify_options` (shared by verify and batch)."""
    return {"batch_size": args.batch_size, "branching": args.branching, "method": args.method,
            "max_boxes": args.max_boxes, "search_float64": bool(args.float64_search),
            "alpha_depth": args.alpha_depth, "alpha_iters": args.alpha_iters,
            "alpha_gap": args.alpha_gap, "lp_depth": args.lp_depth, "lp_cost": args.lp_cost,
            "quad_head": args.quad_head == "on"}


def config_from_args(args):
    from ..verify.api import VerifyConfig
    from ..verify.bab import BabConfig
    return VerifyConfig(bab=BabConfig(**bab_options(args)), probe_samples=args.probe_samples,
                        threads=getattr(args, "threads", None))


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("onnx", help="network (ONNX)")
    p.add_argument("vnnlib", help="property (VNN-LIB; asserts the violation)")
    p.add_argument("--timeout", type=float, default=116.0,
                   help="wall-clock seconds from the process's start, start-up included "
                        "(default 116); every phase watches it")
    p.add_argument("--result-file", default=None,
                   help="write the VNN-COMP result (verdict line, counterexample for sat) here")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads, set before the network is loaded (default 1: on 2 "
                        "shared cores, 2 threads were up to 9x slower than 1 when the other "
                        "core was busy; see README)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_verify_options(p)


# The in-process hard stop (SIGALRM, 0.5 s after the deadline) cannot interrupt one long C
# call (a torch JIT pass over a 3000-layer graph ran 2.7 s past it on a loaded machine):
# the work runs in a forked child, and this light parent kills it this long after the
# deadline if it has not answered, then prints the `timeout` result itself.
_KILL_AFTER_S = 1.0


def _run(args) -> int:
    # Only light modules (stdlib; deadline, result and instance import no torch/numpy) run
    # before the deadline is armed: on a loaded machine `import torch` alone took 12 s,
    # and VNN-COMP counts it against --timeout.
    import math
    import os
    import time

    from ..verify.deadline import process_age_s

    t0 = time.monotonic() - process_age_s()  # the process's start, interpreter start-up included
    at = t0 + float(args.timeout)
    if not hasattr(os, "fork") or not math.isfinite(at):
        return _verify_here(args, t0, at, None)
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: the whole verification, as without a watcher
        os.close(r)
        rc = EXIT_ERROR
        try:
            rc = _verify_here(args, t0, at, w)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else EXIT_ERROR
        except BaseException:  # noqa: BLE001 - what would have been the traceback, then exit
            import traceback
            traceback.print_exc()
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
    os.close(w)
    return _watch(args, pid, r, t0, at + _KILL_AFTER_S)


def _watch(args, pid: int, r: int, t0: float, kill_at: float) -> int:
    """Parent: follow the child's phase messages on pipe ``r`` until it exits (its exit
    code is ours) or ``kill_at`` (time.monotonic()) passes without a result; then kill it
    and print / write the `timeout` result naming the phase it was in."""
    import os
    import select
    import signal
    import time

    from ..verify.deadline import DeadlineExceeded
    from ..verify.instance import timeout_result, write_result_file

    phase, answered, buf = "start-up", False, b""
    while True:
        left = kill_at - time.monotonic()
        if answered:
            left = max(left, 5.0)  # the result is being printed: let it finish
        if left <= 0:
            break
        ready, _, _ = select.select([r], [], [], left)
        if not ready:
            continue
        chunk = os.read(r, 4096)
        if not chunk:  # the child closed the pipe: it has exited (or is exiting)
            _, status = os.waitpid(pid, 0)
            return os.waitstatus_to_exitcode(status)
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            if line.startswith(b"phase "):
                phase = line[6:].decode(errors="replace")
            elif line == b"result":
                answered = True
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    res = timeout_result(DeadlineExceeded(f"{phase} (killed)"), time.monotonic() - t0)
    if args.result_file:
        write_result_file(res, args.result_file)
    print(res.summary())
    return 0


def _verify_here(args, t0: float, at: float, report_fd) -> int:
    """The verification in this process, under a deadline at ``at`` (time.monotonic())
    whose hard stop is armed before the heavy imports; phase names and a 'result' line
    go to ``report_fd`` (the watching parent) when given."""
    import os
    import time

    from ..verify.deadline import Deadline, DeadlineExceeded, hard_stop
    from ..verify.instance import timeout_result, verify_files, write_result_file

    class _Reporting(Deadline):
        @property
        def phase(self):
            return self._phase

        @phase.setter
        def phase(self, name):
            self._phase = name
            if report_fd is not None:
                try:
                    os.write(report_fd, f"phase {name}\n".encode())
                except OSError:
                    pass

    dl = _Reporting(at)  # phase "start-up" until the load begins
    res, bar = None, None
    try:
        with hard_stop(dl, grace_s=0.5):
            dl.check()
            import torch
            torch.set_num_threads(max(1, int(args.threads)))  # before anything runs a kernel
            from ..progress import progress_bar
            from ..verify.api import Verifier
            verifier = Verifier(config_from_args(args))

            bar = progress_bar(total=1.0, desc="certified volume", unit="", disable=args.no_progress,
                               bar_format="{desc}: {percentage:5.1f}% |{bar}| {postfix}", file=sys.stderr)

            def progress(frac, boxes):
                bar.n = min(frac, 1.0)
                bar.set_postfix_str(f"{boxes} boxes", refresh=False)
                bar.refresh()

            dl.check()
            res = verify_files(args.onnx, args.vnnlib, args.timeout, verifier=verifier,
                               result_file=args.result_file, progress=progress,
                               already_elapsed=time.monotonic() - t0, deadline=dl)
    except DeadlineExceeded as exc:
        # (an alarm in the instant after the result was made must not replace it)
        if res is None:
            res = timeout_result(exc, time.monotonic() - t0)
            if args.result_file:
                write_result_file(res, args.result_file)
    if report_fd is not None:
        os.write(report_fd, b"result\n")  # from here on the parent waits for the output
    if bar is not None:
        bar.close()
    print(res.summary())
    if res.verdict == "error":
        print(f"error: {res.message}", file=sys.stderr)
        return EXIT_ERROR
    return 0


register("verify", "verify one ONNX network against one VNN-LIB property", _add, _run)
