"""Torch intra-op threads for verification work: one per process unless asked.

On a 2-core machine shared with other jobs, two threads in one process wait on each
other whenever the second core is busy (a small tanh ``sat`` query took 52 s with two
threads against 0.5 s with one), so every entry point of the verifier (``verify()``,
``Verifier``, ``corwa verify``, ``corwa batch`` workers) runs with
:data:`DEFAULT_THREADS` unless the caller passes a thread count explicitly.  The
setting must be made before the ONNX file is loaded and the bounders are built: both
run torch kernels.
"""
from __future__ import annotations

import contextlib
from typing import Iterator, Optional

import torch

DEFAULT_THREADS = 1


def resolve(threads: Optional[int]) -> int:
    """The thread count to use: ``threads`` when given (> 0), else DEFAULT_THREADS."""
    if threads is None:
        return DEFAULT_THREADS
    threads = int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return threads


@contextlib.contextmanager
def torch_threads(threads: Optional[int]) -> Iterator[int]:
    """Run the body with ``resolve(threads)`` intra-op threads, then restore the caller's
    setting (the Python API must not change a training loop's thread count for good)."""
    n = resolve(threads)
    old = torch.get_num_threads()
    if n != old:
        torch.set_num_threads(n)
    try:
        yield n
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)
