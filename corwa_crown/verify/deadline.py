"""Wall-clock deadlines for one verification run, watched by every phase.

A run goes through load (ONNX parse, onnxruntime check, bounder build),
falsification (sampling, PGD), branch-and-bound and confirmation (onnxruntime on
candidates).  Each phase calls :meth:`Deadline.check` between units of work (a
sampling chunk, a PGD step, a bound call, a confirmation chunk), which raises
:class:`DeadlineExceeded` naming the phase; the caller turns that into a ``timeout``
verdict.  ``hard_stop`` is a backstop for the command line: a SIGALRM shortly after
the deadline raises the same exception at the next Python bytecode, for a unit of
work that runs much longer than expected (a huge graph being traced).

The deadline is a *safety cap*: verdicts that must not depend on machine load come
from count budgets (``BabConfig.max_boxes``), never from this clock.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
from typing import Iterator, Optional


class DeadlineExceeded(BaseException):
    """The wall-clock cap was reached; ``phase`` says where (load, falsification, ...).

    A BaseException (like KeyboardInterrupt) on purpose: the hard stop can fire inside
    any ``except Exception`` block of the load or confirmation code, which would
    otherwise turn a timeout into an ``error`` verdict.
    """

    def __init__(self, phase: str):
        super().__init__(f"timeout during {phase}")
        self.phase = phase


class Deadline:
    """A monotonic-clock deadline with the name of the phase that is running.

    at: ``time.monotonic()`` value, or None for no deadline.
    """

    def __init__(self, at: Optional[float] = None):
        self.at = at
        self.phase = "start-up"

    @classmethod
    def after(cls, seconds: Optional[float]) -> "Deadline":
        return cls(None if seconds is None else time.monotonic() + float(seconds))

    def remaining(self) -> float:
        return float("inf") if self.at is None else self.at - time.monotonic()

    def expired(self) -> bool:
        return self.at is not None and time.monotonic() > self.at

    def check(self, phase: Optional[str] = None) -> None:
        """Raise DeadlineExceeded (naming ``phase``, else the current phase) once expired."""
        if self.expired():
            raise DeadlineExceeded(phase or self.phase)

    def enter(self, phase: str) -> None:
        """Name the phase that runs from now on (for messages and the hard stop), then check."""
        self.phase = phase
        self.check()

    @contextlib.contextmanager
    def in_phase(self, phase: str) -> Iterator[None]:
        """Run the body as ``phase``, then restore the previous phase name."""
        old = self.phase
        self.enter(phase)
        try:
            yield
        finally:
            self.phase = old


def process_age_s() -> float:
    """Seconds since this process started (Linux /proc; 0.0 where unavailable).

    VNN-COMP's clock starts when the tool is launched: interpreter start-up and
    ``import torch`` (seconds on a loaded machine) count against ``--timeout``.
    """
    try:
        with open("/proc/self/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        start_ticks = float(fields[19])          # field 22 (starttime), after pid and comm
        with open("/proc/uptime") as fh:
            uptime = float(fh.read().split()[0])
        age = uptime - start_ticks / os.sysconf("SC_CLK_TCK")
        return max(0.0, age)
    except (OSError, ValueError, IndexError):
        return 0.0


class HardStop:
    """State of one :func:`hard_stop`: ``armed`` (an alarm was set), ``fired``."""

    def __init__(self) -> None:
        self.armed = False
        self.fired = False
        self.closing = False


@contextlib.contextmanager
def hard_stop(deadline: Deadline, grace_s: float = 1.0) -> Iterator[HardStop]:
    """Raise DeadlineExceeded(deadline.phase) in the main thread ``grace_s`` after the
    deadline if the body is still running.  Not armed off the main thread, without a
    deadline, or when SIGALRM already has a handler of the caller's.
    """
    state = HardStop()
    usable = (deadline.at is not None and math.isfinite(deadline.at)
              and threading.current_thread() is threading.main_thread()
              and hasattr(signal, "setitimer")
              and signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, None))
    if not usable:
        yield state
        return

    def _raise(signum, frame):
        if state.closing:
            return
        state.fired = True
        raise DeadlineExceeded(deadline.phase + " (hard stop)")

    old = signal.signal(signal.SIGALRM, _raise)
    try:
        signal.setitimer(signal.ITIMER_REAL, max(1e-3, deadline.remaining() + grace_s))
        state.armed = True
        yield state
    finally:
        state.closing = True
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)
