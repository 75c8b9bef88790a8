"""The one query protocol: spec, fingerprint, the verify-queries loop with its cache and
an executor (same verdicts as in-process, one job per distinct function)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import numpy as np
import torch
from torch import nn

from corwa_crown.certificate.query import QueryResult, query_fingerprint, query_spec, verify_queries
from corwa_crown.verify.executor import JobFailed, make_executor


class Affine(nn.Module):
    def __init__(self, w: float, b: float) -> None:
        super().__init__()
        self.w, self.b = float(w), float(b)   # Python-float constants: outside the state dict

    def forward(self, x):
        return x[:, 0:1] * self.w + self.b


@dataclass
class Q:
    name: str
    kind: str
    module: nn.Module
    boxes: List[tuple] = field(default_factory=lambda: [(np.array([0.0]), np.array([1.0]))])


def _qs():
    return [Q("holds", "k", Affine(1.0, 0.5)),            # x + 0.5 > 0 on [0, 1]: unsat
            Q("fails", "k", Affine(-1.0, 0.5)),           # 0.5 - x <= 0 at x = 1: sat
            Q("twin", "k", Affine(1.0, 0.5))]             # the same function as "holds"


def test_fingerprint_sees_python_constants_and_boxes():
    a, b = _qs()[0], _qs()[2]
    assert query_fingerprint(a) == query_fingerprint(b)
    c = Q("c", "k", Affine(1.0, 0.50001))
    d = Q("d", "k", Affine(1.0, 0.5), [(np.array([0.0]), np.array([2.0]))])
    assert len({query_fingerprint(a), query_fingerprint(c), query_fingerprint(d)}) == 3
    assert query_spec(a).n_out == 1


def test_serial_loop_reuses_identical_queries():
    res = verify_queries(_qs(), timeout=30.0)
    assert [r.verdict for r in res] == ["unsat", "sat", "unsat"]
    assert res[2].source == "cached" and res[2].reused_from == "holds"
    x = torch.tensor(res[1].counterexample["x"]).reshape(1, -1)
    assert float(_qs()[1].module(x.float()).min()) <= 0.0


def test_executor_gives_the_same_verdicts_and_one_job_per_function():
    serial = verify_queries(_qs(), timeout=30.0)
    with make_executor("process", 2) as ex:
        par = verify_queries(_qs(), timeout=30.0, executor=ex)
    assert [(r.name, r.verdict) for r in par] == [(r.name, r.verdict) for r in serial]
    assert par[2].source == "cached" and par[2].reused_from == "holds"


class _Dying:
    """An executor whose every job failed (as after a worker died past its retries)."""

    def imap_unordered(self, fn, jobs):
        for i, _ in enumerate(list(jobs)):
            yield i, JobFailed("worker died 4 times", 4)


def test_a_failed_job_is_an_error_record_never_a_verdict():
    cache = {}
    res = verify_queries(_qs(), timeout=30.0, executor=_Dying(), cache=cache)
    assert [r.verdict for r in res] == ["error", "error", "error"]
    assert "worker died" in res[0].message and not cache
    assert isinstance(res[0], QueryResult)


def test_cached_unfinished_search_is_reused_only_if_the_new_run_could_not_get_further():
    from corwa_crown.certificate.query import _reusable
    from corwa_crown.verify.api import VerifyConfig
    from corwa_crown.verify.bab import BabConfig

    def cfg(n):
        return VerifyConfig(bab=BabConfig(max_boxes=n))

    spent = QueryResult("q", "k", "unknown", 1.0, 0.9, 500, stopped_by="budget")
    assert _reusable((spent, 60.0), 60.0, cfg(500)) and _reusable((spent, 60.0), 60.0, cfg(100))
    assert not _reusable((spent, 60.0), 60.0, cfg(5000))   # a larger budget may finish it
    assert not _reusable((spent, 60.0), 60.0, cfg(None))   # so may no budget at all
    capped = QueryResult("q", "k", "timeout", 60.0, 0.9, 500, stopped_by="wall_cap")
    assert _reusable((capped, 60.0), 30.0, cfg(None)) and not _reusable((capped, 60.0), 120.0, cfg(None))
    proven = QueryResult("q", "k", "unsat", 1.0, 1.0, 500)
    assert _reusable((proven, 1.0), 999.0, cfg(10 ** 6))
