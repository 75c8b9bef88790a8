"""Executors: run one picklable function over many jobs, locally or on a Ray cluster.

``make_executor(kind, workers, address)`` returns an :class:`Executor` whose
``imap_unordered(fn, jobs)`` yields ``(index, outcome)`` pairs as jobs finish, in
completion order.  ``outcome`` is ``fn(jobs[index])`` or a :class:`JobFailed`;
every index is yielded exactly once.  Jobs are taken from the iterable only
as workers become free (Ray: at most twice the cluster's CPUs ahead), so a
generator may stop early, e.g. at a deadline.  Nothing here writes files: the caller (the
driver) alone records results, so a driver killed with ``kill -9`` loses only
the jobs in flight.

Kinds:

* ``"process"`` (default): ``workers`` spawned local processes, each running
  ``init(*initargs)`` once and then jobs one at a time; ``workers == 1`` runs
  the jobs in this process (no isolation, no start-up cost).
* ``"ray"``: every job is a Ray task needing ``threads`` CPUs, on the cluster
  ``address`` names (``"auto"``, ``"host:port"``) or, for ``None``, on a
  private Ray started for this executor with ``workers`` CPUs on 127.0.0.1.
  Ray is imported only here, inside :class:`RayExecutor`.

Fault tolerance is the same contract for both pools: a worker process that dies
mid-job (killed, out of memory, a crashing extension) costs that job one
attempt and the job is run again, up to ``max_retries`` times (Ray: task
retries, which also cover a lost node); after that the job yields a
:class:`JobFailed`.  An exception raised by ``fn`` is not retried (it is
deterministic): it yields a :class:`JobFailed` at once.

From a pipeline (one job per query; the job and its result must pickle, torch
modules and numpy arrays do; the function must be importable by name, i.e. at
module level)::

    def _verify_job(job):                      # module level
        module, spec, timeout, vcfg = job
        return verify(module, spec, timeout=timeout, config=vcfg)

    with make_executor(kind, workers, address, init=set_torch_threads, initargs=(1,)) as ex:
        for i, out in ex.imap_unordered(_verify_job, ((q.module, q.spec(), t, vcfg) for q in queries)):
            results[i] = error_result(out.reason) if isinstance(out, JobFailed) else out
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import sys
import time
import traceback
import uuid
from collections import deque
from dataclasses import dataclass
from multiprocessing.connection import wait as _wait_ready
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple

KINDS = ("process", "ray")
RAY_INSTALL_HINT = ("the Ray backend needs the optional dependency ray: "
                    "pip install 'corwa-crown[ray]'  (or: pip install ray==2.60.0)")
# A private Ray needs almost no object store here (jobs and results are a few kB),
# and Ray's default (30% of RAM) would take memory the verifiers need.
LOCAL_OBJECT_STORE_BYTES = 80 * 1024 * 1024


class ExecutorError(RuntimeError):
    """The executor cannot run at all (backend missing, cluster unreachable, worker set-up failed)."""


class BackendUnavailable(ExecutorError):
    """The requested backend's package is not installed; the message says how to install it."""


@dataclass(frozen=True)
class JobFailed:
    """A job that produced no result.

    reason:   why (the worker died ``attempts`` times, or ``fn`` raised: type and message)
    attempts: how many times the job was started
    """

    reason: str
    attempts: int


class Executor:
    """Maps a picklable module-level function over jobs; use as a context manager."""

    kind = "?"

    def __init__(self, workers: int, init: Optional[Callable] = None, initargs: Sequence = (),
                 max_retries: int = 3) -> None:
        self.workers = max(1, int(workers))
        self.init, self.initargs = init, tuple(initargs)
        self.max_retries = max(0, int(max_retries))

    def imap_unordered(self, fn: Callable[[Any], Any], jobs: Iterable[Any]) -> Iterator[Tuple[int, Any]]:
        raise NotImplementedError

    def describe(self) -> Dict[str, Any]:
        """What ran the jobs (for summaries)."""
        return {"backend": self.kind, "workers": self.workers}

    def close(self) -> None:
        pass

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _fn_error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class SerialExecutor(Executor):
    """Jobs in this process, in order; ``init`` runs here at the first job."""

    kind = "process"

    def imap_unordered(self, fn, jobs):
        ready = False
        for idx, job in enumerate(jobs):
            if not ready:
                if self.init is not None:
                    self.init(*self.initargs)
                ready = True
            try:
                out = fn(job)
            except Exception as exc:  # noqa: BLE001 - same contract as the pools
                out = JobFailed(_fn_error(exc), 1)
            yield idx, out


def _process_main(conn, init, initargs) -> None:
    """Body of one pool process: set up once, then (index, fn, job) in, outcome out."""
    try:
        if init is not None:
            init(*initargs)
    except BaseException:  # noqa: BLE001 - reported to the driver, which stops the run
        conn.send(("init-failed", None, traceback.format_exc()))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        idx, fn, job = msg
        try:
            out = ("ok", idx, fn(job))
        except Exception as exc:  # noqa: BLE001 - a job's failure is its outcome
            out = ("raised", idx, _fn_error(exc))
        conn.send(out)


class _Slot:
    """One pool process and the job it is running (None when idle)."""

    def __init__(self, ctx, init, initargs):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_process_main, args=(child, init, initargs), daemon=True)
        self.proc.start()
        child.close()
        self.job: Optional[int] = None

    def stop(self, hard: bool = False) -> None:
        if self.proc.is_alive():
            if hard:
                self.proc.terminate()
            else:
                try:
                    self.conn.send(None)
                except (OSError, BrokenPipeError):
                    self.proc.terminate()
        self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()


class ProcessExecutor(Executor):
    """``workers`` spawned processes (torch and fork do not mix), one job each at a time.

    A process that dies mid-job is replaced and its job (only that one: the
    driver knows which job each process holds) goes back to the front of the queue.
    """

    kind = "process"

    def __init__(self, workers, init=None, initargs=(), max_retries=3):
        super().__init__(workers, init, initargs, max_retries)
        self._ctx = mp.get_context("spawn")
        self._slots: List[_Slot] = []

    def imap_unordered(self, fn, jobs):
        source = enumerate(jobs)
        held: Dict[int, Any] = {}      # jobs taken from `jobs` and not finished yet
        attempts: Dict[int, int] = {}
        retry: deque = deque()         # indices of jobs whose process died, run first

        def take() -> Optional[int]:
            # Jobs are pulled only when a process is free, so a generator can decide late.
            if retry:
                return retry.popleft()
            nxt = next(source, None)
            if nxt is None:
                return None
            held[nxt[0]] = nxt[1]
            attempts[nxt[0]] = 0
            return nxt[0]

        try:
            while True:
                for s in [s for s in self._slots if s.job is None and not s.proc.is_alive()]:
                    self._slots.remove(s)  # an idle process that died (e.g. the OOM killer): replace it
                    s.stop(hard=True)
                for s in self._slots:  # hand jobs to idle processes, start more up to `workers`
                    if s.job is None:
                        idx = take()
                        if idx is None:
                            break
                        self._give(s, idx, fn, held, attempts)
                while len(self._slots) < self.workers:
                    idx = take()
                    if idx is None:
                        break
                    s = _Slot(self._ctx, self.init, self.initargs)
                    self._slots.append(s)
                    self._give(s, idx, fn, held, attempts)
                busy = [s for s in self._slots if s.job is not None]
                if not busy:
                    return
                ready = set(_wait_ready([s.conn for s in busy] + [s.proc.sentinel for s in busy]))
                for s in busy:
                    if s.conn not in ready and s.proc.sentinel not in ready:
                        continue
                    msg = None
                    try:
                        if s.conn.poll():
                            msg = s.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                    if msg is None:  # the process died holding this job
                        idx, s.job = s.job, None
                        self._slots.remove(s)
                        s.stop(hard=True)
                        code = s.proc.exitcode
                        if attempts[idx] > self.max_retries:
                            del held[idx]
                            yield idx, JobFailed(f"worker process died {attempts[idx]} times "
                                                 f"(last exit code {code})", attempts[idx])
                        else:
                            retry.append(idx)
                        continue
                    tag, idx, payload = msg
                    if tag == "init-failed":
                        raise ExecutorError(f"worker set-up failed:\n{payload}")
                    s.job = None
                    del held[idx]
                    yield idx, (payload if tag == "ok" else JobFailed(payload, attempts[idx]))
        finally:
            # Stopped early (an error, Ctrl-C, a consumer that broke off): no process outlives us.
            if any(s.job is not None for s in self._slots):
                self.close()

    def _give(self, s: _Slot, idx: int, fn, held, attempts) -> None:
        attempts[idx] += 1
        s.job = idx
        s.conn.send((idx, fn, held[idx]))

    def close(self) -> None:
        slots, self._slots = self._slots, []
        for s in slots:
            s.stop(hard=s.job is not None)


_RAY_READY_TOKEN: Optional[str] = None


def _ray_task(token: str, init, initargs, fn, job):
    """Body of every Ray task: ``init`` once per worker process (per executor), then ``fn(job)``."""
    global _RAY_READY_TOKEN
    if _RAY_READY_TOKEN != token:
        if init is not None:
            init(*initargs)
        _RAY_READY_TOKEN = token
    return fn(job)


def _probe(address: str, timeout: float = 10.0) -> None:
    """Raise ExecutorError unless something accepts TCP connections at HOST:PORT."""
    import socket
    addr = address.split("://", 1)[-1]
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit():
        raise ExecutorError(f"Ray address {address!r}: expected 'auto' or HOST:PORT")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ExecutorError(f"no Ray cluster at {address}: {exc} (start one with `ray start --head`, "
                            f"see README 'Batches on a Ray cluster')") from None


class RayExecutor(Executor):
    """Every job one Ray task with ``num_cpus=threads`` and ``max_retries`` retries.

    The driver's own ``corwa_crown`` package is shipped to the workers
    (``runtime_env py_modules``), so every node runs the driver's code; torch,
    onnx, auto_LiRPA and ray must be installed on every node, and the job's
    input files must be readable at the same paths there.
    """

    kind = "ray"

    def __init__(self, workers, address=None, init=None, initargs=(), max_retries=3, threads=1):
        super().__init__(workers, init, initargs, max_retries)
        self.address = address
        self.threads = max(1, int(threads))
        single = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
        set_single = address is None and "ray" not in sys.modules and single not in os.environ
        if set_single:
            # Ray rewrites 127.0.0.1 to this machine's routable address (and then
            # listens on every interface) unless told it runs as a single machine;
            # a private Ray for one run has no business on the network.  Ray reads
            # the variable when it is imported; it is removed again below so that
            # processes this one starts later (e.g. `ray start`) do not inherit it.
            os.environ[single] = "0"
        try:
            import ray
        except ImportError as exc:
            raise BackendUnavailable(RAY_INSTALL_HINT) from exc
        finally:
            if set_single:
                os.environ.pop(single, None)
        self._ray = ray
        self._owns = False
        if not ray.is_initialized() and address not in (None, "auto"):
            _probe(address)  # ray.init waits minutes on an address where nothing listens
        if not ray.is_initialized():
            pkg = str(Path(__file__).resolve().parents[1])
            common = dict(logging_level=logging.WARNING, log_to_driver=False,
                          runtime_env={"py_modules": [pkg], "excludes": ["__pycache__"]})
            try:
                if address is None:
                    ray.init(num_cpus=self.workers * self.threads, include_dashboard=False,
                             object_store_memory=LOCAL_OBJECT_STORE_BYTES, **common)
                else:
                    ray.init(address=address, **common)
            except Exception as exc:  # noqa: BLE001 - ConnectionError, ValueError, RuntimeError...
                where = f"the Ray cluster at {address!r}" if address else "a local Ray"
                raise ExecutorError(f"cannot start or reach {where}: {_fn_error(exc)}") from exc
            self._owns = True
        self._token = uuid.uuid4().hex
        self._remote = ray.remote(_ray_task).options(num_cpus=self.threads, max_retries=self.max_retries,
                                                     retry_exceptions=False)
        self._pending: Dict[Any, int] = {}

    def slots(self) -> int:
        """Tasks the cluster can run at once now (nodes may join or leave during a run)."""
        cpus = float(self._ray.cluster_resources().get("CPU", 0.0))
        return max(1, int(cpus // self.threads))

    def describe(self):
        return {"backend": self.kind, "address": self.address or "local", "cluster_slots": self.slots(),
                "max_retries": self.max_retries}

    def imap_unordered(self, fn, jobs):
        ray = self._ray
        todo = enumerate(jobs)
        more = True
        window, checked = 2 * self.slots(), time.monotonic()
        try:
            while True:
                # Keep a bounded number of tasks queued (twice the cluster's slots) so
                # that ray.wait stays cheap for 10^4 jobs and joining nodes get work.
                while more and len(self._pending) < window:
                    nxt = next(todo, None)
                    if nxt is None:
                        more = False
                        break
                    idx, job = nxt
                    ref = self._remote.remote(self._token, self.init, self.initargs, fn, job)
                    self._pending[ref] = idx
                if not self._pending:
                    return
                ready, _ = ray.wait(list(self._pending), num_returns=1)
                for ref in ready:
                    idx = self._pending.pop(ref)
                    yield idx, self._outcome(ref)
                if time.monotonic() - checked > 5.0:
                    window, checked = 2 * self.slots(), time.monotonic()
        finally:
            self._cancel_pending()

    def _outcome(self, ref):
        ray = self._ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:  # fn raised: not retried
            cause = getattr(exc, "cause", None)
            return JobFailed(_fn_error(cause) if cause is not None else str(exc).splitlines()[0], 1)
        except ray.exceptions.RayError as exc:  # worker or node lost more than max_retries times
            return JobFailed(f"Ray lost the task after {self.max_retries + 1} attempts: "
                             f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                             self.max_retries + 1)

    def _cancel_pending(self) -> None:
        for ref in list(self._pending):
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished or its worker is gone
                pass
        self._pending.clear()

    def close(self) -> None:
        self._cancel_pending()
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
            self._owns = False


def make_executor(kind: str = "process", workers: int = 2, address: Optional[str] = None,
                  init: Optional[Callable] = None, initargs: Sequence = (), threads: int = 1,
                  max_retries: int = 3) -> Executor:
    """The executor for ``kind`` (one of :data:`KINDS`).

    workers:  process pool size; for Ray without ``address``, the CPUs of the
              private local Ray (with an address the cluster's CPUs decide)
    address:  Ray only: ``"auto"`` or ``"host:port"`` of a running cluster
    init:     picklable ``init(*initargs)`` run once in every worker process
              before its first job (e.g. set torch threads, build a verifier)
    threads:  Ray only: CPUs each task asks the scheduler for (its torch threads)
    Raises :class:`BackendUnavailable` when Ray is asked for and not installed,
    :class:`ExecutorError` when the cluster cannot be reached.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown executor kind {kind!r}; expected one of {KINDS}")
    if kind == "ray":
        return RayExecutor(workers, address=address, init=init, initargs=initargs,
                           max_retries=max_retries, threads=threads)
    if address is not None:
        raise ValueError("address is for the Ray backend only")
    if int(workers) <= 1:
        return SerialExecutor(1, init, initargs, max_retries)
    return ProcessExecutor(workers, init, initargs, max_retries)
