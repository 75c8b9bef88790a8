"""The one query protocol every scenario's certificate conditions go through.

A *query* is anything with

    name: str, kind: str, module: nn.Module, boxes: [(lo (d,), hi (d,)) float64]

whose claim is "every output of ``module`` is > 0 on every box" (the platoon's
:class:`~corwa_crown.certificate.conditions.Condition`, the band and robot queries of
the scenario plug-ins).  Optional attributes: ``agent`` (0-based), ``tags`` (a dict
of scenario facts carried into the result), ``fingerprint_exclude`` (state-dict
prefixes the module never evaluates on its boxes) and ``fingerprint_material()``
(bytes naming every number the module computes with, for a query that knows better
than its state dict), and on the module ``bab_hints`` (a dict of BabConfig fields the
query is best searched with, e.g. ``flip_slopes``; how to bound, never what is claimed:
:func:`query_config`).

This module holds the spec of a query, its fingerprint (equal fingerprints: the same
function on the same boxes, so one verdict serves both), the result record, and the
one verify-queries loop with its fingerprint cache.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from ..nets.mlp import MLP


def query_spec(q):
    """"every output > 0 on every box" as a Spec (the violation: some y_j <= 0)."""
    from ..spec.spec import Spec

    (lo, hi), rest = q.boxes[0], q.boxes[1:]
    n_out = getattr(q, "n_out", None)
    if n_out is None:
        with torch.no_grad():
            p = next(iter(q.module.parameters()), None)
            dtype = p.dtype if p is not None else torch.float32
            n_out = int(q.module(torch.as_tensor(lo, dtype=dtype).reshape(1, -1)).shape[1])
    spec = Spec.all_nonnegative(lo, hi, n_out=int(n_out), threshold=0.0, boxes=list(rest))
    spec.source = q.name
    return spec


# -- fingerprint ------------------------------------------------------------------------------
def _plain(v: Any, depth: int = 0) -> Optional[str]:
    """A stable text for an attribute value; None for what the state dict and the module
    tree already cover (tensors, modules).  An object it cannot describe gets a marker
    unique to that object: two such queries never share a fingerprint (sound, no reuse)."""
    if isinstance(v, (nn.Module, torch.Tensor)):
        return None
    if isinstance(v, (bool, int, float, str)) or v is None:
        return repr(v)
    if isinstance(v, np.ndarray):
        return f"ndarray{v.shape}{v.dtype}:" + hashlib.sha1(np.ascontiguousarray(v).tobytes()).hexdigest()
    if isinstance(v, (tuple, list)):
        items = [_plain(t, depth + 1) for t in v]
        return "(" + ",".join("?" if t is None else t for t in items) + ")"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k!r}:{_plain(x, depth + 1)}" for k, x in sorted(v.items(), key=lambda kv: repr(kv[0]))) + "}"
    if callable(v) and hasattr(v, "__qualname__"):
        return f"<fn {getattr(v, '__module__', '')}.{v.__qualname__}>"
    if depth < 4 and hasattr(v, "__dict__"):
        inner = ",".join(f"{k}={_plain(x, depth + 1)}" for k, x in sorted(vars(v).items()) if not k.startswith("_"))
        return f"<{type(v).__module__}.{type(v).__qualname__} {inner}>"
    return f"<opaque {type(v).__qualname__} {id(v)}>"


def dead_prefixes(m: nn.Module) -> List[str]:
    """State-dict prefixes of the layers before the last Linear of every MLP whose last
    Linear weight is exactly zero (with finite earlier layers): that MLP is its constant
    last bias whatever those layers hold, so two such modules are the same function."""
    out = []
    for name, mod in m.named_modules():
        if isinstance(mod, MLP):
            lins = [i for i, layer in enumerate(mod.body) if isinstance(layer, nn.Linear)]
            last = mod.body[lins[-1]]
            finite = all(bool(torch.isfinite(p).all()) for layer in list(mod.body)[:lins[-1]]
                         for p in layer.parameters())   # 0 * inf is not 0
            if finite and bool(torch.all(last.weight == 0)):
                pre = f"{name}." if name else ""
                out += [f"{pre}body.{i}." for i in range(lins[-1])] + [f"{pre}norm."]
    return out


def module_material(module: nn.Module, exclude: Sequence[str] = ()) -> bytes:
    """Bytes naming the function ``module`` computes: every submodule's class and plain
    attributes (Python-float constants live outside the state dict), and every state-dict
    tensor (dtype, shape, values; -0.0 read as 0.0) except under ``exclude`` prefixes and
    the dead layers of zeroed MLPs."""
    skip = tuple(exclude) + tuple(dead_prefixes(module))
    parts = []
    for name, sub in module.named_modules():
        if name and any(f"{name}.".startswith(p) for p in skip):
            continue  # a submodule the query never evaluates
        parts.append(f"<{name}:{type(sub).__module__}.{type(sub).__qualname__}>")
        for k in sorted(vars(sub)):
            if k.startswith("_") or k == "training":
                continue
            txt = _plain(vars(sub)[k])
            if txt is not None:
                parts.append(f"{k}={txt};")
    h = hashlib.sha256("".join(parts).encode())
    for name, t in sorted(module.state_dict().items()):
        if any(name.startswith(p) for p in skip):
            continue
        a = t.detach().cpu().contiguous()
        if a.is_floating_point():
            a = a + 0.0
        h.update(f"{name}|{a.dtype}|{tuple(a.shape)}".encode())
        h.update(a.numpy().tobytes())
    return h.digest()


def query_fingerprint(q) -> str:
    """sha256 over the query's kind, its function (``q.fingerprint_material()`` if it
    defines one, else :func:`module_material` with ``q.fingerprint_exclude``) and its
    boxes (float64 bytes)."""
    h = hashlib.sha256(f"{q.kind}|".encode())
    own = getattr(q, "fingerprint_material", None)
    h.update(own() if callable(own) else module_material(q.module, getattr(q, "fingerprint_exclude", ())))
    for lo, hi in q.boxes:
        h.update(np.asarray(lo, dtype=np.float64).tobytes())
        h.update(np.asarray(hi, dtype=np.float64).tobytes())
    return h.hexdigest()


# -- result record ------------------------------------------------------------------------------
@dataclass
class QueryResult:
    """Outcome of one query.  verdict: unsat (proven), sat (counterexample), timeout,
    unknown, error, or (CEGIS only) deferred; source: 'verify', 'attack' (falsified by
    sampling / PGD without a verifier call), 'cached' (an earlier verdict of the identical
    function, ``reused_from`` names it) or 'skipped'; counterexample {x, y} for sat;
    tags: scenario facts (e.g. a neighbour count); round: the CEGIS round; stopped_by:
    'budget' (the box budget: the same on any machine), 'wall_cap' (a wall-clock safety
    cap: this verdict depends on machine load) or 'search_limit'."""

    name: str
    kind: str
    verdict: str
    seconds: float = 0.0
    certified_fraction: float = 0.0
    boxes: int = 0
    agent: Optional[int] = None
    message: str = ""
    source: str = "verify"
    fingerprint: str = ""
    min_lower_bound: Optional[float] = None
    counterexample: Optional[Dict[str, List[float]]] = None
    n_counterexamples: int = 0
    reused_from: Optional[str] = None
    round: int = 0
    tags: Dict[str, Any] = field(default_factory=dict)
    stopped_by: Optional[str] = None   # what ended an unfinished search: budget | wall_cap | search_limit

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _result_from(q, r, fp: str) -> QueryResult:
    cex = None
    if r.counterexample is not None:
        cex = {"x": np.asarray(r.counterexample.x).tolist(), "y": np.asarray(r.counterexample.y).tolist()}
    mlb = getattr(r, "min_lower_bound", None)
    return QueryResult(q.name, q.kind, r.verdict, float(r.time_s), float(r.certified_fraction), int(r.boxes),
                       getattr(q, "agent", None), r.message, "verify", fp,
                       None if mlb is None else float(mlb), cex, len(getattr(r, "counterexamples", []) or []),
                       tags=dict(getattr(q, "tags", {}) or {}), stopped_by=getattr(r, "stopped_by", None))


def error_result(q, fp: str, message: str) -> QueryResult:
    """An 'error' record: the verifier produced nothing usable (never a verdict)."""
    return QueryResult(q.name, q.kind, "error", agent=getattr(q, "agent", None), source="verify",
                       fingerprint=fp, message=message, tags=dict(getattr(q, "tags", {}) or {}))


def query_config(q, config=None):
    """The VerifyConfig to verify ``q`` with: ``config`` (None: the default VerifyConfig) with
    the search settings its module asks for (``module.bab_hints``, a dict of BabConfig
    fields, e.g. the split barrier query's ``flip_slopes``; a setting of how to bound, never
    of what is claimed) replacing those of ``config.bab``.  No hints: ``config`` itself."""
    hints = getattr(getattr(q, "module", None), "bab_hints", None)
    if not hints:
        return config
    from ..verify.api import VerifyConfig

    base = config if config is not None else VerifyConfig()
    return dataclasses.replace(base, bab=dataclasses.replace(base.bab, **dict(hints)))


def verify_query(q, timeout: float, config=None, fingerprint: Optional[str] = None) -> Tuple[QueryResult, Any]:
    """Run the verifier on one query: (record, the verifier's VerifyResult or None).
    An adapter failure becomes an 'error' record, never a verdict."""
    from ..verify.api import verify

    fp = fingerprint if fingerprint is not None else query_fingerprint(q)
    try:
        r = verify(q.module, query_spec(q), timeout=timeout, config=query_config(q, config))
    except Exception as exc:  # noqa: BLE001 - reported, never turned into a verdict
        return error_result(q, fp, f"{type(exc).__name__}: {exc}"), None
    return _result_from(q, r, fp), r


Cache = Dict[str, Tuple[QueryResult, float]]


def _verify_job(job):
    """One verifier call in a worker (module level: executors import it by name)."""
    from ..verify.api import verify

    module, spec, timeout, config = job
    if module is None:   # the driver could not build the spec: report it as this job's failure
        raise ValueError(spec)
    return verify(module, spec, timeout=timeout, config=config)


def fan_out(executor, queries: Sequence, timeout_now: Callable[[int], Optional[float]],
            config_of: Callable[[int], Any], fingerprints: Sequence[str]) -> Iterator[Tuple[int, QueryResult, Any, float]]:
    """Verify ``queries`` on ``executor`` (one job each, started in this order as workers
    free up); yields ``(k, record, VerifyResult or None, timeout used)`` as they finish.

    timeout_now(k): the timeout of query k, asked when its job is started, so that a
    deadline counts from then; None stops starting jobs (query k and every later one get
    no result: the caller records them as skipped).  config_of(k): its VerifyConfig.  A
    job whose worker died past its retries, or whose verifier raised, is an 'error' record."""
    from ..verify.executor import JobFailed

    used: Dict[int, float] = {}

    def jobs():
        for k, q in enumerate(queries):
            t = timeout_now(k)
            if t is None:
                return
            used[k] = float(t)
            try:
                spec = query_spec(q)
            except Exception as exc:  # noqa: BLE001 - as verify_query: an error record, never a verdict
                yield (None, f"cannot build the spec: {type(exc).__name__}: {exc}", 0.0, None)
                continue
            yield (q.module, spec, float(t), query_config(q, config_of(k)))

    for k, outcome in executor.imap_unordered(_verify_job, jobs()):
        q = queries[k]
        if isinstance(outcome, JobFailed):
            yield k, error_result(q, fingerprints[k], f"worker failed: {outcome.reason}"), None, used[k]
        else:
            yield k, _result_from(q, outcome, fingerprints[k]), outcome, used[k]


def skipped_result(q, fp: str) -> QueryResult:
    return QueryResult(q.name, q.kind, "timeout", agent=getattr(q, "agent", None), source="skipped",
                       fingerprint=fp, message="budget spent before this query",
                       tags=dict(getattr(q, "tags", {}) or {}))


def _cached(q, hit: Tuple[QueryResult, float]) -> QueryResult:
    r0 = hit[0]
    return dataclasses.replace(r0, name=q.name, kind=q.kind, agent=getattr(q, "agent", None),
                               source="cached", seconds=0.0, boxes=0, reused_from=r0.name,
                               tags=dict(getattr(q, "tags", {}) or {}),
                               message=(r0.message + "; " if r0.message else "")
                               + f"reused: identical query {r0.name} verified earlier")


def _reusable(hit: Tuple[QueryResult, float], timeout: float, config) -> bool:
    """Whether a cached (record, timeout it ran under) answers a query that would now run
    under ``timeout`` and ``config``: a verdict always; an unfinished search only if the new
    run could not get further (a budget stop: the new box budget is at most the boxes it
    already spent; any other stop: the new timeout is at most the old one)."""
    r, t = hit
    if r.verdict in ("unsat", "sat"):
        return True
    if r.stopped_by == "budget":
        budget = getattr(getattr(config, "bab", None), "max_boxes", None)
        return budget is not None and int(budget) <= int(r.boxes)
    return t >= timeout


def verify_queries(queries: Sequence, timeout: float, config=None, cache: Optional[Cache] = None,
                   deadline: Optional[float] = None, timeout_for: Optional[Callable[[Any], float]] = None,
                   config_for: Optional[Callable[[Any], Any]] = None, progress: bool = False, desc: str = "queries",
                   log: Optional[Callable[[str], None]] = None, executor=None) -> List[QueryResult]:
    """Verify every query; one record each, in the order of ``queries``.

    cache {fingerprint: (record, timeout it ran under)}: a query identical to one verified
    before gets that verdict (source 'cached', ``reused_from`` its name) if it was unsat or
    sat, or an unfinished search the new run could not take further (:func:`_reusable`).  deadline
    (time.monotonic()): past it the remaining queries are 'timeout' without a run.
    timeout_for / config_for: per-query timeout and VerifyConfig (default timeout, config).
    executor (corwa_crown.verify.executor, e.g. ``make_executor("ray", ...)``): the verifier
    calls fan out over its workers, one job per distinct fingerprint (the verdicts are the
    same as in this process: the same function, boxes and settings; times differ); a job
    whose worker died past its retries becomes an 'error' record, never a verdict."""
    cache = {} if cache is None else cache
    if executor is not None:
        return _verify_parallel(queries, timeout, config, cache, deadline, timeout_for, config_for, log, executor)
    from ..progress import progress_bar

    out = []
    for q in progress_bar(queries, desc=desc, disable=not progress):
        fp = query_fingerprint(q)
        tq = float(timeout_for(q)) if timeout_for is not None else float(timeout)
        hit = cache.get(fp)
        if hit is not None and _reusable(hit, tq, config_for(q) if config_for is not None else config):
            res = _cached(q, hit)
        elif deadline is not None and time.monotonic() >= deadline:
            res = skipped_result(q, fp)
        else:
            t = min(tq, max(0.5, deadline - time.monotonic())) if deadline is not None else tq
            res, _ = verify_query(q, t, config_for(q) if config_for is not None else config, fp)
            if res.verdict != "error":
                cache[fp] = (res, t)
        out.append(res)
        if log:
            log(f"{q.name}: {res.verdict} ({res.seconds:.1f} s" +
                (f", same as {res.reused_from})" if res.reused_from else ")"))
    return out


def _verify_parallel(queries, timeout, config, cache, deadline, timeout_for, config_for, log,
                     executor) -> List[QueryResult]:
    """verify_queries with the verifier calls on ``executor``: one job for the first query
    of every fingerprint the cache cannot answer; its twins get its verdict ('cached'),
    or its error record when the job failed; past the deadline no job is started."""
    fps = [query_fingerprint(q) for q in queries]
    tqs = [float(timeout_for(q)) if timeout_for is not None else float(timeout) for q in queries]
    first: Dict[str, int] = {}
    owners: List[int] = []
    for k, (fp, tq) in enumerate(zip(fps, tqs)):
        hit = cache.get(fp)
        if (hit is not None and _reusable(hit, tq, config_for(queries[k]) if config_for is not None else config)) \
                or fp in first:
            continue
        first[fp] = k
        owners.append(k)

    def timeout_now(j: int) -> Optional[float]:
        tq = tqs[owners[j]]
        if deadline is None:
            return tq
        left = deadline - time.monotonic()
        return None if left <= 0 else min(tq, max(0.5, left))

    mine = [queries[k] for k in owners]
    done: Dict[int, QueryResult] = {}
    for j, res, _raw, t in fan_out(executor, mine, timeout_now,
                                   lambda j: config_for(mine[j]) if config_for is not None else config,
                                   [fps[k] for k in owners]):
        k = owners[j]
        done[k] = res
        if res.verdict != "error":
            cache[fps[k]] = (res, t)
        if log:
            log(f"{queries[k].name}: {res.verdict} ({res.seconds:.1f} s)")
    out = []
    for k, (q, fp) in enumerate(zip(queries, fps)):
        owner = first.get(fp)
        if owner == k:
            out.append(done[k] if k in done else skipped_result(q, fp))
        elif owner is not None and owner not in done:   # its twin was never started (deadline)
            out.append(skipped_result(q, fp))
        elif owner is not None and done[owner].verdict == "error":
            out.append(dataclasses.replace(done[owner], name=q.name, kind=q.kind,
                                           agent=getattr(q, "agent", None), tags=dict(getattr(q, "tags", {}) or {})))
        else:
            out.append(_cached(q, cache[fp]))
    return out
