"""The one query protocol every scenario's certificate conditions go through.

A *query* is anything with

    name: str, kind: str, module: nn.Module, boxes: [(lo (d,), hi (d,)) float64]

whose claim is "every output of ``module`` is > 0 on every box" (the platoon's
:class:`~corwa_crown.certificate.conditions.Condition`, the band and robot queries of
the scenario plug-ins).  Optional attributes: ``agent`` (0-based), ``tags`` (a dict
of scenario facts carried into the result), ``fingerprint_exclude`` (state-dict
prefixes the module never evaluates on its boxes) and ``fingerprint_material()``
(bytes naming every number the module computes with, for a query that knows better
than its state dict).

This module holds the spec of a query, its fingerprint (equal fingerprints: the same
function on the same boxes, so one verdict serves both), the result record, and the
one verify-queries loop with its fingerprint cache.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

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


def verify_query(q, timeout: float, config=None, fingerprint: Optional[str] = None) -> Tuple[QueryResult, Any]:
    """Run the verifier on one query: (record, the verifier's VerifyResult or None).
    An adapter failure becomes an 'error' record, never a verdict."""
    from ..verify.api import verify

    fp = fingerprint if fingerprint is not None else query_fingerprint(q)
    try:
        r = verify(q.module, query_spec(q), timeout=timeout, config=config)
    except Exception as exc:  # noqa: BLE001 - reported, never turned into a verdict
        return QueryResult(q.name, q.kind, "error", agent=getattr(q, "agent", None), source="verify",
                           fingerprint=fp, message=f"{type(exc).__name__}: {exc}",
                           tags=dict(getattr(q, "tags", {}) or {})), None
    return _result_from(q, r, fp), r


Cache = Dict[str, Tuple[QueryResult, float]]


def _verify_job(job):
    """One verifier call in a worker (module level: executors import it by name)."""
    from ..verify.api import verify

    module, spec, timeout, config = job
    return verify(module, spec, timeout=timeout, config=config)


def _cached(q, hit: Tuple[QueryResult, float]) -> QueryResult:
    r0 = hit[0]
    return dataclasses.replace(r0, name=q.name, kind=q.kind, agent=getattr(q, "agent", None),
                               source="cached", seconds=0.0, boxes=0, reused_from=r0.name,
                               tags=dict(getattr(q, "tags", {}) or {}),
                               message=(r0.message + "; " if r0.message else "")
                               + f"reused: identical query {r0.name} verified earlier")


def verify_queries(queries: Sequence, timeout: float, config=None, cache: Optional[Cache] = None,
                   deadline: Optional[float] = None, timeout_for: Optional[Callable[[Any], float]] = None,
                   config_for: Optional[Callable[[Any], Any]] = None, progress: bool = False, desc: str = "queries",
                   log: Optional[Callable[[str], None]] = None, executor=None) -> List[QueryResult]:
    """Verify every query; one record each, in the order of ``queries``.

    cache {fingerprint: (record, timeout it ran under)}: a query identical to one verified
    before gets that verdict (source 'cached', ``reused_from`` its name) if it was unsat or
    sat, or a timeout / unknown under at least the timeout it would get now.  deadline
    (time.monotonic()): past it the remaining queries are 'timeout' without a run.
    timeout_for / config_for: per-query timeout and VerifyConfig (default timeout, config).
    executor (corwa_crown.verify.executor, e.g. ``make_executor("ray", ...)``): the verifier
    calls fan out over its workers, one job per distinct fingerprint (the verdicts are the
    same as in this process: the same function, boxes and settings; times differ); a job
    whose worker died past its retries becomes an 'error' record, never a verdict."""
    cache = {} if cache is None else cache
    if executor is not None:
        return _verify_parallel(queries, timeout, config, cache, timeout_for, config_for, log, executor)
    from ..progress import progress_bar

    out = []
    for q in progress_bar(queries, desc=desc, disable=not progress):
        fp = query_fingerprint(q)
        tq = float(timeout_for(q)) if timeout_for is not None else float(timeout)
        hit = cache.get(fp)
        if hit is not None and (hit[0].verdict in ("unsat", "sat") or hit[1] >= tq):
            res = _cached(q, hit)
        elif deadline is not None and time.monotonic() >= deadline:
            res = QueryResult(q.name, q.kind, "timeout", agent=getattr(q, "agent", None), source="skipped",
                              fingerprint=fp, message="budget spent before this query",
                              tags=dict(getattr(q, "tags", {}) or {}))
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


def _verify_parallel(queries, timeout, config, cache, timeout_for, config_for, log, executor) -> List[QueryResult]:
    from ..verify.executor import JobFailed

    fps = [query_fingerprint(q) for q in queries]
    tqs = [float(timeout_for(q)) if timeout_for is not None else float(timeout) for q in queries]
    first: Dict[str, int] = {}
    jobs, owners = [], []
    for k, (q, fp, tq) in enumerate(zip(queries, fps, tqs)):
        hit = cache.get(fp)
        if (hit is not None and (hit[0].verdict in ("unsat", "sat") or hit[1] >= tq)) or fp in first:
            continue
        first[fp] = k
        jobs.append((q.module, query_spec(q), tq, config_for(q) if config_for is not None else config))
        owners.append(k)
    for j, outcome in executor.imap_unordered(_verify_job, jobs):
        k = owners[j]
        q = queries[k]
        if isinstance(outcome, JobFailed):
            res = QueryResult(q.name, q.kind, "error", agent=getattr(q, "agent", None), fingerprint=fps[k],
                              message=f"worker failed: {outcome.reason}", tags=dict(getattr(q, "tags", {}) or {}))
        else:
            res = _result_from(q, outcome, fps[k])
            cache[fps[k]] = (res, tqs[k])
        if log:
            log(f"{q.name}: {res.verdict} ({res.seconds:.1f} s)")
        if res.verdict == "error":
            cache.pop(fps[k], None)
            cache[f"error:{fps[k]}"] = (res, tqs[k])
    out = []
    for k, (q, fp) in enumerate(zip(queries, fps)):
        if first.get(fp) == k and fp in cache:
            r = cache[fp][0]
            out.append(dataclasses.replace(r, name=q.name))
        elif first.get(fp) == k:
            out.append(dataclasses.replace(cache[f"error:{fp}"][0]))
        elif fp in cache:
            out.append(_cached(q, cache[fp]))
        else:  # its twin's job failed
            out.append(dataclasses.replace(cache[f"error:{fp}"][0], name=q.name, kind=q.kind))
    for key in [k for k in cache if k.startswith("error:")]:
        del cache[key]
    return out
